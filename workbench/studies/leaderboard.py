"""The leaderboard run: learned strategies and the deterministic baselines ranked on three cycle sets.

What the board holds and how each strategy's study is set up: :mod:`workbench.studies.board_spec`; the
rows and the claims tested on them: :mod:`workbench.studies.board_verdicts`; the zero-shot held-out
evaluation: :mod:`workbench.studies.board_held_out`.

Training goes through the study runner: each learned strategy is one transfer study, prepared with
:func:`workbench.studies.runner.prepare`, its cells and its experts' held-out rollouts run by one pool
of workers for the whole board (:mod:`workbench.studies.board_schedule`), then finished with
:func:`workbench.studies.runner.run` (summary, baselines); so it resumes, reuses experts and students
through the registries of the storage and is tracked in MLflow (the studies' parent runs nest under one
leaderboard run per profile and storage, which holds the board's JSON, one metric per row and the
phases' seconds, :data:`TIMINGS_FILE`). Targets and certification cycles are transfer cells: a student
per seed trains on that cycle for ``student_episodes`` episodes; the held-out cycles are the experts'
zero-shot rollouts. :func:`run_leaderboard` trains what is missing and ranks; :func:`rank_stored` ranks
what the stores hold, read-only.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import polars as pl
from mlflow.entities import Metric, RunTag

from workbench.data.vehicles import NAME_KEYED_HASHES, read_vehicle, vehicle_hash, vehicle_path
from workbench.studies import mlruns
from workbench.studies import runner as study_runner
from workbench.studies import storage as st
from workbench.studies.baselines import ensure_baselines, stored
from workbench.studies.board_held_out import evaluate_held_out, expert_runs, held_out_metrics
from workbench.studies.board_schedule import run_board
from workbench.studies.board_spec import Leaderboard, board_cycles, checked_specs, held_out_levels
from workbench.studies.board_verdicts import (
    BASELINE_STRATEGIES,
    ROW_METRICS,
    Row,
    Standings,
    baseline_row,
    charge_rule,
    learned_row,
    ranked,
    verdicts,
)
from workbench.studies.context import RunSpec
from workbench.studies.records import load_study
from workbench.studies.results import trial_rows
from workbench.tags import (
    LEADERBOARD_STUDIES,
    PARENT_RUN_ID,
    PROFILE,
    ROLE,
    STORAGE,
    TRIAL_STATUS,
    VEHICLE,
    VEHICLE_HASH,
)

TIMINGS_FILE = "leaderboard_timings.json"  # on the leaderboard's run: the last invocation's phases


def collect(board: Leaderboard, profile: str, specs: Sequence[RunSpec]) -> tuple[list[Row], list[str]]:
    """Rows from the strategies' study storages (done trials; the experts' zero-shot evaluations on the
    held-out cycles) and the first stored baseline record."""
    cycles = board_cycles(board, profile)
    rows: list[Row] = []
    notes: list[str] = []
    record: dict[str, Any] | None = None
    for strategy, spec in zip(board.strategies, specs, strict=True):
        experts: list[Any] = []
        try:
            study = load_study(spec)
        except KeyError:  # this strategy's study was never started: its rows are empty (n = 0)
            notes.append(f"{spec.name}: not run yet")
            trials = done = pl.DataFrame()
        else:
            record = record or stored(study)
            trials, _ = trial_rows(study)
            done = trials.filter(pl.col("status") == "done") if not trials.is_empty() else trials
            if any(cycle_set == "held_out" for _, cycle_set in cycles):
                experts = expert_runs(spec, study)
        for level, cycle_set in cycles:
            if cycle_set == "held_out":
                metrics = held_out_metrics(experts, level)
                rows.append(learned_row(strategy, level, cycle_set, metrics))
                continue
            frame = done.filter(pl.col("target") == level) if "target" in done.columns else done.clear()
            metrics = {
                m: [float(v) for v in frame[m].to_list() if v is not None] if m in frame.columns else []
                for m in ROW_METRICS
            }
            rows.append(learned_row(strategy, level, cycle_set, metrics))
    if record is None:
        notes.append("no baselines yet: a strategy's study must complete before its baselines are computed")
    for level, cycle_set in cycles:
        runs = ((record or {}).get("targets", {}).get(level) or {}).get("runs", {})
        for key, _, _ in BASELINE_STRATEGIES:
            if key in runs:
                rows.append(baseline_row(key, level, cycle_set, runs[key]["metrics"]))
    return ranked(rows), notes


def board_vehicle(specs: Sequence[RunSpec]) -> dict[str, str]:
    """The board's vehicle (one for every strategy: :func:`check_sources`): its name, file and content
    hash, as the board's JSON, page and MLflow run record it."""
    vehicle = specs[0].config().env.vehicle
    return {
        "name": read_vehicle(vehicle).params.name,
        "file": str(vehicle_path(vehicle)),
        "content_hash": vehicle_hash(vehicle),
    }


