"""Evaluation of a trained run: a deterministic rollout per cycle, eq. (7) metrics and the gaps to DP.

The env is rebuilt from the run's own ``model/model.json`` (its env config), so a run is evaluated on the
MDP it was trained on. See :mod:`workbench.agents` for the API and the MLflow conventions.
"""

from __future__ import annotations

import dataclasses
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
from mlflow.entities import RunTag

from workbench.agents.artifacts import CycleRef, load_model, resolve_cycle, run_config, tracking_client
from workbench.agents.mlflow_logging import MetricBuffer
from workbench.baselines.yardstick import evaluation_metrics
from workbench.config import WorkbenchConfig, load_config
from workbench.envs import rollout
from workbench.progress import show_progress
from workbench.tags import evaluated_tag


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """A deterministic rollout of a trained model on one cycle: per-second trajectory and metrics."""

    run_id: str
    cycle_id: str
    trajectory: pl.DataFrame
    metrics: dict[str, float]


def evaluate(
    run_id: str,
    cycle_id: CycleRef,
    *,
    cfg: WorkbenchConfig | None = None,
    log: bool = True,
    vehicle: str | None = None,
) -> EvalResult:
    """Deterministic rollout of run ``run_id``'s model over cycle ``cycle_id``.

    The env is rebuilt from the run's recorded env config; ``cfg`` (default: :func:`load_config`)
    gives the tracking store and the dataset. Metrics: those of
    :func:`workbench.baselines.yardstick.evaluation_metrics` (summarised with the run's vehicle battery,
    the gaps to the equal-final-SOC yardstick and to the eq. (7) DP). With ``log``, the per-second
    trajectory is logged to the run as ``trajectories/<cycle_id>.parquet`` and the metrics as
    ``eval/<cycle_id>/<name>``; the run's status is not changed. ``vehicle`` rolls the policy out on
    another vehicle than its own (a cross-vehicle zero-shot), every other env field the run's.
    """
    return evaluate_cycles(run_id, [cycle_id], cfg=cfg, log=log, vehicle=vehicle)[0]


def evaluate_cycles(
    run_id: str,
    cycle_ids: Sequence[CycleRef],
    *,
    cfg: WorkbenchConfig | None = None,
    log: bool = True,
    progress_bar: bool = False,
    vehicle: str | None = None,
) -> list[EvalResult]:
    """:func:`evaluate` on each of ``cycle_ids``, loading the run's model and config once.

    ``progress_bar`` draws a bar of the cycles done, when stdout is a terminal (:mod:`workbench.progress`).
    """
    cfg = cfg or load_config()
    model = load_model(run_id, cfg)
    trained = run_config(run_id, cfg)
    if vehicle is not None and vehicle != trained.env.vehicle:
        trained = dataclasses.replace(trained, env=dataclasses.replace(trained.env, vehicle=vehicle))

    def policy(obs: np.ndarray[Any, Any], t_s: int) -> np.ndarray[Any, Any]:
        del t_s
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action)

    results: list[EvalResult] = []
    with show_progress(f"evaluate {run_id[:8]}", len(cycle_ids), enabled=progress_bar) as bar:
        for cycle_id in cycle_ids:
            cycle = resolve_cycle(cycle_id, cfg)
            bar.update(len(results), f"on {cycle.cycle_id}")
            trajectory = rollout(cycle, policy, config=trained.env)
            metrics = evaluation_metrics(trajectory, cycle, trained.env)
            if log:
                _log_evaluation(cfg, run_id, cycle.cycle_id, trajectory, metrics)
            results.append(
                EvalResult(run_id=run_id, cycle_id=cycle.cycle_id, trajectory=trajectory, metrics=metrics)
            )
            bar.update(len(results), f"{cycle.cycle_id}: reward {metrics['total_reward']:.4g}")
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
