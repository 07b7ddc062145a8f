"""Evaluation of a trained run: a deterministic rollout per cycle, eq. (7) metrics and the gaps to DP.

The env is rebuilt from the run's own ``model/model.json`` (its env config), so a run is evaluated on the
MDP it was trained on. See :mod:`workbench.agents` for the API and the MLflow conventions.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from mlflow.entities import RunTag

from workbench.agents.artifacts import CycleRef, load_model, resolve_cycle, run_config, tracking_client
from workbench.agents.mlflow_logging import MetricBuffer
from workbench.baselines.dp import dp_reference
from workbench.config import EnvConfig, WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.envs import rollout
from workbench.metrics import dp_gaps as shared_dp_gaps
from workbench.metrics import summarize
from workbench.tags import evaluated_tag


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """A deterministic rollout of a trained model on one cycle: per-second trajectory and metrics."""

    run_id: str
    cycle_id: str
    trajectory: pl.DataFrame
    metrics: dict[str, float]


def dp_gaps(metrics: Mapping[str, float], cycle: Cycle, env_config: EnvConfig) -> dict[str, float]:
    """The % gaps of an evaluation to the DP optimum of eq. (7) on the same cycle and env config.

    The one place where evaluation meets :func:`workbench.baselines.dp.dp_reference` (objective
    ``reward``, cached on disk), with the shared definitions of :func:`workbench.metrics.dp_gaps` (the
    baseline suite's): ``gap_to_dp_pct`` (soc_corrected_fuel_g), ``fuel_gap_to_dp_pct`` (fuel_g),
    ``reward_gap_to_dp_pct`` (total_reward), ``dp_total_reward``; plus ``soc_corrected_gap_to_dp_pct``,
    the same value as ``gap_to_dp_pct`` under its earlier name.
    """
    gaps = shared_dp_gaps(metrics, dp_reference(cycle, env_config, objective="reward"))
    return {**gaps, "soc_corrected_gap_to_dp_pct": gaps["gap_to_dp_pct"]}


def evaluate(
    run_id: str, cycle_id: CycleRef, *, cfg: WorkbenchConfig | None = None, log: bool = True
) -> EvalResult:
    """Deterministic rollout of run ``run_id``'s model over cycle ``cycle_id``.

    The env is rebuilt from the run's recorded env config; ``cfg`` (default: :func:`load_config`)
    gives the tracking store and the dataset. Metrics: :func:`workbench.metrics.summarize` plus the
    gaps to DP of :func:`dp_gaps`. With ``log``, the per-second trajectory is logged to the
    run as ``trajectories/<cycle_id>.parquet`` and the metrics as ``eval/<cycle_id>/<name>``; the run's
    status is not changed.
    """
    return evaluate_cycles(run_id, [cycle_id], cfg=cfg, log=log)[0]


def evaluate_cycles(
    run_id: str, cycle_ids: Sequence[CycleRef], *, cfg: WorkbenchConfig | None = None, log: bool = True
) -> list[EvalResult]:
    """:func:`evaluate` on each of ``cycle_ids``, loading the run's model and config once."""
    cfg = cfg or load_config()
    model = load_model(run_id, cfg)
    trained = run_config(run_id, cfg)

    def policy(obs: np.ndarray[Any, Any], t_s: int) -> np.ndarray[Any, Any]:
        del t_s
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action)

    results = []
    for cycle_id in cycle_ids:
        cycle = resolve_cycle(cycle_id, cfg)
        trajectory = rollout(cycle, policy, config=trained.env)
        metrics = {k: float(v) for k, v in summarize(trajectory).to_dict().items()}
        metrics.update(dp_gaps(metrics, cycle, trained.env))
        if log:
            _log_evaluation(cfg, run_id, cycle.cycle_id, trajectory, metrics)
        results.append(
            EvalResult(run_id=run_id, cycle_id=cycle.cycle_id, trajectory=trajectory, metrics=metrics)
        )
    return results


def _log_evaluation(
    cfg: WorkbenchConfig, run_id: str, cycle_id: str, trajectory: pl.DataFrame, metrics: dict[str, float]
) -> None:
    """The trajectory artifact, the ``eval/<cycle_id>/*`` metrics and the evaluated tag of one cycle."""
    client = tracking_client(cfg)
    with tempfile.TemporaryDirectory(prefix="workbench-eval-") as tmp:
        path = Path(tmp) / f"{cycle_id}.parquet"
        trajectory.write_parquet(path)
        client.log_artifact(run_id, str(path), "trajectories")
    buffer = MetricBuffer(client, run_id)
    buffer.add_many({f"eval/{cycle_id}/{k}": v for k, v in metrics.items()}, 0)
    buffer.flush()
    client.log_batch(run_id, tags=[RunTag(evaluated_tag(cycle_id), "true")])
