"""``workbench baseline``: DP optimum, ECMS, A-ECMS and rule-based EMS on a cycle, or all on the pool."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from workbench.cli._common import (
    ConfigOption,
    JsonOption,
    ProgressOption,
    SetOption,
    console,
    emit_json,
    emit_table,
    fail,
    resolve_config,
)

app = typer.Typer(
    help="Baselines through the env: dp (global optimum), ecms, aecms, rule; `all` runs them on the pool.",
    no_args_is_help=True,
)

CycleOption = Annotated[
    str, typer.Option("--cycle", help="Cycle id (pool id or udds, hwfet, us06, wltc3b, ...).")
]
ObjectiveOption = Annotated[
    str,
    typer.Option("--objective", help="reward (the paper's eq. (7), default) or fuel (charge-sustaining)."),
]
OutOption = Annotated[
    Path | None, typer.Option("--out", help="Write the per-second trajectory (.parquet or .csv).")
]
SocStepOption = Annotated[float, typer.Option("--soc-step", help="DP SOC grid step.")]
TorqueStepOption = Annotated[
    float, typer.Option("--torque-step", help="Torque grid step in Nm (DP and ECMS).")
]

_TABLE_KEYS = (
    "total_reward",
    "fuel_g",
    "fuel_l_per_100km",
    "soc_corrected_fuel_l_per_100km",
    "final_soc",
    "reward_gap_to_dp_pct",
    "gap_to_dp_pct",
)


def _objective(name: str) -> Any:
    from workbench.baselines.dp import OBJECTIVES

    if name not in OBJECTIVES:
        fail(f"unknown objective {name!r}; choose one of {', '.join(OBJECTIVES)}", code=2)
    return name


def _grid(soc_step: float, torque_step: float) -> Any:
    from workbench.baselines.dp import DpGrid

    try:
        return DpGrid(soc_step=soc_step, torque_step_nm=torque_step)
    except ValueError as exc:
        fail(str(exc), code=2)


def _write(trajectory: Any, out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".csv":
        trajectory.write_csv(out)
    elif out.suffix.lower() == ".parquet":
        trajectory.write_parquet(out)
    else:
        fail(f"--out {out}: use a .parquet or .csv file name", code=2)


def _run_one(
    name: str,
    cycle_id: str,
    objective: str,
    out: Path | None,
    soc_step: float,
    torque_step: float,
    config: Path | None,
    set_: list[str] | None,
    as_json: bool,
) -> None:
    from workbench.baselines.suite import add_gaps, run_baseline
    from workbench.data import DataError, load_cycle

    cfg = resolve_config(config, set_)
    obj = _objective(objective)
    grid = _grid(soc_step, torque_step)
    try:
        cycle = load_cycle(cycle_id, cfg.data.dataset)
    except DataError as exc:
        fail(str(exc))
        raise
    run = run_baseline(name, cycle, cfg.env, obj, grid)
    # The eq. (7) DP reference: this run itself when it is that DP, else the cached one.
    eq7_reward = run.metrics["total_reward"] if (name, obj) == ("dp", "reward") else None
    run = add_gaps(run, cycle, cfg.env, grid, eq7_reward)
    if out is not None:
        _write(run.trajectory, out)
    if as_json:
        emit_json(
            {
                "baseline": name,
                "cycle_id": cycle.cycle_id,
                "objective": obj,
                "grid": {"soc_step": grid.soc_step, "torque_step_nm": grid.torque_step_nm},
                "metrics": run.metrics,
                "details": run.details,
                "trajectory": str(out) if out is not None else None,
            }
        )
        return
    emit_table(
        [{"metric": k, "value": v} for k, v in {**run.metrics, **run.details}.items()],
        title=f"{name} on {cycle.cycle_id} (objective {obj})",
    )
    if out is not None:
        console.print(f"trajectory: {out}")


def _command(name: str, doc: str) -> None:
    def command(
        cycle: CycleOption,
        objective: ObjectiveOption = "reward",
        out: OutOption = None,
        soc_step: SocStepOption = 0.001,
        torque_step: TorqueStepOption = 1.0,
        config: ConfigOption = None,
        set_: SetOption = None,
        as_json: JsonOption = False,
    ) -> None:
        _run_one(name, cycle, objective, out, soc_step, torque_step, config, set_, as_json)

    command.__doc__ = doc
    app.command(name)(command)


_command("dp", "DP optimum on the known cycle (SOC x torque grid), replayed through the env.")
_command("ecms", "ECMS, equivalence factor tuned offline by bisection so the final SOC meets the initial.")
_command("aecms", "Adaptive ECMS with SOC feedback (online, no knowledge of the cycle ahead).")
_command("rule", "Charge-sustaining rule-based EMS (power and SOC thresholds, engine on its OOL).")


@app.command("all")
def all_cmd(
    objective: ObjectiveOption = "reward",
    cycles: Annotated[
        str | None,
        typer.Option(
            "--cycles", help="Comma-separated cycle ids (default: the pool + udds, hwfet, us06, wltc3b)."
        ),
    ] = None,
    baselines: Annotated[
        str, typer.Option("--baselines", help="Comma-separated subset of dp,ecms,aecms,rule.")
    ] = "dp,ecms,aecms,rule",
    soc_step: SocStepOption = 0.001,
    torque_step: TorqueStepOption = 1.0,
    log: Annotated[bool, typer.Option("--log/--no-log", help="Log each (baseline, cycle) to MLflow.")] = True,
    config: ConfigOption = None,
    set_: SetOption = None,
    as_json: JsonOption = False,
    progress: ProgressOption = True,
) -> None:
    """Every baseline on the pool and the certification cycles: one table, one MLflow run each."""
    from workbench.baselines.suite import BASELINES, default_cycle_ids, run_suite
    from workbench.data import DataError

    cfg = resolve_config(config, set_)
    obj = _objective(objective)
    grid = _grid(soc_step, torque_step)
    names = [b.strip() for b in baselines.split(",") if b.strip()]
    unknown = [b for b in names if b not in BASELINES]
    if unknown or not names:
        fail(f"unknown baseline(s) {unknown}; choose from {', '.join(BASELINES)}", code=2)
    try:
        ids = [c.strip() for c in cycles.split(",") if c.strip()] if cycles else default_cycle_ids(cfg)

        def print_run(run: Any) -> None:
            if not as_json:
                m = run.metrics
                console.print(
                    f"{run.cycle_id:>16s} {run.baseline:6s} fuel gap to DP {m['gap_to_dp_pct']:6.2f} %, "
                    f"reward gap {m['reward_gap_to_dp_pct']:7.2f} %",
                    highlight=False,
                )

        runs = run_suite(
            ids, cfg, obj, grid, names, log=log, progress=print_run, progress_bar=progress and not as_json
        )
    except DataError as exc:
        fail(str(exc))
        raise
    rows = [
        {"cycle": r.cycle_id, "baseline": r.baseline, **{k: r.metrics[k] for k in _TABLE_KEYS}} for r in runs
    ]
    if as_json:
        emit_json({"objective": obj, "logged": log, "runs": rows})
        return
    emit_table(
        rows, title=f"baselines, objective {obj}" + (f" (logged to {cfg.tracking.mlflow_uri})" if log else "")
    )


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="baseline")
