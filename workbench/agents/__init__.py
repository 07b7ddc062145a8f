"""The energy-management agent (PPO, or SAC or TD3): training, transfer learning and evaluation, tracked
in MLflow.

Public API (the CLI ``workbench train|transfer|evaluate`` and the study runner call exactly this)::

    train(cfg, cycle_ids, *, seed, episodes=None, steps=None, split=None, role="expert",
          tags=None, run_name=None, parent_run_id=None) -> TrainResult
    transfer(cfg, from_run_id, cycle_id, *, episodes, seed, init="expert", tags=None,
             run_name=None, parent_run_id=None) -> TrainResult      # init: expert | hidden | scratch
    train_many(cfg, runs, *, episodes=None, steps=None) -> list[TrainResult]   # one group, vectorised
    train_run(cycle_ids, *, seed, ...) / transfer_run(cfg, from_run_id, cycle_id, *, seed, ...) -> AgentRun
    evaluate(run_id, cycle_id, *, cfg=None, log=True) -> EvalResult
    evaluate_cycles(run_id, cycle_ids, *, cfg=None, log=True) -> list[EvalResult]   # model loaded once
    load_model(run_id, cfg) -> PPO | SAC | TD3   # the trained SB3 model of a run, as its model.json says
    load_spec(run_id, cfg) -> dict          # its model/model.json
    run_config(run_id, cfg) -> WorkbenchConfig   # cfg with the run's ppo, env, agent, offpolicy sections
    parse_split_spec("n20-incl-s0") / split_from_spec(...)   # CLI split specs

Modules: :mod:`~workbench.agents.training` (train, transfer),
:mod:`~workbench.agents.lifecycle` (a training run's MLflow record, how it always ends, SIGTERM),
:mod:`~workbench.agents.reward` (``TrainingReward``), :mod:`~workbench.agents.evaluation` (evaluate, the gaps
to DP), :mod:`~workbench.agents.artifacts` (MLflow plumbing, model artifacts, data provenance, the loaders),
:mod:`~workbench.agents.ppo` (the SB3 model: building, expert initialisation),
:mod:`~workbench.agents.callbacks` (divergence guard, episode recorder) and
:mod:`~workbench.agents.mlflow_logging` (batched metrics); :mod:`~workbench.agents.offpolicy` builds and
initialises SAC and TD3, :mod:`~workbench.agents.algorithms` dispatches on ``cfg.agent.algo``.

``TrainResult(run_id, model_path, status, failure_reason, metrics, episode_rewards,
episode_end_wall_s)``; ``EvalResult(run_id, cycle_id, trajectory, metrics)``. A cycle may be given as
an id of the data layer (``udds``, a pool id) or as an in-memory :class:`workbench.cycles.Cycle`.

Training: SB3 PPO with ``cfg.ppo`` (the paper's defaults: lr 0.01, gamma 0.9, K = 512, minibatch 64,
clip 0.2, GAE lambda 0.92, c1 0.5, c2 0.01) on :class:`workbench.envs.BatchedHybridEnv` with
``cfg.ppo.n_envs`` envs, CPU, one torch thread, seeded (same seed and budget => the same parameters).
Three options beyond the paper, off by default: ``cfg.ppo.log_std_init`` (SB3's initial log std,
0.0), ``cfg.ppo.reward_scale`` (1.0) and ``cfg.ppo.charge_value_g_per_soc`` (0.0, with
``cfg.ppo.charge_shaping``). Otherwise PPO learns from ``(reward + F) * scale`` through the
``TrainingReward`` wrapper, ``F`` the charge credit (potential-based by default), while episode metrics
and evaluation stay in eq. (7)'s units. All are in ``model/model.json``'s ppo
section, so transfer (same-setup check) and evaluation reuse them; ``studies/configs/ppo_tuned.toml``
uses them. ``cfg.ppo.pretrain = "dp-bc"`` (default ``"none"``) starts the runs of ``train`` from a
behaviour clone of the DP optimum on their cycles (:mod:`~workbench.agents.pretrain`, metrics ``bc/*``,
param ``pretrain`` = what was applied); ``transfer`` never clones. The clone's options are ``cfg.clone``.
``cfg.agent.algo = "dp-clone"``: the clone alone as a learner of its own (:mod:`~workbench.agents.clone`):
its experts train no RL step, its students are their expert's weights evaluated zero-shot (0 episodes)
unless ``cfg.clone.fine_tune = "ppo"``; saved as SB3 PPO zips.
Algorithm: ``cfg.agent.algo`` = ``"ppo"`` (the default, the paper), or ``"sac"`` / ``"td3"``:
stable-baselines3's SAC and TD3 on the same env, reward wrapper, callbacks and records, with
``cfg.offpolicy`` and the ``cfg.ppo`` fields :class:`~workbench.config.AgentConfig` lists (learning
rate, gamma, net_arch, activation, n_envs, reward scale, charge credit). ``model/model.json`` records
the algorithm (``"algorithm": "SAC"``) and its ``agent`` and ``offpolicy`` sections; the loaders read
them back. The vectorised trainer trains PPO, TD3 and SAC (a ``ConfigError`` with the DP clone).
``cfg.offline.method = "td3bc"`` (TD3 only): an expert's TD3 learns offline from the DP demonstrations of
its cycles with TD3+BC's actor loss before its online budget (:mod:`~workbench.agents.offline`, metrics
``offline/*``, param ``pretrain`` = ``td3bc``); saved as a ``TD3BC``, an SB3 TD3 zip.
A budget is ``steps`` (env steps over all envs) or ``episodes``: training stops at the start of the
first rollout after that many episodes ended, and the first ``episodes`` episodes are kept.

Trainer: ``cfg.ppo.trainer`` = ``"sb3"`` (the default) trains each agent with SB3's PPO (or SAC, TD3);
``"vectorised"`` with :mod:`~workbench.agents.vectorised` (PPO) or
:mod:`~workbench.agents.vectorised_offpolicy` (TD3, SAC): the same algorithm for K agents at once,
saved as SB3 zips. ``train_many`` trains a list of :class:`AgentRun` (built with ``train_run`` and
``transfer_run`` from the arguments of ``train`` and ``transfer``) as one vectorised group, one MLflow
run per agent with everything an SB3 run records (below), under one budget (``episodes`` or
``steps``; ``total_timesteps`` from the longest cycle of the group, an episode budget stops each
agent). With ``"vectorised"``, ``train`` and ``transfer`` are a group of one. A vectorised run logs
the per-update ``train/*`` values only for the last update (step = its timesteps), its
``train_wall_s`` is the group's wall-clock, and it draws no progress bar.

Transfer (section 3.3): a fresh, seeded agent on the target cycle; ``init="expert"`` loads every
actor and critic tensor of the expert with ``policy.load_state_dict`` (strict; SAC and TD3: their
target networks too, and SAC's learned entropy coefficient), ``"hidden"`` only the hidden layers
(PPO's ``mlp_extractor``; the hidden layers of SAC's and TD3's actors, critics and targets) with
``load_state_dict(strict=False)``, ``"scratch"`` nothing. The optimizer state is reset (a new, empty
Adam; SAC/TD3 also start with an empty replay buffer), and the algorithm, hyperparameters and env are
the expert's.

Divergence guard: a NaN or inf in a loss, a parameter, a value, an action or a reward stops training;
the run ends FAILED with tag ``failure_reason`` and ``train``/``transfer`` return status FAILED. Any
other exception also marks the run FAILED (KILLED on Ctrl-C or SIGTERM, which training turns into
``SystemExit(143)`` when no other handler is installed) and is re-raised; no run is left RUNNING
(only SIGKILL can do that).

MLflow convention (store ``cfg.tracking.mlflow_uri``, experiment ``cfg.tracking.experiment``):

* run names ``<role>-<split id | cycle ids>-seed<S>`` for training, ``<role>-<init>-<cycle>-seed<S>``
  for transfer (overridable with ``run_name``); ``parent_run_id`` nests a run (``mlflow.parentRunId``);
* tags ``workbench.role`` (expert | student | scratch), ``workbench.seed``, ``workbench.init``,
  ``workbench.split_id`` (when a split is given), ``workbench.cycle`` and ``workbench.expert_run_id``
  (transfer), ``failure_reason`` (FAILED runs), ``workbench.trainer`` (``vectorised``; absent for SB3)
  and ``workbench.group_size`` (vectorised runs), ``workbench.vehicle_hash`` (the vehicle's content
  hash, :func:`workbench.data.vehicles.vehicle_hash`), plus the caller's ``tags`` (``workbench.study``,
  ``factor.<name>``);
* params: the flattened config ``cfg.*``, ``split.*``, ``data_hash``, ``cycles_hash``, ``cycle_ids``,
  ``git_sha``, ``version.*``, ``seed``, ``budget.*`` (and ``init``, ``from_run_id``); ``provenance.json``;
* metrics per update (SB3's names, step = env timesteps): ``train/policy_gradient_loss``,
  ``train/value_loss``, ``train/entropy_loss``, ``train/loss``, ``train/approx_kl``,
  ``train/clip_fraction``, ``train/explained_variance``, ``train/std`` (SAC/TD3: ``train/actor_loss``,
  ``train/critic_loss``, SAC's ``train/ent_coef`` and ``train/ent_coef_loss``), ``rollout/ep_rew_mean``,
  ``time/fps``; per episode (step = episode index): ``episode/total_reward``, ``episode/fuel_g``,
  ``episode/final_soc``, ``episode/end_wall_s``; per run (step 0): ``jumpstart_reward``,
  ``final_reward``, ``episodes_to_95pct``, ``seconds_to_95pct``, ``normalized_auc``, ``episodes``,
  ``timesteps``, ``train_wall_s``, ``steps_per_s``, ``final_<loss>``; all sent with ``log_batch``;
* artifacts ``model/model.zip`` (SB3) and ``model/model.json`` (cycles, ppo and env config, versions,
  probe actions); evaluation adds ``trajectories/<cycle_id>.parquet``, metrics ``eval/<cycle_id>/<name>``
  and tag ``workbench.evaluated.<cycle_id>`` to the evaluated run, without changing its status.

Evaluation metrics: :func:`workbench.baselines.yardstick.evaluation_metrics`, the same as every baseline
reports (``total_reward``, ``fuel_g``, ``fuel_l_per_100km``, ``final_soc``, ``soc_corrected_fuel_g``
and ``_l_per_100km``, ``gap_to_dp_pct`` against the least fuel at the rollout's own final SOC,
``reward_gap_to_dp_pct`` against the eq. (7) DP; the definitions are in :mod:`workbench.metrics`),
summarised with the battery of the run's own vehicle.
"""

from __future__ import annotations

from workbench.agents.algorithms import build_agent, init_agent_from_expert
from workbench.agents.artifacts import load_model, load_spec, run_config
from workbench.agents.callbacks import TrainingDivergedError
from workbench.agents.evaluation import EvalResult, evaluate, evaluate_cycles
from workbench.agents.lifecycle import TrainResult
from workbench.agents.ppo import build_model, init_from_expert
from workbench.agents.splits import SplitSpec, parse_split_spec, split_from_spec
from workbench.agents.training import (
    AgentRun,
    train,
    train_many,
    train_run,
    transfer,
    transfer_run,
)

__all__ = [
    "AgentRun",
    "EvalResult",
    "SplitSpec",
    "TrainResult",
    "TrainingDivergedError",
    "build_agent",
    "build_model",
    "evaluate",
    "evaluate_cycles",
    "init_agent_from_expert",
    "init_from_expert",
    "load_model",
    "load_spec",
    "parse_split_spec",
    "run_config",
    "split_from_spec",
    "train",
    "train_many",
    "train_run",
    "transfer",
    "transfer_run",
]
