"""Software-in-the-loop: the exported controller driving the env closed loop, cycle by cycle.

Each step the controller reads the raw observation a vehicle would measure (speed and acceleration of
the cycle's sample, the env's SOC, and the mean wheel power demand when the policy has that feature),
decides through :class:`~workbench.controller.policy.OnnxController` and the env applies the action.
The trajectory and the metrics are those of ``workbench evaluate``
(:func:`workbench.envs.rollout`, :func:`workbench.baselines.yardstick.evaluation_metrics`).

A controller folder is a local directory or ``runs:/<run_id>/<artifact path>`` of the MLflow store
(:data:`workbench.controller.ARTIFACT_PATH` is where ``workbench export`` logs it), downloaded first.
No torch, no stable-baselines3 in this module's imports.
"""

from __future__ import annotations

import dataclasses
import json
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt
import polars as pl
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from workbench.baselines.yardstick import evaluation_metrics
from workbench.config import WorkbenchConfig
from workbench.controller.policy import OnnxController
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.data.vehicles import vehicle_hash
from workbench.envs import HybridEnergyEnv, rollout
from workbench.envs._kernel import trailing_mean
from workbench.powertrain import cycle_demand
from workbench.tracking import quiet_mlflow, resolve_tracking_uri

ARTIFACT_PATH = "controller"  # where `workbench export` logs the folder in the source run
RUNS_PREFIX = "runs:/"


@dataclasses.dataclass(frozen=True)
class ControllerRun:
    """One cycle driven by the controller: the trajectory and metrics of ``evaluate``, plus each step's
    raw observation, action and rule, and the safe-input counts of the cycle."""

    cycle_id: str
    trajectory: pl.DataFrame
    metrics: dict[str, float]
    observations: npt.NDArray[np.float64]
    actions: npt.NDArray[np.float64]
    rules: list[str]
    warnings: dict[str, int]


def load_controller(model: str | Path, cfg: WorkbenchConfig) -> OnnxController:
    """The controller of a folder, or of ``runs:/<run_id>/<path>`` in ``cfg``'s MLflow store."""
    text = str(model)
    if not text.startswith(RUNS_PREFIX):
        return OnnxController(Path(text))
    run_id, _, artifact = text[len(RUNS_PREFIX) :].partition("/")
    quiet_mlflow()
    client = MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri))
    folder = tempfile.mkdtemp(prefix="workbench-controller-")
    try:
        local = client.download_artifacts(run_id, artifact.strip("/") or ARTIFACT_PATH, folder)
    except Exception as exc:
        raise ValueError(
            f"{text}: no such artifact folder in the store (export the run first: "
            f"`workbench export --run {run_id}`)"
        ) from exc
    return OnnxController(Path(local))


def raw_features(env: HybridEnergyEnv, names: Sequence[str]) -> Callable[[int], npt.NDArray[np.float64]]:
    """``at(t_s)``: the raw observation of ``env``'s step ``t_s`` for ``names`` (the controller's
    features; one buffer, overwritten per call): the cycle's columns are computed once, SOC is read from
    the env."""
    cycle = env.cycle
    n = cycle.duration_s
    columns: dict[str, npt.NDArray[np.float64]] = {
        "speed_m_per_s": np.asarray(cycle.speed_m_per_s, dtype=np.float64),
        "accel_m_per_s2": np.asarray(cycle.accel_m_per_s2, dtype=np.float64),
    }
    if "wheel_power_mean_kw" in names:
        demand = cycle_demand(env.powertrain, cycle.speed_m_per_s, cycle.accel_m_per_s2)
        window = env.config.power_history_s
        columns["wheel_power_mean_kw"] = trailing_mean(
            np.asarray(demand.wheel_power_kw), np.array([n], dtype=np.int64), window
        )
    unknown = [k for k in names if k not in columns and k != "soc"]
    if unknown:
        raise ValueError(f"the controller reads feature(s) {unknown} that the env does not provide")
    x = np.zeros(len(names))

    def at(t_s: int) -> npt.NDArray[np.float64]:
        k = min(t_s, n - 1)  # the final observation holds the last sample
        for i, name in enumerate(names):
            x[i] = env.soc if name == "soc" else columns[name][k]
        return x

    return at


