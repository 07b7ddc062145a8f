"""``workbench export``: a trained run's policy as ``policy.onnx`` plus ``controller.json``.

The graph is the deterministic action of SB3's ``predict(deterministic=True)`` from the raw observation:
the env's normalisation of each feature (eq. (8), the SOC option; :mod:`workbench.controller.spec`),
the actor network, and the squashing and clipping of ``predict`` (PPO and the DP clone: the Gaussian's
mean clipped to [-1, 1]; SAC: ``tanh`` of the mean; TD3: the actor's ``tanh``), exported with torch's
TorchScript exporter and checked with ``onnx.checker``. Before anything is written to the run, the graph
in onnxruntime is compared with ``predict`` on a grid of raw observations over every feature's valid
range (:data:`EXPORT_TOLERANCE`). The folder is logged to the source run as ``controller/`` (with the
MLflow ONNX flavour under ``controller/mlflow_onnx``); ``workbench controller run --model
runs:/ID/controller`` loads it from there.
"""

from __future__ import annotations

import dataclasses
import itertools
import tempfile
import warnings
from collections.abc import Callable
from pathlib import Path

import mlflow.onnx
import numpy as np
import numpy.typing as npt
import onnx
import onnxruntime
import torch
from stable_baselines3 import PPO, SAC, TD3

from workbench.agents.algorithms import Agent
from workbench.agents.artifacts import load_model, load_spec, run_config, tracking_client
from workbench.config import WorkbenchConfig
from workbench.controller.policy import OnnxController
from workbench.controller.sil import ARTIFACT_PATH
from workbench.controller.spec import (
    CHARGE_ACTION,
    ELECTRIC_ACTION,
    INPUT_NAME,
    OUTPUT_NAME,
    POLICY_FILE,
    SPEC_FORMAT,
    ControllerSpec,
    Feature,
    action_map_record,
    normalise,
    observation_features,
    write_spec,
)
from workbench.data.vehicles import load_powertrain, vehicle_hash
from workbench.paths import git_sha

EXPORT_TOLERANCE = 1e-5  # max |graph action - predict action| over the check grid (float32 arithmetic)
OPSET = 17
MLFLOW_FLAVOUR_PATH = f"{ARTIFACT_PATH}/mlflow_onnx"


@dataclasses.dataclass(frozen=True)
class ExportResult:
    """Where the controller folder was written, and the graph's largest deviation from ``predict``."""

    run_id: str
    folder: Path
    max_abs_diff: float
    artifact_uri: str | None  # runs:/<run_id>/controller when logged


class RawObservationPolicy(torch.nn.Module):
    """``clip(actor(clip(x * scale + offset, low, high)), -1, 1)`` for raw observations ``x``."""

    scale: torch.Tensor
    offset: torch.Tensor
    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, actor: Callable[[torch.Tensor], torch.Tensor], features: tuple[Feature, ...]) -> None:
        super().__init__()
        self.actor = actor

        def column(name: str) -> torch.Tensor:
            return torch.tensor([[getattr(f, name) for f in features]], dtype=torch.float32)

        self.register_buffer("scale", column("scale"))
        self.register_buffer("offset", column("offset"))
        self.register_buffer("low", column("clip_low"))
        self.register_buffer("high", column("clip_high"))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        x = torch.minimum(torch.maximum(observation * self.scale + self.offset, self.low), self.high)
        return torch.clamp(self.actor(x), -1.0, 1.0)


class _PpoActor(torch.nn.Module):
    """PPO's deterministic action: the Gaussian's mean (``action_net`` of the actor's latent)."""

    def __init__(self, model: PPO) -> None:
        super().__init__()
        self.policy = model.policy

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        p = self.policy
        out: torch.Tensor = p.action_net(p.mlp_extractor.forward_actor(p.pi_features_extractor(x)))
        return out


class _SacActor(torch.nn.Module):
    """SAC's deterministic action: ``tanh`` of the squashed Gaussian's mean."""

    def __init__(self, model: SAC) -> None:
        super().__init__()
        self.actor = model.policy.actor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        mean, _, _ = self.actor.get_action_dist_params(x)
        return torch.tanh(mean)


class _Td3Actor(torch.nn.Module):
    """TD3's action: the actor (its last layer is ``tanh``)."""

    def __init__(self, model: TD3) -> None:
        super().__init__()
        self.actor = model.policy.actor

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out: torch.Tensor = self.actor(x)
        return out


def raw_policy(model: Agent, features: tuple[Feature, ...]) -> RawObservationPolicy:
    """The torch module the graph is exported from (also timed by ``make bench-controller``)."""
    actor: torch.nn.Module
    if isinstance(model, PPO):
        actor = _PpoActor(model)
    elif isinstance(model, SAC):
        actor = _SacActor(model)
    elif isinstance(model, TD3):
        actor = _Td3Actor(model)
    else:
        raise TypeError(f"cannot export a {type(model).__name__}; PPO, SAC and TD3 models export")
    return RawObservationPolicy(actor, features).eval()


