"""``controller.json``: what a runtime needs beside ``policy.onnx`` to drive the vehicle with a learned EMS.

The ONNX graph maps the raw observation (physical units, :func:`observation_features`) to the normalised
action in [-1, 1]; this file holds the rest: the features in order with units and the normalisation the
graph applies, the action map from action to engine torque with its parameters, the vehicle (name and a
hash of its parameters), its SOC bounds, the safe-input actions, and where the policy came from (source
run, data hash, git sha). :func:`read_spec` checks every field and names the file, field and value of a
bad one. The writer is :mod:`workbench.agents.export`; the readers are :mod:`workbench.controller.policy`
and any other runtime (docs/guides/controller.md).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from workbench.config import ConfigError, EnvConfig, from_mapping, to_dict
from workbench.cycles import ACCEL_MAX_M_PER_S2, SPEED_MAX_M_PER_S
from workbench.envs._kernel import action_max_torque_nm, ool_top_power_kw, power_action_map, soc_observation
from workbench.powertrain import Powertrain

SPEC_FORMAT = 1
POLICY_FILE = "policy.onnx"
SPEC_FILE = "controller.json"
INPUT_NAME = "observation"  # float32 [batch, n_features], the raw features in physical units
OUTPUT_NAME = "action"  # float32 [batch, 1], the normalised action in [-1, 1]

# The safe-input actions (workbench.controller.policy): full engine torque request on the operating line
# (the powertrain's projection caps it at the MG1 and battery limits) and engine off (electric drive).
CHARGE_ACTION = 1.0
ELECTRIC_ACTION = -1.0
SAFE_INPUT_ACTIONS = ("charge_action", "electric_action")


@dataclasses.dataclass(frozen=True)
class Feature:
    """One column of the graph's input: the raw quantity, its valid range, and the graph's normalisation
    ``clip(x * scale + offset, clip_low, clip_high)`` (eq. (8); the env's observation, bit for bit in
    float64, to float32 rounding in the graph)."""

    name: str
    unit: str
    description: str
    valid_low: float  # the range a sensor value must lie in; outside it is a safe-input case
    valid_high: float
    scale: float
    offset: float
    clip_low: float
    clip_high: float


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """The parsed ``controller.json`` (field meanings in docs/guides/controller.md)."""

    format: int
    source_run_id: str
    algorithm: str  # the SB3 class of the source model: PPO, SAC, TD3
    learner: str  # cfg.agent.algo: ppo, sac, td3, dp-clone
    features: tuple[Feature, ...]
    action_map: dict[str, Any]
    vehicle: dict[str, str]  # name, content_hash (workbench.data.vehicles.vehicle_hash)
    soc_min: float
    soc_max: float
    soc_ref: float
    env: EnvConfig
    safe_inputs: dict[str, float]
    provenance: dict[str, str]

    @property
    def n_features(self) -> int:
        return len(self.features)


def observation_features(env: EnvConfig, pt: Powertrain) -> tuple[Feature, ...]:
    """The raw features of ``env``'s observation in order, with the normalisation the env applies
    (:class:`~workbench.envs.HybridEnergyEnv`): speed, acceleration, SOC (``soc_observation``) and,
    with ``power_history_s > 0``, the mean wheel power demand."""
    soc = soc_observation(env, pt)
    battery = pt.params.battery
    features = [
        Feature(
            "speed_m_per_s", "m/s", "vehicle speed v[k] of the current sample",
            0.0, SPEED_MAX_M_PER_S, 2.0 / SPEED_MAX_M_PER_S, -1.0, -1.0, 1.0,
        ),
        Feature(
            "accel_m_per_s2", "m/s^2", "acceleration a[k] = v[k+1] - v[k] of the coming 1 s step",
            -ACCEL_MAX_M_PER_S2, ACCEL_MAX_M_PER_S2, 1.0 / ACCEL_MAX_M_PER_S2, 0.0, -1.0, 1.0,
        ),
        Feature(
            "soc", "1", "battery state of charge at the start of the step (fraction)",
            battery.soc_min, battery.soc_max, soc.scale, soc.offset, soc.low, soc.high,
        ),
    ]  # fmt: skip
    if env.power_history_s > 0:
        top_kw = ool_top_power_kw(env, pt)
        features.append(
            Feature(
                "wheel_power_mean_kw",
                "kW",
                f"mean wheel power demand P_req (eq. (1)) over the last {env.power_history_s} s, "
                "the current step included (fewer at the trip's start)",
                -math.inf,
                math.inf,
                2.0 / top_kw,
                -1.0,
                -1.0,
                1.0,
            )
        )
    return tuple(features)


def normalise(raw: npt.ArrayLike, features: tuple[Feature, ...]) -> npt.NDArray[np.float32]:
    """The env's normalised observation of raw features (float64 arithmetic, then float32): what the
    SB3 policy sees; the graph computes the same in float32."""
    x = np.asarray(raw, dtype=np.float64)
    scale = np.array([f.scale for f in features])
    offset = np.array([f.offset for f in features])
    low = np.array([f.clip_low for f in features])
    high = np.array([f.clip_high for f in features])
    out: npt.NDArray[np.float32] = np.minimum(np.maximum(x * scale + offset, low), high).astype(np.float32)
    return out


def action_map_record(env: EnvConfig, pt: Powertrain) -> dict[str, Any]:
    """The ``action_map`` section: the map's name, its formula and every parameter it needs
    (:func:`workbench.envs.action_to_engine_torque_nm`), so another runtime can apply it."""
    top = action_max_torque_nm(env)
    clip = "a = clip(action, -1, 1); "
    if env.action_map == "linear":
        return {
            "name": "linear",
            "formula": clip + "T = (a + 1) / 2 * max_torque_nm",
            "max_torque_nm": top,
            "engine_on_threshold_action": -1.0,
        }
    if env.action_map == "on-off":
        low = env.engine_on_min_torque_nm
        return {
            "name": "on-off",
            "formula": clip + "T = 0 if a <= 0 else engine_on_min_torque_nm + a * (max_torque_nm - "
            "engine_on_min_torque_nm)",
            "max_torque_nm": top,
            "engine_on_min_torque_nm": low,
            "engine_on_threshold_action": 0.0,
        }
    pmap = power_action_map(env, pt)
    return {
        "name": "power",
        "formula": clip + "P = (a + 1) / 2 * top_power_kw; T = 0 if a < engine_on_threshold_action else "
        "interp(P, ool_power_kw, ool_torque_nm)",
        "max_torque_nm": top,
        "top_power_kw": pmap.top_power_kw,
        "engine_on_min_power_kw": pmap.min_power_kw,
        "engine_on_threshold_action": pmap.threshold_action,
        "ool_power_kw": pmap.ool_power_kw.tolist(),
        "ool_torque_nm": pmap.ool_torque_nm.tolist(),
    }


def spec_to_json(spec: ControllerSpec) -> dict[str, Any]:
    """The JSON object of ``controller.json``."""
    return {
        "format": spec.format,
        "source_run_id": spec.source_run_id,
        "algorithm": spec.algorithm,
        "learner": spec.learner,
        "graph": {
            "file": POLICY_FILE,
            "input": INPUT_NAME,
            "input_shape": ["batch", spec.n_features],
            "output": OUTPUT_NAME,
            "output_shape": ["batch", 1],
            "dtype": "float32",
        },
        "observation_features": [dataclasses.asdict(f) for f in spec.features],
        "action_map": spec.action_map,
        "vehicle": spec.vehicle,
        "soc_bounds": {"soc_min": spec.soc_min, "soc_max": spec.soc_max},
        "soc_ref": spec.soc_ref,
        "safe_inputs": spec.safe_inputs,
        "env": to_dict(spec.env),
        "provenance": spec.provenance,
    }


def write_spec(spec: ControllerSpec, folder: Path) -> Path:
    """Write ``folder/controller.json`` (infinite feature bounds as the strings ``"inf"``/``"-inf"``)."""
    path = folder / SPEC_FILE
    path.write_text(json.dumps(_finite_json(spec_to_json(spec)), indent=2) + "\n")
    return path


def _finite_json(value: Any) -> Any:
    if isinstance(value, float) and math.isinf(value):
        return "inf" if value > 0 else "-inf"
    if isinstance(value, dict):
        return {k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite_json(v) for v in value]
    return value


def read_spec(folder: Path) -> ControllerSpec:
    """Read and check ``folder/controller.json``; a ``ValueError`` names the file, field and value."""
    path = folder / SPEC_FILE
    if not path.is_file():
        raise ValueError(f"{path}: no such file; a controller folder holds {POLICY_FILE} and {SPEC_FILE}")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from exc
    return _parse(data, str(path))


def _field(data: Mapping[str, Any], key: str, kind: type | tuple[type, ...], where: str) -> Any:
    if not isinstance(data, Mapping) or key not in data:
        raise ValueError(f"{where}: missing field {key!r}")
    value = data[key]
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        raise ValueError(f"{where}: field {key!r} = {value!r} is not of type {_names(kind)}")
    return value


def _names(kind: type | tuple[type, ...]) -> str:
    return " or ".join(k.__name__ for k in kind) if isinstance(kind, tuple) else kind.__name__


def _number(data: Mapping[str, Any], key: str, where: str) -> float:
    value = data.get(key) if isinstance(data, Mapping) else None
    if value in ("inf", "-inf"):
        return float(value)
    return float(_field(data, key, (int, float), where))


def _parse(data: Any, where: str) -> ControllerSpec:
    fmt = _field(data, "format", int, where)
    if fmt != SPEC_FORMAT:
        raise ValueError(f"{where}: field 'format' = {fmt}; this workbench reads format {SPEC_FORMAT}")
    raw_features = _field(data, "observation_features", list, where)
    features = []
    for i, item in enumerate(raw_features):
        here = f"{where}: observation_features[{i}]"
        numbers = {
            k: _number(item, k, here)
            for k in ("valid_low", "valid_high", "scale", "offset", "clip_low", "clip_high")
        }
        features.append(
            Feature(
                name=_field(item, "name", str, here),
                unit=_field(item, "unit", str, here),
                description=_field(item, "description", str, here),
                **numbers,
            )
        )
    if not features:
        raise ValueError(f"{where}: field 'observation_features' is empty")
    action_map = _field(data, "action_map", dict, where)
    name = _field(action_map, "name", str, f"{where}: action_map")
    if name not in ("linear", "on-off", "power"):
        raise ValueError(f"{where}: action_map.name = {name!r} is not one of linear, on-off, power")
    _number(action_map, "engine_on_threshold_action", f"{where}: action_map")
    bounds = _field(data, "soc_bounds", dict, where)
    try:
        env = from_mapping(EnvConfig, _field(data, "env", dict, where), f"{where}: env")
    except ConfigError as exc:
        raise ValueError(str(exc)) from exc
    if env.action_map != name:
        raise ValueError(f"{where}: action_map.name = {name!r} but env.action_map = {env.action_map!r}")
    safe = _field(data, "safe_inputs", dict, where)
    vehicle = _field(data, "vehicle", dict, where)
    return ControllerSpec(
        format=fmt,
        source_run_id=_field(data, "source_run_id", str, where),
        algorithm=_field(data, "algorithm", str, where),
        learner=_field(data, "learner", str, where),
        features=tuple(features),
        action_map=dict(action_map),
        vehicle={k: _field(vehicle, k, str, f"{where}: vehicle") for k in ("name", "content_hash")},
        soc_min=_number(bounds, "soc_min", f"{where}: soc_bounds"),
        soc_max=_number(bounds, "soc_max", f"{where}: soc_bounds"),
        soc_ref=_number(data, "soc_ref", where),
        env=env,
        safe_inputs={k: _number(safe, k, f"{where}: safe_inputs") for k in SAFE_INPUT_ACTIONS},
        provenance={str(k): str(v) for k, v in _field(data, "provenance", dict, where).items()},
    )
