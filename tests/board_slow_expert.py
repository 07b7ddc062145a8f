"""A trial function whose seed-0 expert waits on a barrier file before it trains (scheduling tests).

Imported by the study's worker processes (the runner imports a study's trial function when a worker
starts): it wraps the real trainers of :mod:`workbench.studies.trials` (one expert per trial) and
:mod:`workbench.studies.groups` (experts in groups) so that a seed-0 expert starts training only once
the file named by ``$WORKBENCH_TEST_BARRIER`` exists. Everything else is the real trial function.
"""

from __future__ import annotations

import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from workbench.agents import AgentRun, TrainResult
from workbench.config import WorkbenchConfig
from workbench.studies import groups, trials
from workbench.studies.context import TrialContext, TrialOutcome

BARRIER = "WORKBENCH_TEST_BARRIER"
_train = trials.train
_train_many = groups.train_many


def _wait_for_barrier() -> None:
    barrier = Path(os.environ[BARRIER])
    (barrier.parent / "slow-expert-started").touch()
    while not barrier.exists():  # the test creates it; it bounds the wait with its own deadline
        time.sleep(0.05)


def _slow_train(cfg: WorkbenchConfig, cycle_ids: Sequence[Any], *, seed: int, **kw: Any) -> TrainResult:
    if kw.get("role") == "expert" and seed == 0:
        _wait_for_barrier()
    return _train(cfg, cycle_ids, seed=seed, **kw)


def _slow_train_many(cfg: WorkbenchConfig, runs: Sequence[AgentRun], **kw: Any) -> list[TrainResult]:
    if any(r.role == "expert" and r.seed == 0 for r in runs):
        _wait_for_barrier()
    return _train_many(cfg, runs, **kw)


trials.train = _slow_train
groups.train_many = _slow_train_many


def run_trial(ctx: TrialContext) -> TrialOutcome:
    """The real trial function (its cells need the registry work ``cell_work`` names)."""
    return trials.run_trial(ctx)


run_trial.shares_cell_work = True
