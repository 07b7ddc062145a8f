"""Training and transfer of the agent (PPO, or SAC or TD3 by ``cfg.agent.algo``), each in its own MLflow
run that always ends.

:func:`train` (an expert, or any run from scratch on several cycles) and :func:`transfer` (a student on a
target cycle, initialised from an expert or not) share :func:`_run_training`: resolve the cycles and the
budget, open the run, train with the divergence guard and the episode recorder, log the model;
:func:`train_many` trains a group of runs with the vectorised trainer. What a run records and how it
always ends is :mod:`workbench.agents.lifecycle`. PPO learns from :class:`TrainingReward` when
``cfg.ppo`` shapes or scales the reward (:func:`training_env`). See :mod:`workbench.agents` for the API
and the MLflow conventions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, Literal

from mlflow.tracking import MlflowClient
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.callbacks import CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.vec_env import VecEnv

from workbench.agents import clone, vectorised_offpolicy
from workbench.agents.algorithms import Agent, build_agent, init_agent_from_expert
from workbench.agents.artifacts import (
    CycleRef,
    client_and_experiment,
    data_provenance,
    load_model,
    load_spec,
    resolve_cycle,
)
from workbench.agents.callbacks import (
    DivergenceGuard,
    EpisodeRecorder,
    ProgressBarCallback,
    TerminationCheck,
    TrainingDivergedError,
    divergence_in_update,
)
from workbench.agents.group_results import AgentResult
from workbench.agents.guided import fine_tuner, is_default
from workbench.agents.lifecycle import (
    UPDATE_METRICS,
    EpisodeLog,
    Init,
    RunRecord,
    TrainingRequest,
    TrainResult,
    recorded,
    sigterm_raises,
)
from workbench.agents.mlflow_logging import MlflowOutput
from workbench.agents.offline import offline_start
from workbench.agents.ppo import build_model
from workbench.agents.pretrain import check_training_pretrain, pretrain
from workbench.agents.reward import TrainingReward as TrainingReward
from workbench.agents.reward import with_training_reward as with_training_reward
from workbench.agents.vectorised import train_group
from workbench.config import (
    AgentConfig,
    ConfigError,
    EnvConfig,
    OffPolicyConfig,
    PPOConfig,
    WorkbenchConfig,
    setup_dict,
    to_dict,
)
from workbench.cycles import Cycle
from workbench.data import Split
from workbench.envs import BatchedHybridEnv
from workbench.progress import show_progress
from workbench.tags import (
    CYCLE,
    EXPERT_RUN_ID,
    GROUP_SIZE,
    INIT,
    PARENT_RUN_ID,
    ROLE,
    SEED,
    SPLIT_ID,
    TRAINER,
)

Role = Literal["expert", "student", "scratch"]

_BAR_INTERVAL_S = 0.2  # the progress bar is redrawn at most this often (PPO takes thousands of steps/s)


# --- the env PPO trains on ------------------------------------------------------------------------


def training_env(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> VecEnv:
    """``cfg.ppo.n_envs`` envs that each draw their episodes from all ``cycles``.

    PPO's ``seed`` seeds them (SB3's ``VecEnv.seed``: env ``i`` gets ``seed + i``). With
    ``cfg.ppo.reward_scale != 1`` or ``cfg.ppo.charge_value_g_per_soc != 0`` they are wrapped in
    :class:`TrainingReward` (training only; evaluation rolls out the bare env and reports eq. (7)).
    """
    return with_training_reward(BatchedHybridEnv.from_pool(list(cycles), cfg.ppo.n_envs, cfg.env), cfg.ppo)


def _total_timesteps(
    cfg: PPOConfig, cycles: Sequence[Cycle], episodes: int | None, steps: int | None
) -> tuple[int, int | None]:
    """SB3's ``total_timesteps`` and the episode cap for a budget of ``episodes`` or ``steps``."""
    if (episodes is None) == (steps is None):
        raise ValueError(
            f"give exactly one budget, episodes or steps; got episodes={episodes}, steps={steps}"
        )
    if steps is not None:
        if steps <= 0:
            raise ValueError(f"steps must be positive, got {steps}")
        return steps, None
    assert episodes is not None
    if episodes <= 0:
        raise ValueError(f"episodes must be positive, got {episodes}")
    # Each env runs whole episodes back to back, so ceil(episodes / n_envs) of the longest cycle per env
    # certainly completes them; the episode recorder stops training at the first rollout after that.
    longest = max(c.duration_s for c in cycles)
    per_env = math.ceil(episodes / cfg.n_envs) * longest + cfg.n_steps
    return per_env * cfg.n_envs, episodes


