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
* the env config the runs were trained and evaluated with, from their ``cfg.env.*`` params (every run's
  provenance logs its resolved config so), and the dataset their cycle ids resolve in (``cfg.data.dataset``);
* baseline runs (``workbench.role=baseline``, ``workbench.baseline``, ``workbench.cycle``,
  ``workbench.objective=reward``) for the DP and baseline overlays, only those whose own ``cfg.env.*``
  params give the study's env config and whose ``grid.*`` params the default DP grid: another config's
  DP is another optimum. What is missing is computed by :mod:`workbench.figures.overlays`;
* the study's summary (:func:`load_results`): the parent run's ``results/`` artifacts, written when the
  study completed, else ``studies/results/<study>-<profile>/claims.json``.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import polars as pl
from mlflow.entities import Run

from workbench.baselines import BASELINES, DpGrid
from workbench.config import EnvConfig, from_mapping
from workbench.figures.builders import BaselineTrace, StudentRun, StudyData
from workbench.paths import studies_dir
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
ENV_PARAM_PREFIX = "cfg.env."  # provenance_params' flattened ``config.env`` section
DATASET_PARAM = "cfg.data.dataset"
GRID_PARAM_PREFIX = "grid."  # workbench.baselines.suite.log_run's DP grid params


@dataclasses.dataclass(frozen=True)
class StudyLayout:
    """How a study's factor levels become figure labels, in display order."""

    factor: str
    labels: Mapping[str, str]  # factor level (as tagged) -> label
    missing: str = ""  # the label of a run whose cell lacks the factor (cross_vehicle: scratch, no source)


LAYOUTS: dict[str, StudyLayout] = {
    "source_count": StudyLayout("n_source", {"5": "5 SDC", "10": "10 SDC", "20": "20 SDC"}),
    "target_inclusion": StudyLayout(
        "include_targets", {"true": "SDC include TDC", "false": "SDC exclude TDC"}
    ),
    "transfer_vs_scratch": StudyLayout("init", {"expert": "PPO with TL", "scratch": "PPO without TL"}),
    # one page per target vehicle (:func:`target_vehicles`); a level per source vehicle, and scratch
    # (a source vehicle without a label here shows by its name)
    "cross_vehicle": StudyLayout(
        "source_vehicle",
        {
            "paper": "from paper",
            "fastsim-2016-toyota-prius-two-fwd": "from Prius Two",
            "fastsim-2016-toyota-highlander-hybrid": "from Highlander",
        },
        missing="PPO without TL",
    ),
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


def run_env(run: Run) -> EnvConfig | None:
    """The env config a run logged in its ``cfg.env.*`` params; None when it logged none."""
    values = {
        k[len(ENV_PARAM_PREFIX) :]: v for k, v in run.data.params.items() if k.startswith(ENV_PARAM_PREFIX)
    }
    if not values:
        return None
    return from_mapping(EnvConfig, values, f"run {run.info.run_id} params {ENV_PARAM_PREFIX}*")


def study_env(runs: Sequence[Run]) -> EnvConfig | None:
    """The one env config of a study's runs (None: none of them logged one); an error naming two runs
    and the field where they differ, should they disagree (its figures compare against one DP)."""
    found: tuple[Run, EnvConfig] | None = None
    for run in runs:
        env = run_env(run)
        if env is None:
            continue
        if found is None:
            found = (run, env)
        elif env != found[1]:
            first, other = dataclasses.asdict(found[1]), dataclasses.asdict(env)
            field = next(k for k in first if first[k] != other[k])
            raise ValueError(
                f"the study's runs use different env configs: run {found[0].info.run_id} has "
                f"{ENV_PARAM_PREFIX}{field}={first[field]!r}, run {run.info.run_id} has {other[field]!r}; "
                "its figures compare every run with one DP optimum, so they need one env config"
            )
    return None if found is None else found[1]


def _default_grid(run: Run) -> bool:
    """The baseline run used the default DP grid (the one :mod:`workbench.figures.overlays` computes with)."""
    grid = dataclasses.asdict(DpGrid())
    for key, value in run.data.params.items():
        if key.startswith(GRID_PARAM_PREFIX):
            name = key[len(GRID_PARAM_PREFIX) :]
            if name not in grid or abs(float(value) - float(grid[name])) > 1e-12:
                return False
    return True


def baseline_trajectories(
    client: mlflow.MlflowClient, cycle_ids: tuple[str, ...], env: EnvConfig | None
) -> dict[tuple[str, str], BaselineTrace]:
    """The newest tracked run of each baseline (objective eq. 7) on each cycle made with ``env`` and the
    default DP grid, with its trajectory and metrics. ``env`` None (the study logged none): no baseline
    run can be told to fit, so none is read."""
    out: dict[tuple[str, str], BaselineTrace] = {}
    if env is None:
        return out
    for name in BASELINES:
        for cycle_id in cycle_ids:
            flt = (
                f"tags.`{ROLE}` = 'baseline' and tags.`{BASELINE}` = '{name}' "
                f"and tags.`{CYCLE}` = '{cycle_id}' and tags.`{OBJECTIVE}` = 'reward' "
                "and attributes.status = 'FINISHED'"
            )
            for run in _search(client, flt):
                if run_env(run) != env or not _default_grid(run):
                    continue
                traj = _trajectory(client, run.info.run_id, cycle_id)
                if traj is not None:
                    out[(name, cycle_id)] = BaselineTrace(
                        name, cycle_id, traj, dict(run.data.metrics), run.info.run_id, run.info.experiment_id
                    )
                    break
    return out


def target_vehicles(client: mlflow.MlflowClient, study: str, profile: str) -> tuple[str, ...]:
    """The target vehicles (``target_vehicle`` cell levels) of a study's finished trial runs, sorted;
    empty for a study without them. Each gets its own page: its runs share one env and one DP."""
    flt = f"tags.`{STUDY}` = '{study}' and tags.`{PROFILE}` = '{profile}' and attributes.status = 'FINISHED'"
    found = {cell_levels(r.data.tags.get(RUN_CELL, "")).get("target_vehicle") for r in _search(client, flt)}
    return tuple(sorted(v for v in found if v))


def load_study(
    client: mlflow.MlflowClient, study: str, profile: str, target_vehicle: str | None = None
) -> StudyData:
    """Every finished student/scratch run of ``study`` and ``profile`` with its curves and trajectory;
    with ``target_vehicle``, only the runs whose cell has that target vehicle."""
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
    if target_vehicle is not None:
        newest = {c: r for c, r in newest.items() if cell_levels(c).get("target_vehicle") == target_vehicle}
    if not newest:
        on = "" if target_vehicle is None else f" on target vehicle {target_vehicle!r}"
        raise NoStudyRunsError(f"no finished runs of study {study!r} (profile {profile!r}){on} in the store")
    runs: list[StudentRun] = []
    target_order: dict[str, str] = {}
    for run in newest.values():
        tags = run.data.tags
        levels_of_cell = cell_levels(tags.get(RUN_CELL, ""))
        level = tags.get(factor_tag(layout.factor), levels_of_cell.get(layout.factor, "")) or layout.missing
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
                experiment_id=run.info.experiment_id,
            )
        )
    present = {r.level for r in runs}
    levels = tuple(label for label in layout.labels.values() if label in present)
    levels += tuple(sorted(present - set(levels)))
    targets = tuple(target_order[k] for k in sorted(target_order))
    runs.sort(key=lambda r: (levels.index(r.level), targets.index(r.target), r.seed))
    labels = {cycle: name for name, cycle in target_order.items() if name != cycle}
    students = list(newest.values())
    env = study_env(students)
    datasets = {r.data.params[DATASET_PARAM] for r in students if DATASET_PARAM in r.data.params}
    parent = parent_run_id(client, study, profile)
    return StudyData(
        study,
        levels,
        targets,
        tuple(runs),
        baseline_trajectories(client, targets, env),
        labels,
        env=env,
        dataset=min(datasets) if datasets else "cmap",
        parent_run_id=parent,
        parent_experiment_id=None if parent is None else client.get_run(parent).info.experiment_id,
        notes=()
        if env is not None
        else (f"the runs log no env config ({ENV_PARAM_PREFIX}*): no baseline overlays",),
    )


