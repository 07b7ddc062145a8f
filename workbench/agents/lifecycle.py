"""The lifecycle of one training run in MLflow, whichever trainer trains its agent.

:class:`RunRecord` logs a run's inputs (params, provenance) and outcome (per-run metrics, the model);
:func:`recorded` ends the run whatever happens (FINISHED, FAILED with its reason, or KILLED);
:func:`sigterm_raises` turns SIGTERM into ``SystemExit(143)`` while runs are open, so they end KILLED
instead of staying RUNNING. :mod:`workbench.agents.training` opens the runs and trains.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import tempfile
import threading
import types
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Literal

from mlflow.entities import RunStatus
from mlflow.tracking import MlflowClient

from workbench.agents.algorithms import Agent
from workbench.agents.artifacts import MODEL_ARTIFACT, local_artifact_path, log_params, model_spec
from workbench.agents.callbacks import PENDING_TERMINATION, EpisodeRecorder, raise_if_terminated
from workbench.agents.mlflow_logging import MetricBuffer
from workbench.config import WorkbenchConfig, to_dict
from workbench.cycles import Cycle
from workbench.data import Split
from workbench.metrics import learning_efficiency
from workbench.redact import mask_text
from workbench.tags import FAILURE_REASON, VEHICLE_HASH
from workbench.tracking import provenance, provenance_params

Init = Literal["expert", "scratch", "hidden"]

UPDATE_METRICS = (  # SB3's per-update train/* values that are also reported as final_<name>
    "policy_gradient_loss",
    "value_loss",
    "entropy_loss",
    "loss",
    "approx_kl",
    "clip_fraction",
    "explained_variance",
    "std",
    "actor_loss",  # SAC and TD3
    "critic_loss",
    "ent_coef",  # SAC
    "ent_coef_loss",
)


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What one training run (expert, student or scratch) produced.

    ``metrics`` holds the final per-run metrics: the learning-efficiency ones of
    :func:`workbench.metrics.learning_efficiency` (``jumpstart_reward``, ``final_reward``,
    ``episodes_to_95pct``, ``seconds_to_95pct``, ``normalized_auc``; NaN where undefined) and the budget
    actually used (``episodes``, ``timesteps``, ``train_wall_s``, ``steps_per_s``) and the last update's
    losses (``final_value_loss``, ...). ``model_path`` is the local path of the logged SB3 zip (no file
    for a FAILED run: a diverged model is not saved).
    """

    run_id: str
    model_path: Path
    status: Literal["FINISHED", "FAILED"]
    failure_reason: str | None
    metrics: dict[str, float]
    episode_rewards: list[float]
    episode_end_wall_s: list[float]


@dataclasses.dataclass(frozen=True)
class EpisodeLog:
    """The kept episodes of one agent, in the order they ended: eq. (7) reward, fuel, final SOC, end time."""

    rewards: Sequence[float]
    fuel_g: Sequence[float]
    final_soc: Sequence[float]
    end_wall_s: Sequence[float]

    @classmethod
    def of(cls, recorder: EpisodeRecorder) -> EpisodeLog:
        return cls(recorder.rewards, recorder.fuel_g, recorder.final_soc, recorder.end_wall_s)


def _final_metrics(
    episodes: EpisodeLog, timesteps: int, wall_s: float, last_losses: Mapping[str, float]
) -> dict[str, float]:
    metrics: dict[str, float] = {
        "episodes": float(len(episodes.rewards)),
        "timesteps": float(timesteps),
        "train_wall_s": wall_s,
        "steps_per_s": timesteps / wall_s if wall_s > 0 else math.nan,
    }
    if episodes.rewards:
        eff = learning_efficiency(list(episodes.rewards), list(episodes.end_wall_s))
        for key, value in eff.to_dict().items():
            metrics[key] = math.nan if value is None else float(value)
        metrics["last_episode_fuel_g"] = episodes.fuel_g[-1]
        metrics["last_episode_final_soc"] = episodes.final_soc[-1]
    for key, value in last_losses.items():
        name = key.removeprefix("train/")
        if name in UPDATE_METRICS:
            metrics[f"final_{name}"] = value
    return metrics


@contextlib.contextmanager
def sigterm_raises() -> Iterator[None]:
    """While a run is open, SIGTERM raises ``SystemExit(143)`` so that the run is closed (KILLED).

    Only in the main thread and only over the default handler: a caller's own handler is left alone.
    """
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return

    def handler(signum: int, frame: types.FrameType | None) -> None:
        del frame
        PENDING_TERMINATION.append(signum)  # raised again at the next safe point if this one is swallowed
        raise SystemExit(128 + signum)

    PENDING_TERMINATION.clear()
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
        raise_if_terminated()
    finally:
        signal.signal(signal.SIGTERM, previous)


@dataclasses.dataclass(frozen=True)
class TrainingRequest:
    """One training run as resolved for its MLflow run (:class:`RunRecord`) and its trainer.

    ``cycles`` are the resolved cycles, ``data`` their :func:`~workbench.agents.artifacts.data_provenance`,
    ``total_timesteps`` and ``max_episodes`` the budget in SB3's terms (see
    :func:`~workbench.agents.training.train_many`), ``expert`` the loaded expert for ``init`` expert or
    hidden, ``extra_params`` more params to log;
    ``run_name`` names the progress bar drawn with ``progress_bar`` (see :mod:`workbench.progress`);
    ``pretrain`` the initialisation applied before PPO (``cfg.ppo.pretrain`` if the run takes it, else
    ``"none"``), or ``"td3bc"``: the offline phase of ``offline.method`` before TD3 (an expert).
    """

    cfg: WorkbenchConfig
    cycles: tuple[Cycle, ...]
    seed: int
    episodes: int | None
    steps: int | None
    total_timesteps: int
    max_episodes: int | None
    role: str
    split: Split | None
    data: Mapping[str, str]
    expert: Agent | None
    init: Init
    extra_params: Mapping[str, str]
    run_name: str = ""
    progress_bar: bool = False
    pretrain: Literal["none", "dp-bc", "td3bc"] = "none"