@dataclasses.dataclass(frozen=True)
class AgentRun:
    """One agent's training run as :func:`train` or :func:`transfer` describe it, without the budget.

    Built by :func:`train_run` and :func:`transfer_run` (the arguments, run names and tags of
    :func:`train` and :func:`transfer`); :func:`train_many` trains a list of them as one group.
    ``expert`` is the loaded expert for ``init`` expert or hidden, ``extra_params`` more params to log.
    ``pretrain``: whether ``cfg.ppo.pretrain`` applies (:func:`train_run`: yes; :func:`transfer_run`:
    no, a student starts from its expert and a scratch run from random).
    """

    cycle_ids: tuple[CycleRef, ...]
    seed: int
    role: str
    run_name: str
    tags: Mapping[str, str] = dataclasses.field(default_factory=dict)
    parent_run_id: str | None = None
    split: Split | None = None
    expert: Agent | None = None
    init: Init = "scratch"
    extra_params: Mapping[str, str] = dataclasses.field(default_factory=dict)
    pretrain: bool = False

    def all_tags(self) -> dict[str, str]:
        """The run's MLflow tags: role, seed, init, the caller's, split id and parent run."""
        tags = {ROLE: self.role, SEED: str(self.seed), INIT: self.init, **dict(self.tags)}
        if self.split is not None:
            tags[SPLIT_ID] = self.split.split_id
        if self.parent_run_id is not None:
            tags[PARENT_RUN_ID] = self.parent_run_id
        return tags


def _resolve(cfg: WorkbenchConfig, run: AgentRun) -> tuple[list[Cycle], dict[str, str]]:
    """The cycles of ``run`` and their data provenance."""
    if not run.cycle_ids:
        raise ValueError("training needs at least one cycle id")
    cycles = [resolve_cycle(r, cfg) for r in run.cycle_ids]
    return cycles, data_provenance(list(run.cycle_ids), cycles, cfg)


def _request(
    cfg: WorkbenchConfig,
    run: AgentRun,
    cycles: Sequence[Cycle],
    data: Mapping[str, str],
    budget: tuple[int | None, int | None, int, int | None],
    progress_bar: bool = False,
) -> TrainingRequest:
    """``run`` resolved, with ``budget`` = (episodes, steps, total_timesteps, max_episodes)."""
    episodes, steps, total_timesteps, max_episodes = budget
    check_training_pretrain(cfg)
    return TrainingRequest(
        cfg=cfg,
        cycles=tuple(cycles),
        seed=run.seed,
        episodes=episodes,
        steps=steps,
        total_timesteps=total_timesteps,
        max_episodes=max_episodes,
        role=run.role,
        split=run.split,
        data=data,
        expert=run.expert,
        init=run.init,
        extra_params=dict(run.extra_params),
        run_name=run.run_name,
        progress_bar=progress_bar,
        pretrain=_start_of(cfg) if run.pretrain else "none",
    )


def _start_of(cfg: WorkbenchConfig) -> Literal["none", "dp-bc", "td3bc"]:
    """What an expert of ``cfg`` learns before its RL: the clone (``ppo.pretrain``), the offline phase
    of ``offline.method``, or nothing."""
    if cfg.offline.method != "none":
        return cfg.offline.method
    return cfg.ppo.pretrain


def _run_training(
    cfg: WorkbenchConfig,
    run: AgentRun,
    *,
    episodes: int | None,
    steps: int | None,
    progress_bar: bool = False,
) -> TrainResult:
    """Train one agent with SB3 (``cfg.agent.algo``) in its own MLflow run; the run always ends FINISHED,
    FAILED or KILLED."""
    cycles, data = _resolve(cfg, run)
    total_timesteps, max_episodes = _total_timesteps(cfg.ppo, cycles, episodes, steps)
    budget = (episodes, steps, total_timesteps, max_episodes)
    request = _request(cfg, run, cycles, data, budget, progress_bar)
    client, experiment_id = client_and_experiment(cfg)
    with sigterm_raises():
        run_id = client.create_run(experiment_id, run_name=run.run_name, tags=run.all_tags()).info.run_id
        return _train_in_run(request, client, run_id)


