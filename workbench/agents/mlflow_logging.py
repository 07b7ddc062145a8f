"""Buffered MLflow logging of one run through ``MlflowClient.log_batch``, and an SB3 logger output.

Training produces thousands of metric values (per update, per episode); one HTTP/SQL round trip per value
would dominate short runs. :class:`MetricBuffer` collects :class:`mlflow.entities.Metric` values and sends
them in batches of at most :data:`BATCH_SIZE` (MLflow's limit is 1000 metrics per ``log_batch``).

:class:`MlflowOutput` is an SB3 ``KVWriter``: every ``logger.dump`` of the PPO algorithm becomes metrics
of the run. SB3 records the ``train/*`` values of an update *after* it dumped the rollout's values, so they
arrive with the next dump; they are logged at the step of the rollout they were computed from (the
previous dump's step), so a curve of ``train/value_loss`` lines up with ``rollout/ep_rew_mean``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient
from stable_baselines3.common.logger import KVWriter

BATCH_SIZE = 900  # below MLflow's 1000-metrics-per-log_batch limit


class MetricBuffer:
    """Collects metrics of one run and sends them with ``log_batch`` (every :data:`BATCH_SIZE`, on flush)."""

    def __init__(self, client: MlflowClient, run_id: str, batch_size: int = BATCH_SIZE) -> None:
        self.client = client
        self.run_id = run_id
        self.batch_size = batch_size
        self._pending: list[Metric] = []

    def add(self, key: str, value: float, step: int) -> None:
        """Queue one value; sends a batch when the buffer is full."""
        self._pending.append(Metric(key, float(value), int(time.time() * 1000), int(step)))
        if len(self._pending) >= self.batch_size:
            self.flush()

    def add_many(self, values: Mapping[str, float], step: int) -> None:
        """Queue several values at one step."""
        for key, value in values.items():
            self.add(key, value, step)

    def flush(self) -> None:
        """Send every queued value (in batches of at most :data:`BATCH_SIZE`)."""
        while self._pending:
            chunk, self._pending = self._pending[: self.batch_size], self._pending[self.batch_size :]
            self.client.log_batch(self.run_id, metrics=chunk)


def _as_number(value: Any) -> float | None:
    """A float for numeric SB3 log values (Python or numpy scalars), None for anything else."""
    if isinstance(value, bool | np.bool_):
        return None
    if isinstance(value, int | float | np.integer | np.floating):
        return float(value)
    if isinstance(value, np.ndarray) and value.size == 1 and np.issubdtype(value.dtype, np.number):
        return float(value.reshape(()))
    return None


class MlflowOutput(KVWriter):
    """SB3 logger output that queues every numeric value of a dump into a :class:`MetricBuffer`.

    Keys keep SB3's names (``train/value_loss``, ``train/approx_kl``, ``rollout/ep_rew_mean``,
    ``time/fps``, ...); a key excluded for the ``mlflow`` format is skipped, strings are skipped.
    """

    def __init__(self, buffer: MetricBuffer) -> None:
        self.buffer = buffer
        self._previous_step = 0
        self.last_values: dict[str, float] = {}

    def write(
        self, key_values: dict[str, Any], key_excluded: dict[str, tuple[str, ...]], step: int = 0
    ) -> None:
        for key, raw in key_values.items():
            if "mlflow" in key_excluded.get(key, ()):
                continue
            value = _as_number(raw)
            if value is None:
                continue
            at = self._previous_step if key.startswith("train/") else step
            self.buffer.add(key, value, at)
            if key.startswith("train/") and math.isfinite(value):
                self.last_values[key] = value
        self._previous_step = step

    def close(self) -> None:
        self.buffer.flush()