def run_cycle(controller: OnnxController, cycle: Cycle, *, with_metrics: bool = True) -> ControllerRun:
    """Drive ``cycle`` closed loop with ``controller`` (the env of its ``controller.json``);
    ``with_metrics=False`` leaves ``metrics`` empty (no yardstick: no DP solve)."""
    spec = controller.spec
    env = HybridEnergyEnv(cycle, config=spec.env)
    own = vehicle_hash(env.powertrain)
    if own != spec.vehicle["content_hash"]:
        raise ValueError(
            f"{controller.folder}: exported for vehicle {spec.vehicle['name']!r} (content hash "
            f"{spec.vehicle['content_hash']}), but the env's {env.powertrain.name!r} hashes to {own}"
        )
    names = [f.name for f in spec.features]
    at = raw_features(env, names)
    observations: list[npt.NDArray[np.float64]] = []
    actions: list[float] = []
    rules: list[str] = []
    before = dict(controller.warnings)

    def policy(obs: npt.NDArray[np.float32], t_s: int) -> npt.NDArray[np.float32]:
        del obs  # the env's normalised observation: the controller reads the raw one
        raw = at(t_s).copy()
        decision = controller.decide(raw)
        observations.append(raw)
        actions.append(decision.action)
        rules.append(decision.rule)
        return np.array([decision.action], dtype=np.float32)

    trajectory = rollout(env, policy)
    metrics = evaluation_metrics(trajectory, cycle, spec.env) if with_metrics else {}
    counts = {k: v - before.get(k, 0) for k, v in controller.warnings.items() if v - before.get(k, 0)}
    return ControllerRun(
        cycle_id=cycle.cycle_id,
        trajectory=trajectory,
        metrics=metrics,
        observations=np.array(observations),
        actions=np.array(actions),
        rules=rules,
        warnings=counts,
    )


def run_cycles(
    controller: OnnxController,
    cycles: Sequence[str | Cycle],
    cfg: WorkbenchConfig,
    *,
    out: Path | None = None,
    log_to_run: bool = False,
) -> list[ControllerRun]:
    """:func:`run_cycle` on each cycle (ids of ``cfg``'s dataset, or :class:`Cycle` objects).

    ``out``: write ``trajectories/<cycle_id>.parquet`` (the columns of ``evaluate``'s artifact) and
    ``metrics.json`` (per cycle: metrics and safe-input counts) there. ``log_to_run``: log the same to
    the source run of ``cfg``'s store, as ``controller_runs/<cycle_id>.parquet`` and metrics
    ``controller/<cycle_id>/<name>`` (``evaluate``'s ``eval/*`` stay the SB3 model's).
    """
    results = []
    for ref in cycles:
        cycle = ref if isinstance(ref, Cycle) else load_cycle(ref, cfg.data.dataset)
        results.append(run_cycle(controller, cycle))
    if out is not None:
        (out / "trajectories").mkdir(parents=True, exist_ok=True)
        for r in results:
            r.trajectory.write_parquet(out / "trajectories" / f"{r.cycle_id}.parquet")
        summary = {r.cycle_id: {"metrics": r.metrics, "safe_inputs": r.warnings} for r in results}
        (out / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
    if log_to_run:
        _log(controller, results, cfg)
    return results


def _log(controller: OnnxController, results: Sequence[ControllerRun], cfg: WorkbenchConfig) -> None:
    quiet_mlflow()
    client = MlflowClient(resolve_tracking_uri(cfg.tracking.mlflow_uri))
    run_id = controller.spec.source_run_id
    with tempfile.TemporaryDirectory(prefix="workbench-sil-") as tmp:
        for r in results:
            path = Path(tmp) / f"{r.cycle_id}.parquet"
            r.trajectory.write_parquet(path)
            client.log_artifact(run_id, str(path), "controller_runs")
    now_ms = int(time.time() * 1000)
    metrics = [
        Metric(f"controller/{r.cycle_id}/{k}", float(v), now_ms, 0)
        for r in results
        for k, v in {**r.metrics, **{f"safe_inputs/{w}": n for w, n in r.warnings.items()}}.items()
    ]
    for i in range(0, len(metrics), 500):
        client.log_batch(run_id, metrics=metrics[i : i + 500])
