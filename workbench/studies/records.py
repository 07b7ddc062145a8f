"""What a study's storage records, read back: the study, its slot counts and its trials as rows.

The floor below both the runner (which writes these records) and the results and ``study status``
(which read them): it depends on the storage protocol (:mod:`workbench.studies.storage`), the spec and
the definition, never on the runner or the results. The attribute names are those of
:mod:`workbench.tags`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import optuna
from optuna.trial import TrialState

from workbench.studies import storage as st
from workbench.studies.context import RunSpec
from workbench.studies.definition import cells
from workbench.tags import CELL, HEARTBEAT, HOST, INFO, METRICS, PID, REASON, REFERENCE, RUN_ID, SLOT, TIMINGS


@dataclasses.dataclass(frozen=True)
class Progress:
    """Counts of a study's slots: ``done`` includes failed and pruned ones (they are recorded)."""

    total: int
    done: int
    failed: int
    running: int


def sampler_for(spec: RunSpec) -> optuna.samplers.BaseSampler:
    """TPE for a tune study; for a grid study every parameter is enqueued, so any sampler will do."""
    if spec.definition.kind == "tune":
        n = spec.budget.n_trials
        return optuna.samplers.TPESampler(
            n_startup_trials=max(1, min(10, n // 4)), multivariate=True, constant_liar=True
        )
    return optuna.samplers.RandomSampler(seed=0)  # grid cells are enqueued: every parameter is fixed


def pruner_for(spec: RunSpec) -> optuna.pruners.BasePruner:
    """The median pruner for a tune study, none for a grid study."""
    if spec.definition.kind == "tune":
        return optuna.pruners.MedianPruner(n_startup_trials=3, n_warmup_steps=0)
    return optuna.pruners.NopPruner()


def load_study(spec: RunSpec, storage: optuna.storages.BaseStorage | None = None) -> optuna.Study:
    """The existing study of ``spec`` (KeyError naming the storage when it does not exist)."""
    storage = storage or st.open_storage(spec.storage_url)
    return optuna.load_study(
        study_name=spec.name, storage=storage, sampler=sampler_for(spec), pruner=pruner_for(spec)
    )


def slot_total(spec: RunSpec) -> int:
    """The number of slots: grid cells, or TPE trials."""
    if spec.definition.kind == "tune":
        return spec.budget.n_trials
    return len(cells(spec.definition, spec.budget))


def held_slots(study: optuna.Study) -> set[str]:
    """The slots that a counting trial holds (see :mod:`workbench.studies.storage`)."""
    below = st.retry_below(study)
    slots = (t.user_attrs.get(SLOT) for t in study.get_trials(deepcopy=False) if st.counts(t, below))
    return {str(slot) for slot in slots if slot is not None}


def progress_of(study: optuna.Study, spec: RunSpec) -> Progress:
    """Slot counts from the storage (one read)."""
    trials = study.get_trials(deepcopy=False)
    below = st.retry_below(study)
    held = [t for t in trials if st.counts(t, below)]
    finished = [t for t in held if st.status_of(t) in ("done", "failed", "pruned")]
    total = slot_total(spec)
    if spec.definition.kind != "tune":
        keys = {c.key for c in cells(spec.definition, spec.budget)}
        finished = [t for t in finished if t.user_attrs.get(SLOT) in keys]
    return Progress(
        total=total,
        done=min(total, len(finished)),
        failed=sum(st.status_of(t) == "failed" for t in finished),
        running=sum(t.state == TrialState.RUNNING for t in held),
    )


def trials_table(study: optuna.Study) -> list[dict[str, Any]]:
    """One row per trial: number, slot, status, reason, value, metrics, timings (for status/summary)."""
    rows = []
    for t in study.get_trials(deepcopy=False):
        rows.append(
            {
                "number": t.number,
                "slot": t.user_attrs.get(SLOT),
                "status": st.status_of(t),
                "reason": t.user_attrs.get(REASON),
                "value": t.value if t.state == TrialState.COMPLETE else None,
                "params": dict(t.params),
                "cell": t.user_attrs.get(CELL),
                "metrics": dict(t.user_attrs.get(METRICS) or {}),
                "timings": dict(t.user_attrs.get(TIMINGS) or {}),
                "info": dict(t.user_attrs.get(INFO) or {}),
                "run_id": t.user_attrs.get(RUN_ID),
                "host": t.user_attrs.get(HOST),
                "pid": t.user_attrs.get(PID),
                "heartbeat": t.user_attrs.get(HEARTBEAT),
                "reference": t.user_attrs.get(REFERENCE),
            }
        )
    return rows
