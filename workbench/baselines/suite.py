"""Run any baseline on a cycle through the env, compare it with DP, and log it to MLflow.

Every baseline's reported numbers come from the env replay of its decisions
(:func:`workbench.baselines._actions.run_controller`). Metrics use the shared names of
:mod:`workbench.metrics` plus its gaps (defined there, :func:`workbench.metrics.dp_gaps`, as for any
evaluation): ``gap_to_dp_pct`` (fuel above the yardstick at the baseline's own final SOC,
:mod:`workbench.baselines.yardstick`) and ``reward_gap_to_dp_pct`` (eq. (7) total reward against the
eq. (7) DP), with the SOC-corrected fuel at the model's own fuel value of charge.

A set of baseline runs on one cycle can be cached on disk (:func:`cached_runs`, under
``data/cache/baselines/``) by a content key (:func:`set_key`: the cycle's content, the env fields the
baselines depend on, grid, objective, the baselines and the code), so a study, a strategy or a board
that needs them again reads them instead of computing; a logged run carries its key
(:data:`~workbench.tags.BASELINE_KEY`), so one MLflow store holds one run per key (:func:`logged_run`).
Processes that ask for one key together compute it once: the first holds the key's file lock
(:func:`key_lock`) and writes the entry to a temporary folder that it renames into place.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, cast

import polars as pl

from workbench.baselines._actions import build_action_table, run_controller
from workbench.baselines.dp import DpGrid, Objective, _dp_env, code_version, dp_reference, run_dp
from workbench.baselines.ecms import aecms_controller, ecms_controller, tune_ecms
from workbench.baselines.rule import rule_controller
from workbench.baselines.yardstick import reference_gaps
from workbench.config import EnvConfig, WorkbenchConfig, to_dict
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain, vehicle_hash
from workbench.metrics import summarize
from workbench.powertrain import Powertrain
from workbench.progress import show_progress
from workbench.tags import BASELINE, BASELINE_KEY, CYCLE, OBJECTIVE, ROLE, VEHICLE_HASH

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
    cache_key: str | None = None  # the content key of a cached run (:func:`cached_runs`), else None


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
    pt = pt or load_powertrain(env.vehicle)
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
    pt = pt or load_powertrain(env.vehicle)
    runs = [run_baseline(name, cycle, env, objective, grid, pt) for name in baselines]
    eq7 = next((r for r in runs if r.baseline == "dp" and r.objective == "reward"), None)
    reward = eq7.metrics["total_reward"] if eq7 else dp_reference(cycle, env, "reward", grid)["total_reward"]
    return [add_gaps(run, cycle, env, grid, reward) for run in runs]


# --- the cache of baseline runs ---------------------------------------------------------------------------

_CACHE_ENTRY = "runs.json"  # written last into an entry's folder: an entry without it is incomplete


def cache_dir() -> Path:
    """``data/cache/baselines/`` (git-ignored), or ``$WORKBENCH_BASELINE_CACHE`` if set."""
    from workbench.paths import data_dir

    override = os.environ.get("WORKBENCH_BASELINE_CACHE")
    return Path(override) if override else data_dir() / "cache" / "baselines"


def baseline_code_version() -> str:
    """Short hash of the code the baselines' results depend on: the DP's (:func:`~workbench.baselines.dp.
    code_version`: env, powertrain, maps, metrics) and every module of :mod:`workbench.baselines`."""
    h = hashlib.sha256(code_version().encode())
    for path in sorted(Path(__file__).parent.glob("*.py")):
        h.update(path.name.encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def set_key(
    what: str, cycle: Cycle, env: EnvConfig, objective: Objective, grid: DpGrid, baselines: Sequence[str]
) -> str:
    """Content key of the baseline runs ``baselines`` on ``cycle``: ``what`` names the computation (its
    caller), then the cycle's content, the vehicle's content (:func:`~workbench.data.vehicles.vehicle_hash`),
    the env config as far as the baselines depend on it (the DP's
    fields: every baseline decides torques in Nm, so the policy-only fields do not count), the objective,
    the grid and :func:`baseline_code_version`."""
    payload = {
        "what": what,
        "cycle": cycle.content_hash(),
        "cycle_id": cycle.cycle_id,
        "vehicle": vehicle_hash(env.vehicle),
        "env": _dp_env(env),
        "objective": objective,
        "grid": dataclasses.asdict(grid),
        "baselines": list(baselines),
        "code": baseline_code_version(),
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:24]


@contextlib.contextmanager
def key_lock(name: str) -> Iterator[None]:
    """Hold the exclusive file lock ``<cache_dir>/<name>.lock`` for the block (other processes that ask
    for it wait; the kernel releases it when its holder dies)."""
    folder = cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    with (folder / f"{name}.lock").open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _read_entry(folder: Path, key: str) -> list[BaselineRun]:
    entry = json.loads((folder / _CACHE_ENTRY).read_text())
    runs = []
    for item in entry["runs"]:
        objective = item["objective"]
        if objective not in ("reward", "fuel"):
            raise ValueError(f"{folder / _CACHE_ENTRY}: objective {objective!r} is not reward or fuel")
        runs.append(
            BaselineRun(
                str(item["baseline"]),
                str(item["cycle_id"]),
                cast(Objective, objective),
                pl.read_parquet(folder / item["trajectory"]),
                {k: float(v) for k, v in item["metrics"].items()},
                {k: float(v) for k, v in item["details"].items()},
                f"{key}-{item['baseline']}",
            )
        )
    return runs


def _write_entry(folder: Path, key: str, runs: Sequence[BaselineRun]) -> None:
    """Write the entry into a temporary folder of this process, then rename it onto ``folder``."""
    tmp = folder.with_name(f"{folder.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    tmp.mkdir(parents=True)
    items = []
    for i, run in enumerate(runs):
        name = f"{i}-{run.baseline}.parquet"
        run.trajectory.write_parquet(tmp / name)
        items.append(
            {
                "baseline": run.baseline,
                "cycle_id": run.cycle_id,
                "objective": run.objective,
                "metrics": run.metrics,
                "details": run.details,
                "trajectory": name,
            }
        )
    (tmp / _CACHE_ENTRY).write_text(json.dumps({"key": key, "runs": items}, indent=2))
    try:
        tmp.rename(folder)
    except OSError:  # another writer's complete entry is there (a process without the lock): keep it
        shutil.rmtree(tmp, ignore_errors=True)


def cached_runs(key: str, compute: Callable[[], Sequence[BaselineRun]]) -> list[BaselineRun]:
    """The baseline runs of content key ``key`` (:func:`set_key`): read from the cache, or ``compute()``d
    and written to it first, under the key's lock (module docstring). Each run gets its own
    ``cache_key`` (``<key>-<baseline>``), the tag its MLflow run carries."""
    folder = cache_dir() / key
    with key_lock(key):
        if not (folder / _CACHE_ENTRY).is_file():
            if folder.exists():  # an incomplete entry (no writer renames one; a hand-made folder)
                shutil.rmtree(folder)
            _write_entry(folder, key, list(compute()))
        return _read_entry(folder, key)


def logged_run(client: Any, experiment_id: str, cache_key: str) -> str | None:
    """The id of a FINISHED baseline run of ``experiment_id`` tagged with ``cache_key``, if there is one."""
    flt = f"tags.`{BASELINE_KEY}` = '{cache_key}' and attributes.status = 'FINISHED'"
    found = client.search_runs([experiment_id], filter_string=flt, max_results=1)
    return str(found[0].info.run_id) if found else None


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
        VEHICLE_HASH: vehicle_hash(cfg.env.vehicle),
    }
    if run.cache_key is not None:
        tags[BASELINE_KEY] = run.cache_key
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
                "vehicle_hash": tags[VEHICLE_HASH],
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
    pt = load_powertrain(cfg.env.vehicle)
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