def _leaderboard_run(
    spec: RunSpec, profile: str, storage_key: str, vehicle: dict[str, str]
) -> tuple[Any, str, str]:
    """The MLflow run of this leaderboard (profile, storage, vehicle): found by its tags, created the
    first time. A run without a vehicle tag is a board of the paper vehicle (boards ran on it alone
    before ``--vehicle``), if the paper file still holds its name-keyed content
    (:data:`~workbench.data.vehicles.NAME_KEYED_HASHES`)."""
    cfg = spec.config()
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    flt = (
        f"tags.`{ROLE}` = 'leaderboard' and tags.`{PROFILE}` = '{profile}' "
        f"and tags.`{STORAGE}` = '{storage_key}'"
    )
    found = client.search_runs(
        [exp_id], filter_string=flt, max_results=1000, order_by=["attributes.start_time ASC"]
    )
    digest = vehicle["content_hash"]
    untagged = digest in NAME_KEYED_HASHES and vehicle["name"] == "paper"
    mine = [
        r
        for r in found
        if r.data.tags.get(VEHICLE_HASH, digest if untagged else None) == digest
        and r.data.tags.get(VEHICLE, vehicle["name"]) == vehicle["name"]
    ]
    if mine:
        run_id = str(mine[0].info.run_id)
        mlruns.set_status(client, run_id, "RUNNING")
    else:
        tags = {
            ROLE: "leaderboard",
            PROFILE: profile,
            STORAGE: storage_key,
            VEHICLE: vehicle["name"],
            VEHICLE_HASH: digest,
        }
        run_id = str(client.create_run(exp_id, run_name=f"leaderboard-{profile}", tags=tags).info.run_id)
    return client, exp_id, run_id