def _train_in_run(request: TrainingRequest, client: MlflowClient, run_id: str) -> TrainResult:
    """The SB3 body of :func:`_run_training` inside the open run ``run_id``, which it always terminates."""
    cfg, init = request.cfg, request.init
    with recorded(RunRecord(request, client, run_id)) as record:
        record.log_inputs()
        recorder = EpisodeRecorder(record.buffer, request.max_episodes)
        env = training_env(request.cycles, cfg)
        model = build_agent(cfg, env, request.seed)
        if request.expert is not None and init != "scratch":
            init_agent_from_expert(model, request.expert, init)
        if request.pretrain == "dp-bc":
            if not isinstance(model, PPO):
                raise ValueError(f"ppo.pretrain = 'dp-bc' clones into PPO only, not {type(model).__name__}")
            record.buffer.add_many(pretrain(model, request.cycles, cfg, request.seed).metrics(), 0)
        if request.pretrain == "td3bc":  # TD3+BC's offline phase on the DP demonstrations, then TD3
            record.buffer.add_many(offline_start(model, request.cycles, cfg, request.seed).metrics(), 0)
        if isinstance(model, PPO):  # the [guided] options on the start policy (the paper: model as is)
            model = fine_tuner(model, cfg, request.seed)
        output = MlflowOutput(record.buffer)
        model.set_logger(Logger(folder=None, output_formats=[output]))
        guard = DivergenceGuard()
        by_episodes = request.max_episodes is not None
        total = request.max_episodes if request.max_episodes is not None else request.total_timesteps
        failure: str | None = None
        t0 = time.perf_counter()
        try:
            with show_progress(
                request.run_name, total, enabled=request.progress_bar, min_interval_s=_BAR_INTERVAL_S
            ) as bar:
                callbacks = [TerminationCheck(), guard, recorder]
                if bar.drawn:
                    callbacks.append(ProgressBarCallback(bar, recorder, by_episodes))
                model.learn(request.total_timesteps, callback=CallbackList(callbacks), log_interval=1)
            guard.check_update()
        except TrainingDivergedError as exc:
            failure = f"diverged: {exc}"
        except ValueError as exc:
            reason = divergence_in_update(model, exc)
            if reason is None:
                raise
            failure = f"diverged: {reason}"
        finally:
            model.logger.dump(step=model.num_timesteps)  # the last update's train/* values
        wall_s = time.perf_counter() - t0
        record.log_outcome(
            model, EpisodeLog.of(recorder), int(model.num_timesteps), wall_s, output.last_values, failure
        )
    return record.result()


def _log_group_agent(record: RunRecord, agent: AgentResult, wall_s: float) -> None:
    """What an SB3 run logs while it learns, from a vectorised agent's result, then its outcome.

    Per episode (step = episode index) the names of :class:`EpisodeRecorder`; of the per-update
    ``train/*`` values only the last update's, at step = the agent's timesteps (the trainer keeps no
    history of them). ``train_wall_s`` is the group's wall-clock: every agent trained all of it.
    """
    episodes = EpisodeLog(
        agent.episode_rewards, agent.episode_fuel_g, agent.episode_final_soc, agent.episode_end_wall_s
    )
    names = ("episode/total_reward", "episode/fuel_g", "episode/final_soc", "episode/end_wall_s")
    columns = (episodes.rewards, episodes.fuel_g, episodes.final_soc, episodes.end_wall_s)
    for i, values in enumerate(zip(*columns, strict=True)):
        record.buffer.add_many(dict(zip(names, values, strict=True)), i)
    last = {f"train/{k}": v for k, v in agent.last_losses.items() if k in UPDATE_METRICS}
    record.buffer.add_many(last, agent.timesteps)
    record.log_outcome(agent.model, episodes, agent.timesteps, wall_s, last, agent.failure_reason)


def _cloned(record: RunRecord) -> PPO:
    """The SB3 model :func:`_train_in_run` would start PPO from for ``record``'s pretrained agent (built
    with its seed, then cloned), with the ``bc/*`` metrics logged on its run."""
    request = record.request
    model = build_model(request.cfg.ppo, training_env(request.cycles, request.cfg), request.seed)
    record.buffer.add_many(pretrain(model, request.cycles, request.cfg, request.seed).metrics(), 0)
    return model


