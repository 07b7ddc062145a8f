"""Result snapshots: the stored leaderboard or a study's summary, with its provenance, as a small JSON file.

A snapshot is what the README and the docs publish (:mod:`workbench.studies.report` renders it); it is
written from the stores as they are, read-only: nothing is trained, evaluated, computed or logged. Its
numbers are those of :func:`~workbench.studies.leaderboard.rank_stored` (the board) or
:func:`~workbench.studies.results.summarize_study` (a study); its provenance is read from the MLflow
runs behind them (:func:`run_provenance`): the git sha, CPU and data hash every run records
(:func:`workbench.tracking.provenance`), the command that created the study runs, their dates, the
board's wall-clock and the run ids. Runs that do not record their CPU are counted, and the machine
writing the snapshot is named beside them as ``cpu_at_snapshot``, never as theirs.

Files: ``studies/published/leaderboard-<profile>.json`` and ``studies/published/study-<name>-<profile>.json``,
sorted keys, two-space indent, NaN as null (:func:`dumps`), so the same stores give the same bytes.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import tempfile
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import mlflow
from mlflow.entities import Run

from workbench.paths import project_root
from workbench.redact import mask_text, mask_uri
from workbench.studies import storage as st
from workbench.studies.baselines import stored
from workbench.studies.board_spec import Leaderboard, strategy_spec
from workbench.studies.board_verdicts import Standings
from workbench.studies.context import RunSpec
from workbench.studies.leaderboard import rank_stored
from workbench.studies.published import FORMAT, published_dir
from workbench.studies.records import load_study, progress_of, trials_table
from workbench.studies.results import summarize_study
from workbench.tags import PARENT_ATTR, PARENT_RUN_ID
from workbench.tracking import cpu_info, quiet_mlflow, resolve_tracking_uri

_BATCH = 100  # run ids per MLflow search


def leaderboard_file(profile: str, root: Path | None = None) -> Path:
    return published_dir(root) / f"leaderboard-{profile}.json"


def study_file(name: str, profile: str, root: Path | None = None) -> Path:
    return published_dir(root) / f"study-{name}-{profile}.json"


def finite(value: Any) -> Any:
    """``value`` with every non-finite float (NaN, inf) replaced by None, nested; tuples as lists."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def dumps(snapshot: Mapping[str, Any]) -> str:
    """The snapshot's bytes: sorted keys, two-space indent, a final newline, no NaN."""
    return json.dumps(finite(snapshot), sort_keys=True, indent=2, allow_nan=False) + "\n"