def check_observations(features: tuple[Feature, ...]) -> npt.NDArray[np.float32]:
    """Raw observations to compare graph and ``predict`` on: each feature at 5 points over its valid
    range (SOC over the vehicle's bounds; the power history over -10..60 kW), every combination, and
    a few values beyond the ranges (the clipping)."""
    axes = []
    for f in features:
        low, high = (f.valid_low, f.valid_high) if np.isfinite(f.valid_low) else (-10.0, 60.0)
        axes.append(np.linspace(low, high, 5))
    grid = np.array(list(itertools.product(*axes)))
    span = [(a[0], a[-1] - a[0]) for a in axes]
    beyond = np.array([[lo + 1.1 * width for lo, width in span], [lo - 0.1 * width for lo, width in span]])
    return np.concatenate([grid, beyond]).astype(np.float32)


def export_run(
    run_id: str, cfg: WorkbenchConfig, *, out: Path | None = None, log: bool = True
) -> ExportResult:
    """Export run ``run_id``'s policy to ``out`` (default: a new temporary folder); with ``log``, log the
    folder to the run. Raises ``ValueError`` when the graph deviates from ``predict`` by more than
    :data:`EXPORT_TOLERANCE`."""
    model = load_model(run_id, cfg)
    trained = run_config(run_id, cfg)
    spec_json = load_spec(run_id, cfg)
    pt = load_powertrain(trained.env.vehicle)
    features = observation_features(trained.env, pt)
    folder = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="workbench-export-"))
    folder.mkdir(parents=True, exist_ok=True)
    onnx_model = _export_graph(raw_policy(model, features), len(features), folder / POLICY_FILE)
    params = tracking_client(cfg).get_run(run_id).data.params
    spec = ControllerSpec(
        format=SPEC_FORMAT,
        source_run_id=run_id,
        algorithm=str(spec_json["algorithm"]),
        learner=trained.agent.algo,
        features=features,
        action_map=action_map_record(trained.env, pt),
        vehicle={"name": pt.name, "content_hash": vehicle_hash(pt)},
        soc_min=pt.params.battery.soc_min,
        soc_max=pt.params.battery.soc_max,
        soc_ref=trained.env.soc_ref,
        env=trained.env,
        safe_inputs={"charge_action": CHARGE_ACTION, "electric_action": ELECTRIC_ACTION},
        provenance={
            "source_run_id": run_id,
            "data_hash": params.get("data_hash", "not recorded"),
            "cycles_hash": params.get("cycles_hash", "not recorded"),
            "source_git_sha": params.get("git_sha", "not recorded"),
            "git_sha": git_sha() or "not in git",
            "torch": torch.__version__,
            "onnx": onnx.__version__,
            "opset": str(OPSET),
        },
    )
    write_spec(spec, folder)
    diff = max_deviation(OnnxController(folder), model, features)
    if diff > EXPORT_TOLERANCE:
        raise ValueError(
            f"run {run_id}: the exported graph's actions deviate from predict(deterministic=True) by "
            f"{diff:.3g} > {EXPORT_TOLERANCE} on the check grid; nothing was logged"
        )
    uri = None
    if log:
        _log(cfg, run_id, folder, onnx_model)
        uri = f"runs:/{run_id}/{ARTIFACT_PATH}"
    return ExportResult(run_id=run_id, folder=folder, max_abs_diff=diff, artifact_uri=uri)


def _export_graph(module: RawObservationPolicy, n_features: int, path: Path) -> onnx.ModelProto:
    """``module`` as an ONNX graph at ``path`` (batch axis dynamic), checked with ``onnx.checker``."""
    dummy = torch.zeros((1, n_features), dtype=torch.float32)
    with torch.no_grad(), warnings.catch_warnings():
        # the TorchScript exporter on purpose (its deprecation notices silenced for this call only):
        # torch's dynamo exporter needs onnxscript, which is not a dependency
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            module,
            (dummy,),
            str(path),
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            dynamic_axes={INPUT_NAME: {0: "batch"}, OUTPUT_NAME: {0: "batch"}},
            opset_version=OPSET,
            dynamo=False,
        )
    model = onnx.load(str(path))
    onnx.checker.check_model(model, full_check=True)
    return model


def max_deviation(controller: OnnxController, model: Agent, features: tuple[Feature, ...]) -> float:
    """The largest |graph action - ``predict(deterministic=True)``| over :func:`check_observations`."""
    raw = check_observations(features)
    expected, _ = model.predict(normalise(raw.astype(np.float64), features), deterministic=True)
    got = controller.policy_action(raw)
    return float(np.max(np.abs(got.astype(np.float64) - np.asarray(expected, dtype=np.float64))))


def _log(cfg: WorkbenchConfig, run_id: str, folder: Path, onnx_model: onnx.ModelProto) -> None:
    """The controller folder as ``controller/`` of the run, and the MLflow ONNX flavour beside it."""
    client = tracking_client(cfg)
    for name in (POLICY_FILE, "controller.json"):
        client.log_artifact(run_id, str(folder / name), ARTIFACT_PATH)
    with tempfile.TemporaryDirectory(prefix="workbench-onnx-flavour-") as tmp:
        flavour = Path(tmp) / "mlflow_onnx"
        # given, not inferred: inference loads the model in a subprocess
        requirements = [f"onnx=={onnx.__version__}", f"onnxruntime=={onnxruntime.__version__}"]
        mlflow.onnx.save_model(
            onnx_model, str(flavour), pip_requirements=requirements, save_as_external_data=False
        )
        client.log_artifacts(run_id, str(flavour), MLFLOW_FLAVOUR_PATH)