def run_leaderboard(
    board: Leaderboard,
    profile: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    workers: int = 1,
    progress: bool = True,
    results_root: Path | None = None,
    trainer: str | None = None,
    vehicle: str | None = None,
) -> Standings:
    """Train what is missing through the study runner (one study per strategy), then rank (module doc).
    ``trainer``: the PPO strategies' trainer; ``vehicle``: the vehicle every strategy, baseline and
    evaluation runs on (:func:`~workbench.studies.board_spec.strategy_spec`)."""
    t0 = time.perf_counter()
    specs = checked_specs(board, profile, storage_url, overrides, results_root, trainer, vehicle)
    storage_key = st.storage_id(storage_url)
    on = board_vehicle(specs)
    client, _, run_id = _leaderboard_run(specs[0], profile, storage_key, on)
    studies: dict[str, str] = {}
    notes: list[str] = []
    complete = True
    timings: dict[str, Any] = {"workers": workers, "studies": {}}
    try:
        held_out = held_out_levels(board, profile)
        for spec in specs:  # every study exists before the workers start: they share one pool
            _, parent = study_runner.prepare(spec)
            client.set_tag(parent, PARENT_RUN_ID, run_id)
        t_pool = time.perf_counter()
        notes += [f"leaderboard: {e}" for e in run_board(specs, held_out, workers, progress)]
        timings["pool_s"] = time.perf_counter() - t_pool
        for strategy, spec in zip(board.strategies, specs, strict=True):
            t_study = time.perf_counter()
            left = study_runner.progress_of(load_study(spec), spec)
            more_work = left.done < left.total  # a crashed worker's cells: resumed here
            report = study_runner.run(
                spec, workers=workers if more_work else 1, progress=progress and more_work
            )
            t_held = time.perf_counter()
            if report.complete and held_out:  # zero-shot: the experts (what the workers missed) and baselines
                evaluate_held_out(spec, held_out)
                ensure_baselines(spec, load_study(spec), report.parent_run_id, extra=held_out)
            timings["studies"][strategy.key] = {
                "finish_s": t_held - t_study,
                "baselines_s": report.baselines_s,
                "held_out_s": time.perf_counter() - t_held,
            }
            studies[strategy.key] = report.parent_run_id
            complete = complete and report.complete
            notes += [f"{spec.name}: {e}" for e in report.errors]
            if not report.complete:
                p = report.progress
                notes.append(
                    f"{spec.name}: {p.done}/{p.total} cells done ({p.failed} failed); run again to resume"
                )
            if report.interrupted:  # SIGTERM / Ctrl-C inside the runner: resumable, nothing to rank yet
                raise KeyboardInterrupt(f"{spec.name} interrupted")
    except BaseException:
        mlruns.set_status(client, run_id, "KILLED")
        raise
    timings["wall_s"] = time.perf_counter() - t0
    client.log_text(run_id, json.dumps(timings, indent=2), TIMINGS_FILE)
    rows, more = collect(board, profile, specs)
    standings = Standings(
        board.title,
        profile,
        tuple(rows),
        tuple(verdicts(rows, charge_rule(board, specs), board.goal_gap_pct)),
        run_id,
        studies,
        complete,
        time.perf_counter() - t0,
        tuple(notes + more),
        on,
    )
    _log(client, run_id, board, standings)
    if complete:
        mlruns.set_status(client, run_id, "FINISHED")
    else:
        client.set_tag(run_id, TRIAL_STATUS, "incomplete")
        mlruns.set_status(client, run_id, "KILLED")
    return standings


def rank_stored(
    board: Leaderboard,
    profile: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    results_root: Path | None = None,
    trainer: str | None = None,
    vehicle: str | None = None,
) -> Standings:
    """Rank what the stores hold now, read-only: nothing is trained, evaluated or logged (``leaderboard
    --no-train``). A paper board takes hours; this shows the finished strategies while others train, or
    after an interruption. Incomplete studies are named in the notes with their cells done. ``trainer``
    and ``vehicle`` as in :func:`run_leaderboard` (they are part of the studies' keys)."""
    t0 = time.perf_counter()
    specs = checked_specs(board, profile, storage_url, overrides, results_root, trainer, vehicle)
    complete = True
    notes: list[str] = []
    for spec in specs:
        try:
            study = load_study(spec)
        except KeyError:  # collect names it "not run yet"
            complete = False
            continue
        p = study_runner.progress_of(study, spec)
        if p.done < p.total:
            complete = False
            notes.append(f"{spec.name}: {p.done}/{p.total} cells done ({p.failed} failed)")
    rows, more = collect(board, profile, specs)
    return Standings(
        board.title,
        profile,
        tuple(rows),
        tuple(verdicts(rows, charge_rule(board, specs), board.goal_gap_pct)),
        complete=complete,
        wall_s=time.perf_counter() - t0,
        notes=tuple(notes + more),
        vehicle=board_vehicle(specs),
    )


def _log(client: Any, run_id: str, board: Leaderboard, standings: Standings) -> None:
    """The leaderboard JSON, one metric per row and metric, and the studies' parent runs, on its run."""
    now = int(time.time() * 1000)
    metrics = [
        Metric(f"leaderboard/{r.key}/{r.cycle}/{m}", r.stats[m].mean, now, 0)
        for r in standings.rows
        for m in ROW_METRICS
        if math.isfinite(r.stats[m].mean)
    ]
    client.log_batch(
        run_id,
        metrics=metrics,
        tags=[RunTag(LEADERBOARD_STUDIES, json.dumps(standings.studies, sort_keys=True))],
    )
    client.log_text(run_id, json.dumps(standings.to_json(), indent=2), "leaderboard.json")
    client.log_text(
        run_id, json.dumps(dataclasses.asdict(board), indent=2, default=str), "leaderboard_definition.json"
    )
