"""The DP behaviour clone as a learner of its own: ``agent.algo = "dp-clone"`` (not in the paper).

What its runs do:

* an expert (:func:`~workbench.agents.train`) is the clone of :mod:`workbench.agents.pretrain` fitted on
  its source cycles with the ``[clone]`` options (fit, DAgger rounds, which DP), and nothing else: no RL
  step, whatever budget the caller gives (the run's params record the budget asked for; its metrics
  ``timesteps`` and ``episodes`` are 0, its fit the ``bc/*`` metrics);
* a student (:func:`~workbench.agents.transfer`, init ``expert``) is its expert's weights, evaluated
  zero-shot on its target: 0 episodes, unless ``clone.fine_tune = "ppo"``, which trains PPO from those
  weights for the student's episodes with the ``[ppo]`` settings. Init ``hidden`` needs the fine-tuning
  (a student that trains nothing would act with random heads);
* a run from scratch (init ``scratch``) is the learner trained on the target alone: the clone fitted on
  the target's own DP optimum, then PPO for its episodes with ``fine_tune = "ppo"``.

The policy is a PPO policy of the ``[ppo]`` network settings (:func:`~workbench.agents.ppo.build_model`),
saved as an SB3 PPO ``model.zip`` with a ``model.json`` whose ``agent.algo`` is ``"dp-clone"``: evaluation,
transfer and export load it as any PPO policy. Every run goes through the run lifecycle of
:mod:`workbench.agents.training` (tags, params, ``provenance.json``, metrics, FINISHED / FAILED / KILLED),
so the study runner, its registries and the leaderboard store, track and rank it as any other learner.
This module is the learner's own part (which runs clone, which start from an expert, which go on with
PPO, and the model each starts from); :mod:`workbench.agents.training` runs it inside that lifecycle.

Why a learner: the clone alone expressed as PPO at learning rate 0 after the clone gives the same weights
(Adam leaves them as cloned) but still runs every PPO step of the expert's budget and every student
episode, rollouts and updates that change nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

from stable_baselines3 import PPO

from workbench.agents.algorithms import Agent, init_agent_from_expert
from workbench.agents.ppo import build_model
from workbench.agents.pretrain import pretrain
from workbench.agents.reward import with_training_reward
from workbench.config import WorkbenchConfig
from workbench.cycles import Cycle
from workbench.envs import BatchedHybridEnv

ALGO = "dp-clone"


def fits_clone(from_train: bool, init: str) -> Literal["none", "dp-bc"]:
    """``"dp-bc"`` when a run fits the clone on its own cycles: an expert (``from_train``: a run of
    ``train``) or a run from scratch; ``"none"`` for a student, which starts from its expert's clone."""
    return "dp-bc" if from_train or init == "scratch" else "none"


def learns_rl(cfg: WorkbenchConfig, from_train: bool) -> bool:
    """Whether a run trains PPO after its start: only a transfer run (student or scratch) with
    ``clone.fine_tune = "ppo"``; an expert never does."""
    return cfg.clone.fine_tune == "ppo" and not from_train


def check_run(cfg: WorkbenchConfig, run_name: str, from_train: bool, init: str) -> None:
    """Refuse a run of this learner that could not mean anything (a ``ValueError`` naming the fix)."""
    if cfg.agent.algo != ALGO:
        raise ValueError(f"workbench.agents.clone trains agent.algo = {ALGO!r}, got {cfg.agent.algo!r}")
    if init == "hidden" and not learns_rl(cfg, from_train):
        raise ValueError(
            f"run {run_name}: init 'hidden' copies only the expert's hidden layers, and a student of "
            f"agent.algo = {ALGO!r} with clone.fine_tune = 'none' trains nothing, so it would act with "
            "random output layers; use init 'expert', or clone.fine_tune = 'ppo'"
        )


def start_model(
    cfg: WorkbenchConfig, cycles: Sequence[Cycle], seed: int, expert: Agent | None, fits: bool
) -> tuple[PPO, dict[str, float]]:
    """The model a run of this learner ends with when it trains no RL (and starts PPO from otherwise),
    and its metrics: a fresh PPO policy of ``seed`` on ``cycles``' training env, cloned on ``cycles``
    (``fits``; the ``bc/*`` metrics) or loaded whole with ``expert``'s weights (no metrics)."""
    env = with_training_reward(BatchedHybridEnv.from_pool(list(cycles), cfg.ppo.n_envs, cfg.env), cfg.ppo)
    model = build_model(cfg.ppo, env, seed)
    if fits:
        return model, pretrain(model, cycles, cfg, seed).metrics()
    if expert is None:
        raise ValueError("a student of the DP clone starts from its expert (init 'expert')")
    init_agent_from_expert(model, expert, "expert")
    return model, {}
