"""Load a finished study from the MLflow store into :class:`~workbench.figures.builders.StudyData`.

This is the only I/O of the dashboards. It reads what the study runner and the agents logged:

* the study's FINISHED trial runs (``workbench.role=trial``, ``workbench.study=<study>``,
  ``workbench.profile=<profile>``, ``workbench.cell``) and the student run each links
  (``workbench.student_run_id``; a student shared between studies is trained by one of them and linked
  by all); stores without links: agent runs tagged with the study, ``workbench.role`` in
  ``student``/``scratch``. Either way the student's ``factor.<name>`` tags (else its cell's levels),
  ``workbench.seed``, ``workbench.cycle`` (the TDC id) and ``workbench.cell`` place it; only FINISHED
  runs count and, should a cell have several (a resumed study), the newest;
* their metric histories ``episode/total_reward`` (learning curve) and ``train/*`` losses, final
  metrics ``eval/<cycle>/<name>``, and the artifact ``trajectories/<cycle>.parquet``;
* baseline runs (``workbench.role=baseline``, ``workbench.baseline``, ``workbench.cycle``,
  ``workbench.objective=reward``) for the DP and ECMS overlays.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Mapping
from pathlib import Path

import mlflow
import numpy as np
import polars as pl
from mlflow.entities import Run

from workbench.figures.builders import StudentRun, StudyData
from workbench.tags import (
    BASELINE,
    CYCLE,
    OBJECTIVE,
    PROFILE,
    ROLE,
    RUN_CELL,
    SEED,
    STUDENT_RUN_ID,
    STUDY,
    factor_tag,
)
from workbench.tracking import quiet_mlflow

LOSS_KEYS = ("loss", "value_loss", "policy_gradient_loss", "entropy_loss")
BASELINES = ("dp", "ecms")


@dataclasses.dataclass(frozen=True)
class StudyLayout:
    """How a study's factor levels become figure labels, in display order."""

    factor: str
    labels: Mapping[str, str]  # factor level (as tagged) -> label


LAYOUTS: dict[str, StudyLayout] = {
    "source_count": StudyLayout("n_source", {"5": "5 SDC", "10": "10 SDC", "20": "20 SDC"}),
    "target_inclusion": StudyLayout(
        "include_targets", {"true": "SDC include TDC", "false": "SDC exclude TDC"}
    ),
    "transfer_vs_scratch": StudyLayout("init", {"expert": "PPO with TL", "scratch": "PPO without TL"}),
}


class NoStudyRunsError(LookupError):
    """The store holds no finished runs of the requested study and profile."""


def _search(client: mlflow.MlflowClient, filter_string: str) -> list[Run]:
    experiments = [e.experiment_id for e in client.search_experiments()]
    runs: list[Run] = []
    token: str | None = None
    while True:
        page = client.search_runs(
            experiments,
            filter_string,
            max_results=1000,
            order_by=["attributes.start_time DESC"],
            page_token=token,
        )
        runs.extend(page)
        token = page.token
        if not token:
            return runs


def studies_in_store(client: mlflow.MlflowClient) -> list[tuple[str, str]]:
    """``(study, profile)`` pairs that have a parent run in the store, newest first, without repeats."""
    seen: list[tuple[str, str]] = []
    for run in _search(client, f"tags.`{ROLE}` = 'study'"):
        key = (run.data.tags.get(STUDY, ""), run.data.tags.get(PROFILE, ""))
        if key[0] and key not in seen:
            seen.append(key)
    return seen


def parent_run_id(client: mlflow.MlflowClient, study: str, profile: str) -> str | None:
    """The newest parent run of a study and profile."""
    flt = f"tags.`{ROLE}` = 'study' and tags.`{STUDY}` = '{study}'"
    flt += f" and tags.`{PROFILE}` = '{profile}'"
    runs = _search(client, flt)
    return runs[0].info.run_id if runs else None


def cell_levels(cell: str) -> dict[str, str]:
    """Factor levels of a ``workbench.cell`` tag (``n_source=20,target=TDC1,seed=0``): the cell names every
    factor, also those with a single level, which get no ``factor.<name>`` tag."""
    return dict(part.split("=", 1) for part in cell.split(",") if "=" in part)


def _history(client: mlflow.MlflowClient, run_id: str, key: str) -> np.ndarray:
    points = sorted(client.get_metric_history(run_id, key), key=lambda m: (m.step, m.timestamp))
    return np.asarray([m.value for m in points], dtype=np.float64)