def train_many(
    cfg: WorkbenchConfig,
    runs: Sequence[AgentRun],
    *,
    episodes: int | None = None,
    steps: int | None = None,
) -> list[TrainResult]:
    """Train the agents of ``runs`` as one group with the vectorised trainer, each in its own MLflow run.

    PPO trains with :mod:`workbench.agents.vectorised`, TD3 and SAC with
    :mod:`workbench.agents.vectorised_offpolicy`
    (``cfg.agent.algo``; the config refuses the vectorised trainer for the others).

    Each run records what :func:`train` or :func:`transfer` record for it with SB3 (tags, params,
    ``provenance.json``, episode and per-run metrics, ``model/model.zip`` and ``model.json``), plus the
    tags ``workbench.trainer`` = ``vectorised`` and ``workbench.group_size``. The group shares one
    budget, ``episodes`` or ``steps`` (:func:`_total_timesteps` over every cycle of the group; an
    episode budget stops each agent after its episodes). Agents may start from experts, all with the
    same ``init`` (expert or hidden; scratch agents mix in). With ``cfg.ppo.pretrain``, the runs that take
    it (:func:`train_run`'s) start from their clone (:mod:`workbench.agents.pretrain`), loaded whole as an
    expert's weights are; they mix with init expert, not hidden. A diverged agent's run ends FAILED with
    its reason while the others go on; any other error ends every run FAILED and is raised, Ctrl-C and
    SIGTERM end them KILLED. Returns one :class:`TrainResult` per run, in order.
    """
    if not runs:
        raise ValueError("train_many needs at least one run")
    if not is_default(cfg.guided):
        raise ConfigError(
            "guided.* options are implemented on SB3's PPO only, not on the vectorised trainer (ppo.trainer "
            "= 'vectorised', train_many); train these runs one by one with ppo.trainer = 'sb3'"
        )
    if cfg.offline.method != "none":
        raise ConfigError(
            f"offline.method = {cfg.offline.method!r} is implemented on SB3's TD3 only, not on the "
            "vectorised trainer (ppo.trainer = 'vectorised', train_many); train these runs one by one with "
            "agent.algo = 'td3' and ppo.trainer = 'sb3'"
        )
    inits = sorted({r.init for r in runs if r.init != "scratch"})
    if len(inits) > 1:
        raise ValueError(
            f"a group trains from experts with one init, got {inits}; train each init as its own group"
        )
    missing = [r.run_name for r in runs if r.init != "scratch" and r.expert is None]
    if missing:
        raise ValueError(f"runs {missing} have init expert or hidden but no expert model")
    cloned = cfg.ppo.pretrain != "none" and any(r.pretrain for r in runs)
    if cloned and inits == ["hidden"]:
        raise ValueError(
            "a group starts every initialised agent alike: runs that take ppo.pretrain (their clone is "
            "loaded whole) cannot share a group with init hidden; train them as groups of their own"
        )
    resolved = [_resolve(cfg, r) for r in runs]
    every_cycle = [c for cycles, _ in resolved for c in cycles]
    total_timesteps, max_episodes = _total_timesteps(cfg.ppo, every_cycle, episodes, steps)
    budget = (episodes, steps, total_timesteps, max_episodes)
    requests = [
        _request(cfg, run, cycles, data, budget) for run, (cycles, data) in zip(runs, resolved, strict=True)
    ]
    client, experiment_id = client_and_experiment(cfg)
    group = {TRAINER: "vectorised", GROUP_SIZE: str(len(runs))}
    with sigterm_raises(), contextlib.ExitStack() as stack:
        records: list[RunRecord] = []
        for run, request in zip(runs, requests, strict=True):
            tags = {**run.all_tags(), **group}
            run_id = client.create_run(experiment_id, run_name=run.run_name, tags=tags).info.run_id
            records.append(stack.enter_context(recorded(RunRecord(request, client, run_id))))
        for record in records:
            record.log_inputs()
        cycles = [request.cycles for request in requests]
        seeds = [run.seed for run in runs]
        init: Literal["expert", "hidden"] = "hidden" if inits == ["hidden"] else "expert"
        if cfg.agent.algo in ("td3", "sac"):
            t0 = time.perf_counter()
            agents = vectorised_offpolicy.train_group(
                cfg,
                cycles,
                seeds,
                total_timesteps,
                max_episodes=max_episodes,
                experts=_offpolicy_experts(runs),
                init=init,
            )
        else:
            starts = _ppo_experts(runs)
            for k, record in enumerate(records):  # a cloned agent starts from its clone, as from an expert
                if record.request.pretrain != "none":
                    starts[k] = _cloned(record)
            t0 = time.perf_counter()
            agents = train_group(
                cfg, cycles, seeds, total_timesteps, max_episodes=max_episodes, experts=starts, init=init
            )
        wall_s = time.perf_counter() - t0
        for record, agent in zip(records, agents, strict=True):
            _log_group_agent(record, agent, wall_s)
    return [record.result() for record in records]


