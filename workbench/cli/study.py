"""``workbench study``: run, inspect and summarise the paper's studies and the PPO tuning (Optuna, MLflow)."""

from __future__ import annotations

import os
import signal
import time
import types
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from workbench import outage
from workbench.cli._common import (
    ConfigOption,
    JsonOption,
    ProgressOption,
    SetOption,
    console,
    emit_json,
    emit_table,
    err_console,
    fail,
)
from workbench.config import ConfigError
from workbench.redact import mask_text
from workbench.tags import PARENT_ATTR

if TYPE_CHECKING:
    from workbench.studies import RunSpec, runner
    from workbench.studies.results import Summary

app = typer.Typer(help="Optuna studies of the paper's experiments, tracked in MLflow.", no_args_is_help=True)

ProfileOption = Annotated[str, typer.Option("--profile", "-p", help="Budget profile: quick or paper.")]
StorageOption = Annotated[
    str | None,
    typer.Option(
        "--storage",
        help="Optuna storage: a journal file path (default studies/storage/studies.journal) or an RDB URL, "
        "e.g. postgresql://user@host/db to share a study between machines.",
    ),
]
ResultsOption = Annotated[
    Path | None,
    typer.Option("--results-dir", help="Where results go (default studies/results/NAME-PROFILE)."),
]
StudyNameOption = Annotated[
    str | None, typer.Option("--study-name", help="Optuna study name (default NAME-PROFILE).")
]


def _spec(
    name: str,
    profile: str,
    storage: str | None,
    config: Path | None,
    set_: list[str] | None,
    study_name: str | None,
    retry_failed: bool = False,
    results_dir: Path | None = None,
) -> RunSpec:
    """The run spec of a study from the CLI options; a bad definition, profile or config exits with 2."""
    from workbench.studies import RunSpec, load_definition

    try:
        defn = load_definition(name)
        defn.profile(profile)
        spec = RunSpec(
            definition=defn,
            profile=profile,
            storage_url=storage,
            config_path=str(config) if config is not None else None,
            overrides=tuple(set_ or ()),
            study_name=study_name,
            retry_failed=retry_failed,
            results_dir=str(results_dir) if results_dir is not None else None,
        )
        outage.set_window(spec.config().tracking.service_wait_s)
    except ConfigError as exc:
        fail(str(exc), code=2)
    return spec