def _trajectory(client: mlflow.MlflowClient, run_id: str, cycle_id: str) -> pl.DataFrame | None:
    quiet_mlflow()
    path = f"trajectories/{cycle_id}.parquet"
    with tempfile.TemporaryDirectory(prefix="wb-fig-") as tmp:
        try:
            local = client.download_artifacts(run_id, path, tmp)
        except (OSError, mlflow.exceptions.MlflowException):
            return None
        return pl.read_parquet(Path(local))


def baseline_trajectories(
    client: mlflow.MlflowClient, cycle_ids: tuple[str, ...]
) -> dict[tuple[str, str], pl.DataFrame]:
    """The newest tracked trajectory of each baseline (DP, ECMS; objective eq. 7) on each cycle."""
    out: dict[tuple[str, str], pl.DataFrame] = {}
    for name in BASELINES:
        for cycle_id in cycle_ids:
            flt = (
                f"tags.`{ROLE}` = 'baseline' and tags.`{BASELINE}` = '{name}' "
                f"and tags.`{CYCLE}` = '{cycle_id}' and tags.`{OBJECTIVE}` = 'reward' "
                "and attributes.status = 'FINISHED'"
            )
            runs = _search(client, flt)
            if runs:
                traj = _trajectory(client, runs[0].info.run_id, cycle_id)
                if traj is not None:
                    out[(name, cycle_id)] = traj
    return out


def load_study(client: mlflow.MlflowClient, study: str, profile: str) -> StudyData:
    """Every finished student/scratch run of ``study`` and ``profile`` with its curves and trajectory."""
    layout = LAYOUTS.get(study)
    if layout is None:
        raise KeyError(
            f"no figures are defined for study {study!r}; studies with figures: {', '.join(LAYOUTS)}"
        )
    flt = f"tags.`{STUDY}` = '{study}' and tags.`{PROFILE}` = '{profile}' and attributes.status = 'FINISHED'"
    found = _search(client, flt)
    newest: dict[str, Run] = {}
    for trial in found:  # newest first: a trial run links the student it used (maybe another study's)
        linked = trial.data.tags.get(STUDENT_RUN_ID)
        cell = trial.data.tags.get(RUN_CELL)
        if trial.data.tags.get(ROLE) != "trial" or linked is None or cell is None:
            continue
        if cell not in newest:
            student = client.get_run(linked)
            if student.info.status == "FINISHED":
                newest[cell] = student
    for run in found:  # stores from before the link: the study's own student runs, newest first
        if run.data.tags.get(ROLE) in ("student", "scratch"):
            newest.setdefault(run.data.tags.get(RUN_CELL, run.info.run_id), run)
    if not newest:
        raise NoStudyRunsError(f"no finished runs of study {study!r} (profile {profile!r}) in the store")
    runs: list[StudentRun] = []
    target_order: dict[str, str] = {}
    for run in newest.values():
        tags = run.data.tags
        levels_of_cell = cell_levels(tags.get(RUN_CELL, ""))
        level = tags.get(factor_tag(layout.factor), levels_of_cell.get(layout.factor, ""))
        cycle_id = tags.get(CYCLE, "")
        target_order[tags.get(factor_tag("target"), levels_of_cell.get("target", cycle_id))] = cycle_id
        metrics = {
            k.split("/", 2)[2]: v for k, v in run.data.metrics.items() if k.startswith(f"eval/{cycle_id}/")
        }
        losses = {k: _history(client, run.info.run_id, f"train/{k}") for k in LOSS_KEYS}
        runs.append(
            StudentRun(
                run_id=run.info.run_id,
                level=layout.labels.get(level, level),
                target=cycle_id,
                seed=int(tags.get(SEED, "0")),
                trajectory=_trajectory(client, run.info.run_id, cycle_id),
                episode_rewards=_history(client, run.info.run_id, "episode/total_reward"),
                losses={k: v for k, v in losses.items() if v.size},
                metrics=metrics,
            )
        )
    present = {r.level for r in runs}
    levels = tuple(label for label in layout.labels.values() if label in present)
    levels += tuple(sorted(present - set(levels)))
    targets = tuple(target_order[k] for k in sorted(target_order))
    runs.sort(key=lambda r: (levels.index(r.level), targets.index(r.target), r.seed))
    labels = {cycle: name for name, cycle in target_order.items() if name != cycle}
    return StudyData(study, levels, targets, tuple(runs), baseline_trajectories(client, targets), labels)
