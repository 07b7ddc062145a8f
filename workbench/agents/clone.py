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

Why a learner: the clone alone expressed as PPO at learning rate 0 after the clone gives the same weights
(Adam leaves them as cloned) but still runs every PPO step of the expert's budget and every student
episode, rollouts and updates that change nothing.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Literal

from mlflow.tracking import MlflowClient

from workbench.agents.algorithms import init_agent_from_expert
from workbench.agents.artifacts import client_and_experiment
from workbench.agents.ppo import build_model
from workbench.agents.pretrain import pretrain
from workbench.agents.training import (
    AgentRun,
    EpisodeLog,
    TrainingRequest,
    TrainResult,
    _env_for,
    _recorded,
    _request,
    _resolve,
    _RunRecord,
    _sigterm_raises,
    _total_timesteps,
    _train_in_run,
)
from workbench.config import WorkbenchConfig

ALGO = "dp-clone"


def fits_clone(run: AgentRun) -> bool:
    """Whether ``run`` fits the clone on its own cycles: an expert (a run of ``train``) or a run from
    scratch; a student starts from its expert's clone instead."""
    return run.pretrain or run.init == "scratch"


def learns_rl(cfg: WorkbenchConfig, run: AgentRun) -> bool:
    """Whether ``run`` trains PPO after its start: only a transfer run (student or scratch) with
    ``clone.fine_tune = "ppo"``; an expert never does."""
    return cfg.clone.fine_tune == "ppo" and not run.pretrain


def check_run(cfg: WorkbenchConfig, run: AgentRun) -> None:
    """Refuse a run of this learner that could not mean anything (a ``ValueError`` naming the fix)."""
    if cfg.agent.algo != ALGO:
        raise ValueError(f"workbench.agents.clone trains agent.algo = {ALGO!r}, got {cfg.agent.algo!r}")
    if run.init == "hidden" and not learns_rl(cfg, run):
        raise ValueError(
            f"run {run.run_name}: init 'hidden' copies only the expert's hidden layers, and a student of "
            f"agent.algo = {ALGO!r} with clone.fine_tune = 'none' trains nothing, so it would act with "
            "random output layers; use init 'expert', or clone.fine_tune = 'ppo'"
        )


def train_clone(
    cfg: WorkbenchConfig,
    run: AgentRun,
    *,
    episodes: int | None,
    steps: int | None,
    progress_bar: bool = False,
) -> TrainResult:
    """Train ``run`` with this learner (module docstring) in its own MLflow run, which always ends
    FINISHED, FAILED or KILLED. ``episodes`` / ``steps``: the budget of a fine-tuning run (exactly one);
    a run without RL records what it is given (none is needed) and trains no step of it."""
    check_run(cfg, run)
    cycles, data = _resolve(cfg, run)
    applied: Literal["none", "dp-bc"] = "dp-bc" if fits_clone(run) else "none"
    if learns_rl(cfg, run):
        total_timesteps, max_episodes = _total_timesteps(cfg.ppo, cycles, episodes, steps)
        budget = (episodes, steps, total_timesteps, max_episodes)
        request = _request(cfg, run, cycles, data, budget, progress_bar)
        body = _train_in_run  # the SB3 PPO body, from the clone's or the expert's weights
    else:
        request = _request(cfg, run, cycles, data, (episodes, steps, 0, 0))
        body = _clone_in_run
    request = dataclasses.replace(request, pretrain=applied)
    client, experiment_id = client_and_experiment(cfg)
    with _sigterm_raises():
        run_id = client.create_run(experiment_id, run_name=run.run_name, tags=run.all_tags()).info.run_id
        return body(request, client, run_id)


def _clone_in_run(request: TrainingRequest, client: MlflowClient, run_id: str) -> TrainResult:
    """A run without RL inside the open run ``run_id``, which it always terminates: a fresh PPO policy
    of the run's seed, cloned on its cycles (``bc/*`` metrics) or loaded whole with its expert's
    weights, saved with 0 timesteps and 0 episodes."""
    cfg = request.cfg
    with _recorded(_RunRecord(request, client, run_id)) as record:
        record.log_inputs()
        t0 = time.perf_counter()
        model = build_model(cfg.ppo, _env_for(request.cycles, cfg), request.seed)
        if request.pretrain == "dp-bc":
            record.buffer.add_many(pretrain(model, request.cycles, cfg, request.seed).metrics(), 0)
        else:
            if request.expert is None or request.init != "expert":
                raise ValueError(f"run {request.run_name}: a student of the clone starts from its expert")
            init_agent_from_expert(model, request.expert, "expert")
        wall_s = time.perf_counter() - t0
        record.log_outcome(model, EpisodeLog([], [], [], []), 0, wall_s, {}, None)
    return record.result()
