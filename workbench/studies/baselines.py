"""The deterministic baselines beside every learned result of a transfer study.

Once per target (``design.target``; with ``design.target_vehicle`` once per target and target vehicle,
named ``vehicle/target``) the study runner computes, on the target cycle with the study's env config
(on that vehicle), the baselines of :mod:`workbench.baselines` (objective eq. (7), their numbers from the env
replay):

* ``dp``: the eq. (7) DP optimum, from the DP cache (:func:`~workbench.baselines.dp.dp_record`); it knows
  the whole cycle.
* ``ecms``: ECMS with its equivalence factor tuned on this very cycle to sustain the charge: it knows the
  cycle too, so it is **not causal** (no EMS in a car could run it).
* ``aecms``: adaptive ECMS, causal: its factor follows the SOC so far.
* ``rule``: the rule-based EMS, causal.

Each gets the metrics of the learned cells (:data:`BASELINE_METRICS`, defined in :mod:`workbench.metrics`),
with the same yardstick (:func:`~workbench.baselines.suite.add_gaps`). The runs are logged like the
baseline suite's (:func:`~workbench.baselines.suite.log_run`: role ``baseline``, their trajectory as an
artifact) and nested under the study's parent run with the study's tags, the target's name and whether
the baseline is causal, so the figures find their trajectories. The record (per target: the cycle id and
per baseline its run id and metrics) is stored in the Optuna study (:data:`BASELINES_ATTR`) for the
summaries; the parent run gets the metrics (``baseline/<target>/<baseline>/<metric>``) and the run ids
(:data:`BASELINE_RUNS`). It is computed again only when the study's parent run changed (a new MLflow
store); two runners that finish one study at the same moment may both compute it (the last record wins).

The baselines of one cycle and env config are computed once, for every study, strategy and board: the
runs come from the disk cache of :func:`workbench.baselines.suite.cached_runs` (keyed by the cycle's
content, the env fields they depend on and the code), and an MLflow store gets one run per baseline and
key (:func:`~workbench.baselines.suite.logged_run`): a study that finds one reuses it, nested where it
was first logged.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Sequence
from typing import Any

import optuna
import polars as pl
from mlflow.entities import Metric, Param, RunTag

from workbench.baselines.dp import DpGrid, Objective, dp_record
from workbench.baselines.suite import (
    BaselineRun,
    add_gaps,
    cached_runs,
    key_lock,
    log_run,
    logged_run,
    run_baseline,
    set_key,
)
from workbench.config import WorkbenchConfig, replace
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.data.vehicles import load_powertrain
from workbench.studies import mlruns
from workbench.studies import storage as st
from workbench.studies.context import RunSpec
from workbench.studies.definition import evaluated_targets, resolve_target, study_pool, target_label
from workbench.tags import (
    BASELINE_RUNS,
    BASELINES_ATTR,
    CAUSAL,
    CONFIG_FILE,
    PARENT_ATTR,
    PARENT_RUN_ID,
    PROFILE,
    STORAGE,
    STUDY,
    TARGET,
)
from workbench.tracking import resolve_tracking_uri

STUDY_BASELINES = ("dp", "ecms", "aecms", "rule")
LABELS = {
    "dp": "DP (eq. (7), knows the whole cycle)",
    "ecms": "ECMS (tuned on the known cycle, not causal)",
    "aecms": "A-ECMS (causal)",
    "rule": "rule-based EMS (causal)",
}
CAUSAL_BASELINES = frozenset({"aecms", "rule"})
BASELINE_METRICS = (
    "gap_to_dp_pct",
    "reward_gap_to_dp_pct",
    "total_reward",
    "final_soc",
    "soc_corrected_fuel_l_per_100km",
)
GRID = DpGrid()  # the grid of the learned cells' evaluation (workbench.agents.evaluation)
OBJECTIVE: Objective = "reward"  # eq. (7)


def target_baselines(cycle: Cycle, cfg: WorkbenchConfig) -> list[BaselineRun]:
    """DP, ECMS, A-ECMS and the rule on ``cycle`` with ``cfg.env``, each with its gaps (module docstring).

    The default ``RunSpec.baseline_fn``. Cached on disk (:func:`~workbench.baselines.suite.cached_runs`):
    computed once per cycle and env config, whichever study, strategy or board asks.
    """
    key = set_key("study-target-baselines", cycle, cfg.env, OBJECTIVE, GRID, STUDY_BASELINES)
    return cached_runs(key, lambda: _compute_target_baselines(cycle, cfg))


def _compute_target_baselines(cycle: Cycle, cfg: WorkbenchConfig) -> list[BaselineRun]:
    """The runs of :func:`target_baselines`; the DP comes from the DP cache (one solve per cycle)."""
    record = dp_record(cycle, cfg.env, OBJECTIVE, GRID)
    dp = BaselineRun(
        "dp",
        cycle.cycle_id,
        OBJECTIVE,
        pl.read_parquet(record.trajectory_path),
        dict(record.metrics),
        {"dp_cost": record.dp_cost, "replayed_cost": record.replayed_cost},
    )
    pt = load_powertrain(cfg.env.vehicle)
    runs = [dp, *(run_baseline(name, cycle, cfg.env, OBJECTIVE, GRID, pt) for name in STUDY_BASELINES[1:])]
    return [add_gaps(run, cycle, cfg.env, GRID, record.metrics["total_reward"]) for run in runs]


def _finite(values: dict[str, float]) -> dict[str, float | None]:
    return {k: (float(v) if math.isfinite(v) else None) for k, v in values.items()}


def stored(study: optuna.Study) -> dict[str, Any] | None:
    """The study's baseline record (:data:`BASELINES_ATTR`), or None before it was computed."""
    record = study.user_attrs.get(BASELINES_ATTR)
    return record if isinstance(record, dict) else None