def write(snapshot: Mapping[str, Any], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(dumps(snapshot))
    return path


# --- provenance from the MLflow runs ---------------------------------------------------------------------


def _iso(ms: int | None) -> str | None:
    if ms is None:
        return None
    return dt.datetime.fromtimestamp(ms / 1000, tz=dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def fetch_runs(client: mlflow.MlflowClient, run_ids: Iterable[str]) -> dict[str, Run]:
    """The runs of ``run_ids`` that exist in the store (searched in batches over every experiment)."""
    wanted = sorted({r for r in run_ids if r})
    if not wanted:
        return {}
    exps = [e.experiment_id for e in client.search_experiments()]
    out: dict[str, Run] = {}
    for i in range(0, len(wanted), _BATCH):
        chunk = wanted[i : i + _BATCH]
        flt = "attributes.run_id IN ({})".format(", ".join(f"'{r}'" for r in chunk))
        for run in client.search_runs(exps, filter_string=flt, max_results=len(chunk)):
            out[run.info.run_id] = run
    return out


def _study_command(client: mlflow.MlflowClient, run_id: str) -> str | None:
    """The command line recorded in a study parent run's ``provenance.json`` (None when absent)."""
    with tempfile.TemporaryDirectory() as tmp:
        try:
            local = client.download_artifacts(run_id, "provenance.json", tmp)
            record = json.loads(Path(local).read_text())
        except (mlflow.exceptions.MlflowException, OSError, ValueError):
            return None
    command = record.get("command") if isinstance(record, dict) else None
    return mask_text(str(command)) if command else None


def run_provenance(
    client: mlflow.MlflowClient, runs: Mapping[str, Run], study_runs: Sequence[str]
) -> dict[str, Any]:
    """What the runs record about how they were made: git shas, CPUs, data hashes, commands, dates.

    ``study_runs`` are the study parent runs (their ``provenance.json`` holds the command that created
    them). ``runs_without_cpu`` counts the runs with a provenance record but no CPU in it;
    ``cpu_at_snapshot`` then names the machine that writes the snapshot (else None).
    """
    shas: set[str] = set()
    cpus: set[tuple[str, int]] = set()
    hashes: set[str] = set()
    without_cpu = 0
    starts: list[int] = []
    ends: list[int] = []
    for run in runs.values():
        params = run.data.params
        if params.get("git_sha"):  # a run with a provenance record (trial runs hold their cell only)
            shas.add(params["git_sha"])
            if params.get("cpu_model") and str(params.get("cpu_cores", "")).isdigit():
                cpus.add((params["cpu_model"], int(params["cpu_cores"])))
            else:
                without_cpu += 1
        for part in str(params.get("data_hash") or "").split(","):
            if part and part != "None":
                hashes.add(part)
        if run.info.start_time is not None:
            starts.append(int(run.info.start_time))
        if run.info.end_time is not None:
            ends.append(int(run.info.end_time))
    commands = sorted({c for r in study_runs if r in runs and (c := _study_command(client, r)) is not None})
    here = cpu_info()
    return {
        "git_shas": sorted(shas),
        "cpu": [{"model": m, "cores": c} for m, c in sorted(cpus)],
        "runs_without_cpu": without_cpu,
        "cpu_at_snapshot": {"model": here["model"], "cores": here["cores"]} if without_cpu else None,
        "data_hash": sorted(hashes),
        "commands": commands,
        "runs": len(runs),
        "first_run_start": _iso(min(starts)) if starts else None,
        "last_run_end": _iso(max(ends)) if ends else None,
        "date": (_iso(max(ends)) or "")[:10] or None,
    }


def _wall_clock_s(run: Run | None) -> float | None:
    """A finished run's start to end in seconds (resumed runs: first start to last end), else None."""
    if run is None or run.info.status != "FINISHED" or run.info.end_time is None:
        return None
    return (int(run.info.end_time) - int(run.info.start_time)) / 1000.0


def _client(spec: RunSpec) -> tuple[mlflow.MlflowClient, str]:
    quiet_mlflow()
    uri = resolve_tracking_uri(spec.config().tracking.mlflow_uri)
    return mlflow.MlflowClient(uri), mask_uri(uri)


def _study_runs(study: Any) -> tuple[str | None, list[str], list[int]]:
    """A study's parent run, the runs of its trials (trial, expert and student runs) and its seeds."""
    ids: list[str] = []
    seeds: set[int] = set()
    for t in trials_table(study):
        if t["status"] != "done":
            continue
        info = t["info"]
        ids += [str(v) for v in (t["run_id"], info.get("expert_run_id"), info.get("student_run_id")) if v]
        seed = (t["cell"] or {}).get("seed", t["params"].get("seed"))
        if seed is not None:
            seeds.add(int(seed))
    parent = study.user_attrs.get(PARENT_ATTR)
    return (None if parent is None else str(parent)), ids, sorted(seeds)


def _baseline_runs(record: Mapping[str, Any] | None) -> dict[tuple[str, str], str]:
    """(cycle level, baseline key) -> its run id, from a study's baseline record."""
    out: dict[tuple[str, str], str] = {}
    for level, entry in ((record or {}).get("targets") or {}).items():
        for key, run in (entry.get("runs") or {}).items():
            if run.get("run_id"):
                out[(str(level), str(key))] = str(run["run_id"])
    return out


# --- the leaderboard ----------------------------------------------------------------------------------


def _portable(vehicle: Mapping[str, str]) -> dict[str, str]:
    """The board's vehicle with its file relative to the checkout when it lies inside it (a committed
    snapshot names no machine's paths)."""
    out = dict(vehicle)
    if "file" in out:
        path = Path(out["file"])
        root = project_root()
        if path.is_absolute() and path.is_relative_to(root):
            out["file"] = str(path.relative_to(root))
    return out


def leaderboard_snapshot(
    board: Leaderboard,
    profile: str,
    command: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    trainer: str | None = None,
    vehicle: str | None = None,
) -> dict[str, Any]:
    """The stored board of ``profile`` as a snapshot (module docstring): rows with their rank in their
    cycle and their run, verdicts, the vehicle they ran on (name, file, content hash) and provenance.
    ``trainer`` and ``vehicle`` as the board ran (``leaderboard --trainer/--vehicle``). Read-only."""
    standings: Standings = rank_stored(
        board, profile, storage_url, overrides, trainer=trainer, vehicle=vehicle
    )
    specs = [
        strategy_spec(board, s, profile, storage_url, overrides, trainer=trainer, vehicle=vehicle)
        for s in board.strategies
    ]
    client, uri = _client(specs[0])
    study_parents: dict[str, str] = {}
    run_ids: list[str] = []
    seeds: set[int] = set()
    baselines: dict[tuple[str, str], str] = {}
    for strategy, spec in zip(board.strategies, specs, strict=True):
        try:
            study = load_study(spec)
        except KeyError:  # not run yet: its rows are empty
            continue
        parent, ids, study_seeds = _study_runs(study)
        if parent is not None:
            study_parents[strategy.key] = parent
        run_ids += ids
        seeds.update(study_seeds)
        if not baselines:  # the board's baseline rows come from the first stored record (collect)
            baselines = _baseline_runs(stored(study))
    runs = fetch_runs(client, [*run_ids, *study_parents.values(), *baselines.values()])
    boards = sorted(
        {p for r in study_parents.values() if r in runs and (p := runs[r].data.tags.get(PARENT_RUN_ID))}
    )
    board_runs = fetch_runs(client, boards)
    rows: list[dict[str, Any]] = []
    rank, last = 0, ("", "")
    for row in standings.rows:
        here = (row.cycle_set, row.cycle)
        rank = 1 if here != last else rank + 1
        last = here
        run_id = study_parents.get(row.key) if row.learned else baselines.get((row.cycle, row.key))
        rows.append({**row.to_json(), "key": row.key, "learned": row.learned, "rank": rank, "run_id": run_id})
    verdicts = [
        {
            **v.to_json(),
            "strategy": v.strategy,
            "learned": v.learned,
            "baseline": v.baseline,
            "n": v.n,
            "test": v.test,
        }
        for v in standings.verdicts
    ]
    prov = run_provenance(client, runs, list(study_parents.values()))
    prov.update(
        {
            "profile": profile,
            "seeds": sorted(seeds),
            "snapshot_command": mask_text(command),
            "leaderboard_run_ids": boards,
            "wall_clock_s": _wall_clock_s(board_runs[boards[0]]) if len(boards) == 1 else None,
            "study_run_ids": dict(sorted(study_parents.items())),
            "mlflow_uri": uri,
            "storage": st.storage_id(storage_url),
        }
    )
    return {
        "kind": "leaderboard",
        "format": FORMAT,
        "title": standings.title,
        "profile": profile,
        "complete": standings.complete,
        "notes": list(standings.notes),
        "rows": rows,
        "verdicts": verdicts,
        "vehicle": _portable(standings.vehicle),
        "provenance": prov,
    }


# --- a study ---------------------------------------------------------------------------------------------


def study_snapshot(spec: RunSpec, command: str) -> dict[str, Any]:
    """A study's summary (conditions, claims with their p-values, baselines) and provenance. Read-only:
    a study whose baselines were never computed is published without them."""
    study = load_study(spec)
    summary = summarize_study(spec, study)
    progress = progress_of(study, spec)
    client, uri = _client(spec)
    parent, ids, seeds = _study_runs(study)
    runs = fetch_runs(client, [*ids, *([parent] if parent else []), *_baseline_runs(stored(study)).values()])
    claims = [
        {
            "statement": v.statement,
            "target": v.target,
            "metric": v.metric,
            "supported": v.supported,
            "p_values": [t.get("p_value") for t in v.tests],
            "condition": v.condition,
            "relation": v.relation,
            "text": v.text,
        }
        for v in summary.verdicts
    ]
    prov = run_provenance(client, runs, [parent] if parent else [])
    prov.update(
        {
            "profile": spec.profile,
            "seeds": seeds,
            "snapshot_command": mask_text(command),
            "study_run_id": parent,
            "wall_clock_s": _wall_clock_s(runs.get(parent or "")),
            "mlflow_uri": uri,
            "storage": st.storage_id(spec.storage_url),
        }
    )
    defn = spec.definition
    return {
        "kind": "study",
        "format": FORMAT,
        "study": defn.name,
        "title": defn.title,
        "profile": spec.profile,
        "optuna_study": spec.name,
        "complete": progress.done >= progress.total,
        "cells": {"total": progress.total, "done": progress.done, "failed": progress.failed},
        "conditions": summary.table.to_dicts(),
        "claims": claims,
        "baselines": list(summary.baselines),
        "failed": list(summary.failed),
        "best": summary.best,
        "provenance": prov,
    }