@dataclasses.dataclass(frozen=True)
class StudyResults:
    """A study's summary as its runner wrote it (read generically, so new metrics and claims show).

    ``conditions``: one row per condition and metric (the condition's factor levels, ``metric``,
    ``mean``, ``ci_low``, ``ci_high``, ``n``); ``claims``: one verdict per claim and target (``statement``,
    ``target``, ``metric``, ``supported``, ``text``, ``tests`` with their ``p_value``); ``source``: where
    it was read from.
    """

    source: str
    conditions: tuple[dict[str, Any], ...]
    claims: tuple[dict[str, Any], ...]
    failed: tuple[dict[str, Any], ...] = ()


def _rows(value: object, source: str, field: str, required: tuple[str, ...]) -> tuple[dict[str, Any], ...]:
    if not isinstance(value, list) or not all(isinstance(v, dict) for v in value):
        raise ValueError(f"{source}: field {field!r} should be a list of tables, got {str(value)[:200]!r}")
    for i, row in enumerate(value):
        missing = [k for k in required if k not in row]
        if missing:
            raise ValueError(f"{source}: {field}[{i}] lacks {', '.join(missing)}: {str(row)[:200]!r}")
    return tuple(value)


def _parse_results(claims_doc: object, conditions: list[dict[str, Any]] | None, source: str) -> StudyResults:
    """``claims.json`` as the runner writes it: the whole summary (a table with ``conditions`` and
    ``claims``) or, as the parent run's ``results/claims.json``, the list of claims alone."""
    failed: object = []
    if isinstance(claims_doc, dict):
        claims = claims_doc.get("claims", [])
        failed = claims_doc.get("failed") or []
        if "conditions" in claims_doc:
            conditions = claims_doc["conditions"]
    else:
        claims = claims_doc
    return StudyResults(
        source,
        _rows(conditions or [], source, "conditions", ("metric", "mean")),
        _rows(claims, source, "claims", ("statement",)),
        _rows(failed, source, "failed", ()),
    )


def load_results(
    client: mlflow.MlflowClient,
    parent: str | None,
    study: str,
    profile: str,
    results_root: Path | None = None,
) -> StudyResults | None:
    """The study's summary: its parent run's ``results/`` artifacts (``claims.json`` and
    ``summary.parquet``), else the runner's file ``<results_root>/<study>-<profile>/claims.json``
    (default root ``studies/results``); None when neither exists (the study is not complete yet)."""
    if parent is not None:
        names = {a.path for a in client.list_artifacts(parent, "results")}
        if "results/claims.json" in names:
            with tempfile.TemporaryDirectory(prefix="wb-fig-") as tmp:
                doc = json.loads(
                    Path(client.download_artifacts(parent, "results/claims.json", tmp)).read_text()
                )
                conditions = None
                if "results/summary.parquet" in names:
                    table = client.download_artifacts(parent, "results/summary.parquet", tmp)
                    conditions = pl.read_parquet(Path(table)).to_dicts()
            return _parse_results(doc, conditions, f"MLflow run {parent} artifacts results/")
    path = (results_root or studies_dir() / "results") / f"{study}-{profile}" / "claims.json"
    if path.is_file():
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not JSON ({exc})") from exc
        return _parse_results(doc, None, str(path))
    return None
