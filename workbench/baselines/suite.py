"""Run any baseline on a cycle through the env, compare it with DP, and log it to MLflow.

Every baseline's reported numbers come from the env replay of its decisions
(:func:`workbench.baselines._actions.run_controller`). Metrics use the shared names of
:mod:`workbench.metrics` plus its gaps (defined there, :func:`workbench.metrics.dp_gaps`, as for any
evaluation): ``gap_to_dp_pct`` (fuel above the yardstick at the baseline's own final SOC,
:mod:`workbench.baselines.yardstick`) and ``reward_gap_to_dp_pct`` (eq. (7) total reward against the
eq. (7) DP), with the SOC-corrected fuel at the model's own fuel value of charge.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import polars as pl

from workbench.baselines._actions import build_action_table, run_controller
from workbench.baselines.dp import DpGrid, Objective, dp_reference, run_dp
from workbench.baselines.ecms import aecms_controller, ecms_controller, tune_ecms
from workbench.baselines.rule import rule_controller
from workbench.baselines.yardstick import reference_gaps
from workbench.config import EnvConfig, WorkbenchConfig, to_dict
from workbench.cycles import Cycle
from workbench.metrics import summarize
from workbench.powertrain import Powertrain, load_powertrain
from workbench.progress import show_progress
from workbench.tags import BASELINE, CYCLE, OBJECTIVE, ROLE

BASELINES = ("dp", "ecms", "aecms", "rule")
CERT_BASELINE_IDS = ("udds", "hwfet", "us06", "wltc3b")  # the whole certification cycles (no phases)
GAP_METRICS = ("gap_to_dp_pct", "reward_gap_to_dp_pct")


@dataclasses.dataclass(frozen=True, eq=False)
class BaselineRun:
    """One baseline on one cycle: the env trajectory, the shared metrics and baseline-specific details."""

    baseline: str
    cycle_id: str
    objective: Objective
    trajectory: pl.DataFrame
    metrics: dict[str, float]
    details: dict[str, float]


def run_baseline(
    name: str,
    cycle: Cycle,
    env: EnvConfig | None = None,
    objective: Objective = "reward",
    grid: DpGrid | None = None,
    pt: Powertrain | None = None,
) -> BaselineRun:
    """Run baseline ``name`` (``dp``, ``ecms``, ``aecms``, ``rule``) on ``cycle`` through the env.

    ``objective`` is the cost the DP minimises and ECMS/A-ECMS add to the equivalent battery fuel (eq.
    (7) or fuel only); all of them, and the rule, sustain the charge towards the initial SOC.
    """
    if name not in BASELINES:
        raise ValueError(f"unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")
    env = env or EnvConfig()
    grid = grid or DpGrid()
    pt = pt or load_powertrain(env.preset)
    t0 = time.perf_counter()
    details: dict[str, float] = {}
    if name == "dp":
        result = run_dp(cycle, env, grid, objective, pt)
        trajectory = result.trajectory
        details = {
            "dp_cost": result.dp_cost,
            "replayed_cost": result.replayed_cost,
            "solve_s": result.solution.solve_s,
        }
    else:
        table = build_action_table(pt, cycle, grid.torque_step_nm)
        if name == "ecms":
            tuning = tune_ecms(table, objective, env)
            controller = ecms_controller(table, tuning.factor, objective, env)
            details = {"ecms_factor": tuning.factor, "ecms_converged": float(tuning.converged)}
        elif name == "aecms":
            controller = aecms_controller(table, objective, env)
        else:
            controller = rule_controller(table, env.initial_soc)
        trajectory = run_controller(cycle, controller, env, pt)
    details["wall_s"] = time.perf_counter() - t0
    b = pt.params.battery
    metrics = {
        k: float(v)
        for k, v in summarize(trajectory, b.capacity_ah, b.open_circuit_voltage_v).to_dict().items()
    }
    return BaselineRun(name, cycle.cycle_id, objective, trajectory, metrics, details)


def add_gaps(
    run: BaselineRun,
    cycle: Cycle,
    env: EnvConfig,
    grid: DpGrid | None = None,
    dp_total_reward: float | None = None,
) -> BaselineRun:
    """``run`` with :func:`~workbench.baselines.yardstick.reference_gaps` added to its metrics.

    ``dp_total_reward``: the eq. (7) DP optimum's total reward on ``cycle`` if the caller has it (else
    it is read from the DP cache).
    """
    m = dict(run.metrics)
    m.update(reference_gaps(m, cycle, env, grid, dp_total_reward))
    return dataclasses.replace(run, metrics=m)


def run_all_on_cycle(
    cycle: Cycle,
    env: EnvConfig,
    objective: Objective = "reward",
    grid: DpGrid | None = None,
    baselines: Sequence[str] = BASELINES,
    pt: Powertrain | None = None,
) -> list[BaselineRun]:
    """Every requested baseline on ``cycle``, each with its gaps (the eq. (7) DP reference solved once)."""
    pt = pt or load_powertrain(env.preset)
    runs = [run_baseline(name, cycle, env, objective, grid, pt) for name in baselines]
    eq7 = next((r for r in runs if r.baseline == "dp" and r.objective == "reward"), None)
    reward = eq7.metrics["total_reward"] if eq7 else dp_reference(cycle, env, "reward", grid)["total_reward"]
    return [add_gaps(run, cycle, env, grid, reward) for run in runs]


def default_cycle_ids(cfg: WorkbenchConfig) -> list[str]:
    """The whole pool (``cfg.data.pool_manifest``) then :data:`CERT_BASELINE_IDS`."""
    from workbench.data import load_pool

    pool = load_pool(cfg.data.pool_manifest)
    return [*pool.cycle_ids, *(c for c in CERT_BASELINE_IDS if c not in pool.cycle_ids)]


def log_run(run: BaselineRun, cfg: WorkbenchConfig, grid: DpGrid, experiment_id: str) -> str:
    """Log one baseline run to MLflow (tags, provenance, metrics, trajectory artifact); returns its id."""
    import mlflow
    from mlflow.entities import Metric, Param, RunStatus, RunTag

    from workbench.data import DataError, dataset_hash
    from workbench.data.store import resolve_dataset
    from workbench.tracking import provenance, provenance_params

    client = mlflow.MlflowClient()
    tags = {
        ROLE: "baseline",
        BASELINE: run.baseline,
        CYCLE: run.cycle_id,
        OBJECTIVE: run.objective,
    }
    created = client.create_run(experiment_id, run_name=f"{run.baseline}-{run.cycle_id}", tags=tags)
    run_id = str(created.info.run_id)
    status = RunStatus.to_string(RunStatus.FAILED)
    try:
        ds = resolve_dataset(run.cycle_id, cfg.data.dataset)
        try:
            data_hash = f"{ds}:{dataset_hash(ds)}"
        except DataError:  # an in-memory cycle whose dataset store does not exist
            data_hash = "in-memory cycle"
        record = provenance(
            to_dict(cfg),
            data_hash=data_hash,
            extra={
                "baseline": run.baseline,
                "cycle_id": run.cycle_id,
                "objective": run.objective,
                "grid": dataclasses.asdict(grid),
            },
        )
        params = provenance_params(record)
        params.update({"baseline": run.baseline, "cycle_id": run.cycle_id, "objective": run.objective})
        params.update({f"grid.{k}": str(v) for k, v in dataclasses.asdict(grid).items()})
        now = int(time.time() * 1000)
        metrics = [Metric(k, float(v), now, 0) for k, v in {**run.metrics, **run.details}.items()]
        client.log_batch(
            run_id,
            metrics=metrics,
            params=[Param(k, v) for k, v in params.items()],
            tags=[RunTag(k, v) for k, v in tags.items()],
        )
        client.log_text(run_id, json.dumps(record, indent=2, default=str), "provenance.json")
        with tempfile.TemporaryDirectory(prefix="workbench-baseline-") as tmp:
            path = Path(tmp) / f"{run.cycle_id}.parquet"
            run.trajectory.write_parquet(path)
            client.log_artifact(run_id, str(path), "trajectories")
        status = RunStatus.to_string(RunStatus.FINISHED)
    finally:
        client.set_terminated(run_id, status)
    return run_id


def run_suite(
    cycle_ids: Iterable[str | Cycle],
    cfg: WorkbenchConfig,
    objective: Objective = "reward",
    grid: DpGrid | None = None,
    baselines: Sequence[str] = BASELINES,
    log: bool = True,
    progress: Callable[[BaselineRun], Any] | None = None,
    progress_bar: bool = False,
) -> list[BaselineRun]:
    """Every baseline on every cycle; with ``log``, one MLflow run per (baseline, cycle).

    ``progress`` is called with each finished run; ``progress_bar`` draws a bar of the cycles done, when
    stdout is a terminal (:mod:`workbench.progress`).
    """
    from workbench.data import load_cycle
    from workbench.tracking import setup_mlflow

    grid = grid or DpGrid()
    pt = load_powertrain(cfg.env.preset)
    experiment_id = setup_mlflow(cfg.tracking.mlflow_uri, cfg.tracking.experiment) if log else ""
    runs: list[BaselineRun] = []
    refs = list(cycle_ids)
    with show_progress(f"baselines {','.join(baselines)}", len(refs), enabled=progress_bar) as bar:
        for done, ref in enumerate(refs):
            cycle = ref if isinstance(ref, Cycle) else load_cycle(ref, cfg.data.dataset)
            bar.update(done, f"on {cycle.cycle_id}")
            for run in run_all_on_cycle(cycle, cfg.env, objective, grid, baselines, pt):
                if log:
                    log_run(run, cfg, grid, experiment_id)
                if progress is not None:
                    progress(run)
                runs.append(run)
            bar.update(done + 1, f"done {cycle.cycle_id}")
    return runs