def ensure_baselines(
    spec: RunSpec, study: optuna.Study, parent_run_id: str, extra: Sequence[str] = ()
) -> dict[str, Any] | None:
    """The study's baseline record, computed, logged and stored first when missing (module docstring).

    None for a tune study (it has no target). ``spec.baseline_fn`` computes the runs of one target.
    ``extra`` are more cycles (levels) to compute them on beside the design's targets (the leaderboard's
    held-out cycles, evaluated zero-shot). With a record of the same parent run, only the missing
    targets are computed and added to it.
    """
    defn = spec.definition
    if defn.kind != "transfer":
        return None
    where = {target_label(t, v): (t, v) for t, v in evaluated_targets(defn)}
    where.update({x: (x, None) for x in extra if x not in where})
    targets = list(where)
    have = stored(study)
    same = have is not None and have.get("parent_run_id") == parent_run_id
    if have is not None and same and set(targets) <= set(have["targets"]):
        return have
    cfg = spec.config()
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    compute = spec.load_baseline_fn()
    pool = study_pool(cfg)
    base_tags = {
        STUDY: defn.name,
        PROFILE: spec.profile,
        STORAGE: st.storage_id(spec.storage_url),
        CONFIG_FILE: spec.config_file() or "(defaults)",
        PARENT_RUN_ID: parent_run_id,
    }
    record: dict[str, Any] = {"parent_run_id": parent_run_id, "objective": OBJECTIVE, "targets": {}}
    run_ids: dict[str, dict[str, str]] = {}
    if same and have is not None:  # add the missing targets to the record (and the parent's run ids)
        record["targets"] = dict(have["targets"])
        run_ids = {t: {b: r["run_id"] for b, r in e["runs"].items()} for t, e in have["targets"].items()}
        targets = [t for t in targets if t not in have["targets"]]
    now = int(time.time() * 1000)
    metrics: list[Metric] = []
    for target in targets:
        level, vehicle = where[target]
        cycle = load_cycle(resolve_target(pool, level), cfg.data.dataset)
        runs: dict[str, Any] = {}
        on = cfg if vehicle is None else dataclasses.replace(cfg, env=replace(cfg.env, vehicle=vehicle))
        for run in compute(cycle, on):
            tags = {**base_tags, TARGET: target, CAUSAL: str(run.baseline in CAUSAL_BASELINES).lower()}
            run_id = _log_once(client, exp_id, run, on, tags)
            runs[run.baseline] = {"run_id": run_id, "metrics": _finite(run.metrics)}
            run_ids.setdefault(target, {})[run.baseline] = run_id
            metrics += [
                Metric(f"baseline/{target}/{run.baseline}/{m}", run.metrics[m], now, 0)
                for m in BASELINE_METRICS
                if m in run.metrics and math.isfinite(run.metrics[m])
            ]
        record["targets"][target] = {"cycle_id": cycle.cycle_id, "runs": runs}
    params = [Param("baselines.objective", OBJECTIVE)]
    params += [Param(f"baselines.grid.{k}", str(v)) for k, v in dataclasses.asdict(GRID).items()]
    client.log_batch(
        parent_run_id,
        metrics=metrics,
        params=params,
        tags=[RunTag(BASELINE_RUNS, json.dumps(run_ids, sort_keys=True))],
    )
    study.set_user_attr(BASELINES_ATTR, record)
    return record


def _log_once(client: Any, exp_id: str, run: BaselineRun, cfg: WorkbenchConfig, tags: dict[str, str]) -> str:
    """The MLflow run of baseline ``run``: the store's run of its cache key if there is one (left as it
    was logged), else logged now with ``tags``; under a lock of (store, experiment, key), so two processes
    log one run."""
    if run.cache_key is None:  # a baseline function without the cache: one run per study
        run_id = log_run(run, cfg, GRID, exp_id)
        client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])
        return run_id
    store = json.dumps([resolve_tracking_uri(cfg.tracking.mlflow_uri), exp_id, run.cache_key])
    with key_lock("mlflow-" + hashlib.sha256(store.encode()).hexdigest()[:24]):
        found = logged_run(client, exp_id, run.cache_key)
        if found is not None:
            return found
        run_id = log_run(run, cfg, GRID, exp_id)
        client.log_batch(run_id, tags=[RunTag(k, v) for k, v in tags.items()])
        return run_id


def baseline_rows(record: dict[str, Any] | None) -> list[dict[str, Any]]:
    """One row per target and baseline: names, label, causal, run id and :data:`BASELINE_METRICS`."""
    rows: list[dict[str, Any]] = []
    for target, entry in (record or {}).get("targets", {}).items():
        for name, run in entry["runs"].items():
            row: dict[str, Any] = {
                "target": target,
                "cycle_id": entry["cycle_id"],
                "baseline": name,
                "label": LABELS.get(name, name),
                "causal": name in CAUSAL_BASELINES,
                "mlflow_run_id": run["run_id"],
            }
            for m in BASELINE_METRICS:
                value = run["metrics"].get(m)
                row[m] = math.nan if value is None else float(value)
            rows.append(row)
    return rows


def ensure_for_summary(spec: RunSpec, study: optuna.Study) -> bool:
    """Compute a study's missing baselines for ``workbench study summary`` (a study from before them).

    Only when the study's parent run is in this MLflow store (the runs nest under it); returns whether
    it computed them.
    """
    parent = study.user_attrs.get(PARENT_ATTR)
    if spec.definition.kind != "transfer" or stored(study) is not None or parent is None:
        return False
    cfg = spec.config()
    client, _ = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    if not mlruns.run_exists(client, str(parent)):
        return False
    ensure_baselines(spec, study, str(parent))
    return True