def _ppo_experts(runs: Sequence[AgentRun]) -> list[PPO | None]:
    """The experts of a vectorised PPO group (None from scratch), each checked to be a PPO."""
    experts: list[PPO | None] = []
    for run in runs:
        expert = run.expert if run.init != "scratch" else None
        if expert is not None and not isinstance(expert, PPO):
            raise ValueError(
                f"run {run.run_name}: a vectorised PPO group trains PPO, its expert is a "
                f"{type(expert).__name__}"
            )
        experts.append(expert)
    return experts


def _offpolicy_experts(runs: Sequence[AgentRun]) -> list[TD3 | SAC | None]:
    """The experts of a vectorised TD3 or SAC group (None from scratch), each checked to be one."""
    experts: list[TD3 | SAC | None] = []
    for run in runs:
        expert = run.expert if run.init != "scratch" else None
        if expert is not None and not isinstance(expert, TD3 | SAC):
            raise ValueError(
                f"run {run.run_name}: a vectorised off-policy group trains TD3 or SAC, its expert is a "
                f"{type(expert).__name__}"
            )
        experts.append(expert)
    return experts


def _train_one(
    cfg: WorkbenchConfig, run: AgentRun, episodes: int | None, steps: int | None, progress_bar: bool
) -> TrainResult:
    """``run`` with the trainer ``cfg.ppo.trainer`` names: SB3, or a vectorised group of one (no bar);
    with ``agent.algo = "dp-clone"`` the clone's learner (:mod:`workbench.agents.clone`)."""
    if cfg.agent.algo == "dp-clone":
        return _train_clone(cfg, run, episodes, steps, progress_bar)
    if cfg.ppo.trainer == "vectorised":
        return train_many(cfg, [run], episodes=episodes, steps=steps)[0]
    return _run_training(cfg, run, episodes=episodes, steps=steps, progress_bar=progress_bar)


def _train_clone(
    cfg: WorkbenchConfig, run: AgentRun, episodes: int | None, steps: int | None, progress_bar: bool
) -> TrainResult:
    """``run`` of the DP clone's learner (:mod:`workbench.agents.clone`) in its own MLflow run: its start
    (clone or expert), then PPO only for a fine-tuning student; a run without RL records the budget it
    is given (none is needed) and trains no step of it."""
    clone.check_run(cfg, run.run_name, run.pretrain, run.init)
    cycles, data = _resolve(cfg, run)
    rl = clone.learns_rl(cfg, run.pretrain)
    total = _total_timesteps(cfg.ppo, cycles, episodes, steps) if rl else (0, 0)
    request = _request(cfg, run, cycles, data, (episodes, steps, *total), progress_bar)
    request = dataclasses.replace(request, pretrain=clone.fits_clone(run.pretrain, run.init))
    client, experiment_id = client_and_experiment(cfg)
    with sigterm_raises():
        run_id = client.create_run(experiment_id, run_name=run.run_name, tags=run.all_tags()).info.run_id
        return (_train_in_run if rl else _clone_in_run)(request, client, run_id)


