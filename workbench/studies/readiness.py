"""Which waiting cell a worker takes next: work it can run now before work that would wait for another.

A transfer cell needs an expert and a student from the shared registries (:mod:`workbench.studies.experts`,
:mod:`workbench.studies.students`). A worker that claims a cell whose expert another worker is training
waits for it, idle, while other cells may be runnable. :class:`Readiness` ranks a study's WAITING trials
from one snapshot of both registries (lower first, then by trial number):

* :data:`REUSE` 0: the cell's student is finished (done or failed): its trial only reads the result;
* :data:`TRAIN_EXPERT` 1: its expert is free: this worker trains it (experts are the long work, so they
  start first and their students find them ready later);
* :data:`READY` 2: its expert is finished (or none is needed) and its student is free;
* :data:`BLOCKED` 3: it would wait for an expert or a student another worker holds.

Only studies whose trial function follows :func:`workbench.studies.trials.cell_work` are ranked (the
default one, or a function with ``shares_cell_work = True``); any other study keeps trial order.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies.context import RunSpec
from workbench.studies.definition import Cell, study_pool
from workbench.tags import CELL, REGISTRY_RUN_ID

if TYPE_CHECKING:
    from workbench.studies.trials import CellWork

REUSE, TRAIN_EXPERT, READY, BLOCKED = 0, 1, 2, 3
DEFAULT_TRIAL_FN = next(f.default for f in dataclasses.fields(RunSpec) if f.name == "trial_fn")


def knows_work(spec: RunSpec) -> bool:
    """Whether ``spec``'s cells need the registry work :func:`~workbench.studies.trials.cell_work` names."""
    if spec.definition.kind != "transfer":
        return False
    return spec.trial_fn == DEFAULT_TRIAL_FN or bool(getattr(spec.load_trial_fn(), "shares_cell_work", False))


def _finished(holder: FrozenTrial | None) -> bool:
    return holder is not None and st.status_of(holder) in ("done", "failed")


@dataclasses.dataclass
class Readiness:
    """The registry work of one study's cells (computed once per worker) and their ranks."""

    spec: RunSpec
    experts: optuna.Study
    students: optuna.Study
    _works: dict[str, CellWork] = dataclasses.field(default_factory=dict)
    _pool: Any = None

    def work(self, cell: Cell) -> CellWork:
        """The cell's :class:`~workbench.studies.trials.CellWork` (cached)."""
        if cell.key not in self._works:
            from workbench.studies.trials import cell_work  # the agents stack, as the workers load it

            cfg = self.spec.config()
            self._pool = self._pool or study_pool(cfg)
            self._works[cell.key] = cell_work(self.spec, cfg, cell, self._pool)
        return self._works[cell.key]

    def ranker(self, blocked: bool = True) -> Callable[[FrozenTrial], int | None]:
        """Rank of a WAITING trial from this moment's registries (module doc); ``blocked=False``: None
        (not now) for a trial that would wait for another worker."""
        experts, students = ex.holders(self.experts), ex.holders(self.students)

        def rank(trial: FrozenTrial) -> int | None:
            raw = trial.user_attrs.get(CELL)
            if raw is None:
                return READY
            w = self.work(Cell(tuple(raw["levels"].items()), int(raw["seed"])))
            student = students.get(w.student_key)
            if _finished(student):
                r = REUSE
            elif student is not None and student.state == TrialState.RUNNING:
                r = BLOCKED
            elif w.expert_key is None or _finished(experts.get(w.expert_key)):
                r = READY
            elif w.expert_key not in experts:
                r = TRAIN_EXPERT
            else:
                r = BLOCKED
            return None if r == BLOCKED and not blocked else r

        return rank

    def expert_runs(self, cells: list[Cell]) -> list[str]:
        """The MLflow run ids of the finished (COMPLETE) experts that ``cells`` need, in cell order."""
        holders = ex.holders(self.experts)
        out: list[str] = []
        for cell in cells:
            key = self.work(cell).expert_key
            h = holders.get(key) if key is not None else None
            if h is not None and h.state == TrialState.COMPLETE:
                run_id = str(h.user_attrs[REGISTRY_RUN_ID])
                if run_id not in out:
                    out.append(run_id)
        return out