class RunRecord:
    """What one training run records in its open MLflow run, whichever trainer trained it.

    :meth:`log_inputs` logs the params (provenance, cycles, budget, extra) and ``provenance.json``;
    :meth:`log_outcome` the per-run metrics and, for a FINISHED agent, ``model/model.zip`` and
    ``model/model.json``. Inside :func:`recorded` the run always ends FINISHED (after a
    :meth:`log_outcome` without failure), FAILED (with tag ``failure_reason``) or KILLED.
    """

    def __init__(self, request: TrainingRequest, client: MlflowClient, run_id: str) -> None:
        self.request = request
        self.client = client
        self.run_id = run_id
        self.buffer = MetricBuffer(client, run_id)
        self.status = RunStatus.to_string(RunStatus.FAILED)
        self.failure: str | None = None
        self.done = False  # log_outcome completed: the run's record is whole
        self.model_path = Path(MODEL_ARTIFACT)
        self.metrics: dict[str, float] = {}
        self.episodes = EpisodeLog([], [], [], [])

    def log_inputs(self) -> None:
        request, client, run_id = self.request, self.client, self.run_id
        cycles, split = request.cycles, request.split
        self.model_path = local_artifact_path(client, run_id, MODEL_ARTIFACT, download=False)
        split_record = None
        if split is not None:
            split_record = {k: v for k, v in dataclasses.asdict(split).items() if not k.startswith("_")}
        record = provenance(
            to_dict(request.cfg),
            seed=request.seed,
            data_hash=request.data["data_hash"],
            split=split_record,
            extra={
                "cycle_ids": [c.cycle_id for c in cycles],
                "role": request.role,
                "init": request.init,
                "pretrain": request.pretrain,
                "vehicle_hash": request.data["vehicle_hash"],
            },
        )
        params = provenance_params(record)
        params.update(
            {
                "cycle_ids": ",".join(c.cycle_id for c in cycles)[:6000],
                "n_cycles": str(len(cycles)),
                "cycles_hash": request.data["cycles_hash"],
                "budget.episodes": str(request.episodes),
                "budget.steps": str(request.steps),
                "budget.total_timesteps": str(request.total_timesteps),
                "pretrain": request.pretrain,
                **request.extra_params,
            }
        )
        log_params(client, run_id, params)
        client.set_tag(run_id, VEHICLE_HASH, request.data["vehicle_hash"])
        client.log_text(run_id, json.dumps(record, indent=2, default=str), "provenance.json")

    def log_outcome(
        self,
        model: Agent | None,
        episodes: EpisodeLog,
        timesteps: int,
        wall_s: float,
        last_losses: Mapping[str, float],
        failure: str | None,
    ) -> None:
        """The per-run metrics, and the model unless ``failure`` says why the agent diverged."""
        self.failure = failure
        self.episodes = episodes
        self.metrics = _final_metrics(episodes, timesteps, wall_s, last_losses)
        self.buffer.add_many(self.metrics, 0)
        if failure is None:
            assert model is not None, "a FINISHED agent has its model"
            request = self.request
            with tempfile.TemporaryDirectory(prefix="workbench-model-") as tmp:
                zip_path = Path(tmp) / "model.zip"
                model.save(zip_path)
                spec_path = Path(tmp) / "model.json"
                spec = model_spec(request.cfg, request.cycles, request.seed, model)
                spec_path.write_text(json.dumps(spec, indent=2))
                self.client.log_artifact(self.run_id, str(zip_path), "model")
                self.client.log_artifact(self.run_id, str(spec_path), "model")
            self.model_path = local_artifact_path(self.client, self.run_id, MODEL_ARTIFACT, download=True)
            self.status = RunStatus.to_string(RunStatus.FINISHED)
        self.done = True

    def close(self) -> None:
        """Send the queued metrics, the failure reason, and end the run with its status."""
        try:
            self.buffer.flush()
            if self.failure is not None:
                self.client.set_tag(self.run_id, FAILURE_REASON, self.failure[:5000])
        finally:
            self.client.set_terminated(self.run_id, self.status)

    def result(self) -> TrainResult:
        return TrainResult(
            run_id=self.run_id,
            model_path=self.model_path,
            status="FINISHED" if self.failure is None else "FAILED",
            failure_reason=self.failure,
            metrics=self.metrics,
            episode_rewards=list(self.episodes.rewards),
            episode_end_wall_s=list(self.episodes.end_wall_s),
        )


@contextlib.contextmanager
def recorded(record: RunRecord) -> Iterator[RunRecord]:
    """The block trains and records ``record``'s agent; whatever happens, its run is ended.

    Ctrl-C or SIGTERM: KILLED; any other exception: FAILED with the masked message as reason. Both are
    re-raised. A run whose record was already whole (another agent of its group raised later) keeps
    its status.
    """
    try:
        yield record
    except (KeyboardInterrupt, SystemExit) as exc:
        if not record.done:
            record.status = RunStatus.to_string(RunStatus.KILLED)
            record.failure = (
                "interrupted (Ctrl-C)" if isinstance(exc, KeyboardInterrupt) else f"terminated ({exc.code})"
            )
        raise
    except BaseException as exc:
        if not record.done:  # an MLflow error can carry a URI's password
            record.failure = mask_text(f"{type(exc).__name__}: {exc}")
        raise
    finally:
        record.close()