def _clone_in_run(request: TrainingRequest, client: MlflowClient, run_id: str) -> TrainResult:
    """A run without RL inside the open run ``run_id``, which it always terminates: the clone's start
    (:func:`~workbench.agents.clone.start_model`) saved with 0 timesteps and 0 episodes."""
    with recorded(RunRecord(request, client, run_id)) as record:
        record.log_inputs()
        t0 = time.perf_counter()
        expert = request.expert if request.init == "expert" else None
        fits = request.pretrain == "dp-bc"
        model, metrics = clone.start_model(request.cfg, request.cycles, request.seed, expert, fits)
        record.buffer.add_many(metrics, 0)
        record.log_outcome(model, EpisodeLog([], [], [], []), 0, time.perf_counter() - t0, {}, None)
    return record.result()


# --- public API -----------------------------------------------------------------------------------


def _short_label(ids: Sequence[str]) -> str:
    return "+".join(ids) if len(ids) <= 2 else f"{len(ids)}cycles"


def train_run(
    cycle_ids: Sequence[CycleRef],
    *,
    seed: int,
    split: Split | None = None,
    role: str = "expert",
    tags: Mapping[str, str] | None = None,
    run_name: str | None = None,
    parent_run_id: str | None = None,
) -> AgentRun:
    """The :class:`AgentRun` of ``train(cfg, cycle_ids, ...)`` (its arguments without the budget)."""
    refs = tuple(cycle_ids)
    ids = [r.cycle_id if isinstance(r, Cycle) else r for r in refs]
    label = split.split_id if split is not None else _short_label(ids)
    return AgentRun(
        cycle_ids=refs,
        seed=seed,
        role=role,
        run_name=run_name or f"{role}-{label}-seed{seed}",
        tags=dict(tags or {}),
        parent_run_id=parent_run_id,
        split=split,
        pretrain=True,
    )


def train(
    cfg: WorkbenchConfig,
    cycle_ids: Sequence[CycleRef],
    *,
    seed: int,
    episodes: int | None = None,
    steps: int | None = None,
    split: Split | None = None,
    role: str = "expert",
    tags: Mapping[str, str] | None = None,
    run_name: str | None = None,
    parent_run_id: str | None = None,
    progress_bar: bool = False,
    other_vehicle: bool = False,
) -> TrainResult:
    """Train PPO from scratch on ``cycle_ids`` through the batched env for ``episodes`` or ``steps``.

    ``split`` (optional) is recorded: its id as the ``workbench.split_id`` tag, its fields as
    ``split.*`` params. A divergence returns a FAILED result; any other error marks the run FAILED and
    is raised. ``progress_bar`` draws a bar (timesteps or episodes, steps/s, the latest episode's reward,
    ETA) while PPO learns, when stdout is a terminal (:mod:`workbench.progress`). With
    ``cfg.ppo.trainer = "vectorised"`` the agent is a group of one of :func:`train_many` (no bar).
    With ``cfg.ppo.pretrain = "dp-bc"`` PPO starts from a behaviour clone of the DP optimum on
    ``cycle_ids`` (:mod:`workbench.agents.pretrain`; metrics ``bc/*`` at step 0).
    """
    run = train_run(
        cycle_ids,
        seed=seed,
        split=split,
        role=role,
        tags=tags,
        run_name=run_name,
        parent_run_id=parent_run_id,
    )
    return _train_one(cfg, run, episodes, steps, progress_bar)


def _check_same_setup(
    cfg: WorkbenchConfig, spec: Mapping[str, Any], from_run_id: str, other_vehicle: bool = False
) -> None:
    """The paper keeps the hyperparameters (and the MDP) the same for expert and student (the
    :data:`~workbench.config.RESULT_NEUTRAL` fields aside; options at their default included), and so
    the algorithm: a PPO expert cannot seed a SAC student (``agent.algo``); with SAC or TD3 the
    ``offpolicy`` section too. ``other_vehicle``: ``env.vehicle`` may differ (cross-vehicle transfer);
    every other env field must not."""
    diffs = []
    sections = [
        ("ppo", setup_dict(cfg.ppo, "ppo"), to_dict(PPOConfig())),
        ("env", setup_dict(cfg.env, "env"), to_dict(EnvConfig())),
        ("agent", to_dict(cfg.agent), to_dict(AgentConfig())),
    ]
    if cfg.agent.algo != "ppo":
        sections.append(("offpolicy", to_dict(cfg.offpolicy), to_dict(OffPolicyConfig())))
    for section, mine, defaults in sections:
        theirs = spec.get(section, {})
        for key, value in mine.items():
            if other_vehicle and section == "env" and key == "vehicle":
                continue
            # a key added after the expert was saved: the expert was trained with its default
            if theirs.get(key, defaults[key]) != value:
                diffs.append(f"{section}.{key}: expert {theirs.get(key)!r}, given {value!r}")
    if diffs:
        raise ValueError(
            f"the student must use the expert's algorithm, hyperparameters and env (run {from_run_id}); "
            "differing: "
            + "; ".join(diffs)
            + ". Use run_config(from_run_id, cfg) (the CLI does so when no --config/--set is given)."
        )