def _sigterm(signum: int, frame: types.FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


@app.command("run")
def run_cmd(
    name: Annotated[
        str,
        typer.Argument(
            help=(
                "Study: source_count, target_inclusion, transfer_vs_scratch, cross_vehicle, "
                "clone_transfer, cross_vehicle_clone, tune_ppo."
            )
        ),
    ],
    profile: ProfileOption = "paper",
    workers: Annotated[int, typer.Option("--workers", "-w", help="Worker processes (one per core).")] = 1,
    storage: StorageOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    study_name: StudyNameOption = None,
    retry_failed: Annotated[bool, typer.Option("--retry-failed", help="Run failed cells again.")] = False,
    progress: ProgressOption = True,
    results_dir: ResultsOption = None,
) -> None:
    """Run (or resume: the same command) a study: only missing cells run, nothing is duplicated.

    Exit codes: 0 all done; 1 failed or missing cells (failed ones run again with --retry-failed; cells
    lost to an unreachable service run again without it); 75 a shared service stayed unreachable for
    tracking.service_wait_s; 130 interrupted.
    """
    from workbench.studies import runner

    spec = _spec(name, profile, storage, config, set_, study_name, retry_failed, results_dir)
    signal.signal(signal.SIGTERM, _sigterm)  # `kill PID` is handled like Ctrl-C: runs closed, resumable
    cores = os.cpu_count() or 1
    if workers > cores:
        err_console.print(f"warning: {workers} workers on {cores} cores; one worker per core is fastest")
    try:
        report = runner.run(spec, workers=max(1, workers), progress=progress)
    except ConfigError as exc:
        fail(str(exc), code=2)
        return
    report_run(spec, report)


def report_run(spec: RunSpec, report: runner.RunReport) -> None:
    """Print what ``study run`` did and exit with its code (see :func:`run_cmd`)."""
    from workbench.studies import results

    p = report.progress
    console.print(
        f"{report.study}: {p.done}/{p.total} done ({p.failed} failed) in {report.wall_s:.1f} s; "
        f"MLflow parent run {report.parent_run_id}"
    )
    if report.summary is not None:
        _print_summary(report.summary)
        console.print(f"results in {spec.results_dir or results.results_dir(spec.name)}")
    for error in report.errors:
        console.print(f"[red]{mask_text(error)}[/] (its traceback is above)", highlight=False)
    if report.interrupted:
        console.print("interrupted: run the same command again to resume")
        raise typer.Exit(130)
    if not report.complete and p.running and p.done + p.running >= p.total and not report.errors:
        console.print(f"{p.running} still running on other workers; the last one to finish summarises")
    elif not report.complete:
        console.print("incomplete: run the same command again to resume the missing cells")
        raise typer.Exit(1)
    if p.failed:
        console.print(
            f"{p.failed} of {p.total} failed (the reasons are above, and in `workbench study status`); "
            "run the same command with --retry-failed to run them again",
            highlight=False,
        )
        raise typer.Exit(1)


@app.command("status")
def status_cmd(
    name: Annotated[str, typer.Argument(help="Study name.")],
    profile: ProfileOption = "paper",
    storage: StorageOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    study_name: StudyNameOption = None,
    as_json: JsonOption = False,
) -> None:
    """Counts per status, running trials with their heartbeat age, and the cells still missing."""
    from workbench.studies import records, results, runner

    spec = _spec(name, profile, storage, config, set_, study_name)
    try:
        study = records.load_study(spec)
    except KeyError:
        fail(results.missing_study_message(spec))
        return
    rows = records.trials_table(study)
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    prog = records.progress_of(study, spec)
    now = time.time()
    running = [
        {
            "trial": r["number"],
            "slot": r["slot"],
            "host": r["host"],
            "pid": r["pid"],
            "heartbeat_age_s": None if r["heartbeat"] is None else round(now - float(r["heartbeat"]), 1),
        }
        for r in rows
        if r["status"] == "running"
    ]
    missing: list[str] = []
    if spec.definition.kind == "transfer":
        missing = [c.key for c in runner.missing_cells(spec, study)]
    failed = [
        {"trial": r["number"], "slot": r["slot"], "reason": r["reason"]}
        for r in rows
        if r["status"] == "failed"
    ]
    payload = {
        "study": spec.name,
        "total": prog.total,
        "done": prog.done,
        "failed": prog.failed,
        "running": prog.running,
        "trials_by_status": counts,
        "running_trials": running,
        "failed_trials": failed,
        "missing_cells": missing,
        "parent_run_id": study.user_attrs.get(PARENT_ATTR),
    }
    if as_json:
        emit_json(payload)
        return
    console.print(f"{spec.name}: {prog.done}/{prog.total} done, {prog.failed} failed, {prog.running} running")
    emit_table([{"status": k, "trials": v} for k, v in sorted(counts.items())], title="trials by status")
    if running:
        emit_table(running, title="running")
    if failed:
        emit_table(failed, title="failed")
    if missing:
        console.print(f"missing cells ({len(missing)}): " + "; ".join(missing[:20]))


def _print_summary(summary: Summary) -> None:
    from workbench.studies import results

    for columns, what in ((results.EMS_COLUMNS, "EMS metrics"), (results.LEARNING_COLUMNS, "learning")):
        rows = results.table_rows(summary, columns)
        if rows:
            emit_table(rows, title=f"{summary.name}, {what}: mean [95 % CI] over seeds")
    if summary.baselines:
        emit_table(results.baseline_table_rows(summary), title=f"{summary.name}, baselines: one run each")
    for v in summary.verdicts:
        console.print(f"- {v.text}", highlight=False)
    for f in summary.failed:
        console.print(f"failed trial {f['trial']} ({f['slot']}): {f['reason']}", highlight=False)
    if summary.best is not None:
        b = summary.best
        console.print(
            f"best trial {b['best_trial']}: {b['best_value']:.4g} vs paper defaults "
            f"(trial {b['defaults_trial']}): {b['defaults_value']}",
            highlight=False,
        )


@app.command("summary")
def summary_cmd(
    name: Annotated[str, typer.Argument(help="Study name.")],
    profile: ProfileOption = "paper",
    storage: StorageOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    study_name: StudyNameOption = None,
    as_json: JsonOption = False,
    results_dir: ResultsOption = None,
) -> None:
    """Mean and 95 % CI per condition, baselines, claims with verdicts; writes studies/results/<study>/."""
    from workbench.studies import baselines as study_baselines
    from workbench.studies import records, results

    spec = _spec(name, profile, storage, config, set_, study_name, results_dir=results_dir)
    try:
        study = records.load_study(spec)
    except KeyError:
        fail(results.missing_study_message(spec))
        return
    if study_baselines.ensure_for_summary(spec, study):  # a study from before the baselines: once
        err_console.print(f"{spec.name}: computed the baselines of its targets (once per study)")
    summary = results.summarize_study(spec, study)
    folder = Path(spec.results_dir) if spec.results_dir else results.results_dir(spec.name)
    files = results.write_results(summary, folder)
    if as_json:
        emit_json({**summary.to_json(), "files": files})
        return
    _print_summary(summary)
    console.print(f"results in {folder}")


@app.command("best")
def best_cmd(
    name: Annotated[str, typer.Argument(help="The tuning study.")] = "tune_ppo",
    profile: ProfileOption = "paper",
    storage: StorageOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    study_name: StudyNameOption = None,
    output: Annotated[
        Path | None,
        typer.Option("--output", "-o", help="Config TOML to write (default studies/results/...)."),
    ] = None,
    as_json: JsonOption = False,
) -> None:
    """Export the best tuned PPO config as a TOML usable with --config, and compare it to the defaults."""
    from workbench.studies import records, results
    from workbench.studies.export import write_best_config

    spec = _spec(name, profile, storage, config, set_, study_name)
    if spec.definition.kind != "tune":
        fail(f"study {name!r} is not a tuning study (kind = {spec.definition.kind})", code=2)
    try:
        study = records.load_study(spec)
    except KeyError:
        fail(results.missing_study_message(spec))
        return
    best = results.best_vs_defaults(study)
    if best is None:
        fail(f"study {spec.name!r} has no complete trial yet")
        return
    path = output or results.results_dir(spec.name) / "best.toml"
    write_best_config(spec.config(), best, path)
    best["config_path"] = str(path)
    if as_json:
        emit_json(best)
        return
    rows = [{"param": f"ppo.{k}", "value": v} for k, v in best["best_ppo"].items()]
    rows += [{"param": f"env.{k}", "value": v} for k, v in best["best_env"].items()]
    emit_table(rows, title="best config")
    console.print(
        f"best trial {best['best_trial']}: {best['best_value']:.4g}; paper defaults "
        f"(trial {best['defaults_trial']}): {best['defaults_value']}; wrote {path}",
        highlight=False,
    )
    console.print(f"use it with: workbench study run source_count --config {path}")


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="study")