def transfer_run(
    cfg: WorkbenchConfig,
    from_run_id: str | None,
    cycle_id: CycleRef,
    *,
    seed: int,
    init: Init = "expert",
    tags: Mapping[str, str] | None = None,
    run_name: str | None = None,
    parent_run_id: str | None = None,
    other_vehicle: bool = False,
) -> AgentRun:
    """The :class:`AgentRun` of ``transfer(cfg, from_run_id, cycle_id, ...)``: checks the setup, loads
    the expert (see :func:`transfer`)."""
    if init not in ("expert", "scratch", "hidden"):
        raise ValueError(f"init must be 'expert', 'scratch' or 'hidden', got {init!r}")
    expert: Agent | None = None
    target = cycle_id.cycle_id if isinstance(cycle_id, Cycle) else cycle_id
    all_tags = {CYCLE: target, **dict(tags or {})}
    extra: dict[str, str] = {"init": init}
    if init != "scratch":
        if from_run_id is None:
            raise ValueError(f"init={init!r} needs the expert's run id (from_run_id)")
        expert_spec = load_spec(from_run_id, cfg)
        _check_same_setup(cfg, expert_spec, from_run_id, other_vehicle)
        expert = load_model(from_run_id, cfg)
        if other_vehicle:
            extra["expert_vehicle"] = str(expert_spec.get("env", {}).get("vehicle"))
        all_tags[EXPERT_RUN_ID] = from_run_id
        extra["from_run_id"] = from_run_id
    role = "scratch" if init == "scratch" else "student"
    return AgentRun(
        cycle_ids=(cycle_id,),
        seed=seed,
        role=role,
        run_name=run_name or f"{role}-{init}-{target}-seed{seed}",
        tags=all_tags,
        parent_run_id=parent_run_id,
        split=None,
        expert=expert,
        init=init,
        extra_params=extra,
    )


def transfer(
    cfg: WorkbenchConfig,
    from_run_id: str | None,
    cycle_id: CycleRef,
    *,
    episodes: int,
    seed: int,
    init: Init = "expert",
    tags: Mapping[str, str] | None = None,
    run_name: str | None = None,
    parent_run_id: str | None = None,
    progress_bar: bool = False,
    other_vehicle: bool = False,
) -> TrainResult:
    """Train a fresh agent on the target cycle for ``episodes`` episodes, initialised per ``init``.

    ``init="expert"`` (the paper) replaces every actor and critic parameter by the expert's (role
    ``student``); ``"hidden"`` only the hidden layers (role ``student``); ``"scratch"`` keeps the random
    initialisation and ignores ``from_run_id`` (role ``scratch``). With an expert, ``cfg.ppo`` and
    ``cfg.env`` must equal the expert's (a ``ValueError`` names any difference); the optimizer state
    starts empty (see :func:`init_from_expert`). ``progress_bar`` and ``cfg.ppo.trainer`` as in
    :func:`train`. ``cfg.ppo.pretrain`` is never applied here: a student starts from its expert (which
    may itself be a clone), and ``"scratch"`` means from random, the paper's baseline, so a scratch run
    of a ``dp-bc`` config is not cloned (its provenance records ``pretrain: none``).

    ``other_vehicle`` lets the expert's ``env.vehicle`` differ from ``cfg.env.vehicle`` (cross-vehicle
    transfer): the student's env is ``cfg``'s vehicle, and the policy carries over in normalised units
    (observation eq. (8); the action in [-1, 1] of each vehicle's own engine torque range).
    """
    run = transfer_run(
        cfg,
        from_run_id,
        cycle_id,
        seed=seed,
        init=init,
        tags=tags,
        run_name=run_name,
        parent_run_id=parent_run_id,
        other_vehicle=other_vehicle,
    )
    return _train_one(cfg, run, episodes, None, progress_bar)
