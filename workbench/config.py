"""One typed configuration schema for the workbench.

Every tunable value lives in a frozen dataclass below. A configuration is built from three layers with a
fixed precedence: the dataclass defaults < a TOML or YAML file < CLI overrides (``section.key=value``).
Unknown keys are errors naming the valid ones; a wrong type names the field and the value. Values are
parsed by type, never evaluated.
"""

from __future__ import annotations

import dataclasses
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the source, key and value."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The HEV environment: powertrain preset, cost function eq. (7) and episode set-up."""

    preset: Literal["paper", "prius-nhw20"] = "paper"
    initial_soc: float = 0.65
    soc_ref: float = 0.65  # Table 1
    soc_penalty_weight: float = 1000.0  # lambda of eq. (7)
    cycle_order: Literal["sequential", "sampled"] = "sampled"
    # How the normalised action a in [-1, 1] becomes the engine torque request (workbench.envs):
    # "linear" (the paper, eq. (8)): T = (a + 1) / 2 * 115 Nm. "on-off" (not in the paper): a <= 0 is
    # engine off (0 Nm) and a in (0, 1] maps linearly onto [engine_on_min_torque_nm, 115] Nm, so half
    # the action range stops the engine and the rest runs it where it is efficient: on the 1NZ-FXE map
    # torques below ~40 Nm are at most ~4 kW on the optimal operating line, where electric drive is
    # cheaper (workbench.baselines.rule). DP keeps the full torque grid, a superset of both maps.
    action_map: Literal["linear", "on-off"] = "linear"
    engine_on_min_torque_nm: float = 40.0


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; the defaults are the paper's (section 3.2)."""

    learning_rate: float = 0.01
    gamma: float = 0.9
    n_steps: int = 512  # K
    batch_size: int = 64  # mini-batch size
    n_epochs: int = 10
    clip_range: float = 0.2  # epsilon of eq. (20)
    gae_lambda: float = 0.92  # lambda of eq. (22)
    vf_coef: float = 0.5  # c1 of eq. (21)
    ent_coef: float = 0.01  # c2 of eq. (21)
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    activation: Literal["tanh", "relu"] = "tanh"
    n_envs: int = 8
    # Not in the paper (SB3's defaults, which the paper's runs used): the initial log standard deviation
    # of the Gaussian policy; 0.0 gives std 1 over the action range [-1, 1].
    log_std_init: float = 0.0
    # Not in the paper: PPO learns from reward * reward_scale (1.0: the paper's eq. (7) as is). Smaller
    # values and value loss, so the value gradient weighs less in the joint max_grad_norm clip; episode
    # metrics and evaluation always report the unscaled eq. (7).
    reward_scale: float = 1.0
    # Not in the paper: PPO learns from eq. (7) + charge_value_g_per_soc * (SOC_{t+1} - SOC_t) per step
    # (0.0: eq. (7) as is). Over an episode the credits telescope to charge_value_g_per_soc * (SOC_T -
    # SOC_0), so PPO maximises eq. (7) with the battery's net change valued as fuel; a short-horizon
    # learner (gamma 0.98, ~50 s) then sees what charge is worth at once instead of only through the
    # SOC penalty it avoids later. For reference, workbench.metrics' SOC correction values one unit of
    # SOC at 342 g. Training only, like reward_scale: episode metrics and evaluation report eq. (7).
    charge_value_g_per_soc: float = 0.0
    # Not in the paper: which implementation trains. "sb3": stable-baselines3's PPO, one agent per
    # process. "vectorised": workbench.agents.vectorised, the same algorithm for many agents of one
    # config at once (stacked parameters, one batched update); its agents are saved as SB3 PPO zips.
    trainer: Literal["sb3", "vectorised"] = "sb3"


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """Where runs are recorded (MLflow) and under which experiment."""

    mlflow_uri: str = "sqlite:///mlflow.db"
    experiment: str = "workbench"


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which processed dataset and pool manifest the commands use."""

    dataset: str = "cmap"
    pool_manifest: str = "data/pool.json"


@dataclasses.dataclass(frozen=True)
class WorkbenchConfig:
    """The whole configuration: one section per concern."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)


T = TypeVar("T")

_TRUE = {"true", "1", "yes", "on"}
_FALSE = {"false", "0", "no", "off"}


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; strings from the CLI are parsed by type."""
    origin = get_origin(tp)
    if origin is Literal:
        choices = get_args(tp)
        if value not in choices:
            raise ConfigError(f"{where}: {value!r} is not one of {', '.join(map(repr, choices))}")
        return value
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.lower() in {"none", "null"}):
            return None
        return _coerce(value, args[0], where)
    if origin is tuple:
        (item_tp, *_rest) = get_args(tp)
        if isinstance(value, str):
            text = value.strip().strip("[]()")
            value = [v.strip() for v in text.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list of {_type_name(item_tp)}, got {value!r}")
        return tuple(_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in _TRUE | _FALSE:
            return value.lower() in _TRUE
        raise ConfigError(f"{where}: expected a boolean, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if isinstance(value, (int, float)):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    raise ConfigError(f"{where}: unsupported field type {_type_name(tp)}")  # pragma: no cover


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str = "config") -> T:
    """Build dataclass ``cls`` from a nested mapping, rejecting unknown keys and wrong types."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table of keys, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            valid = ", ".join(sorted(fields))
            raise ConfigError(f"{where}: unknown key {key!r}; valid keys are: {valid}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = from_mapping(tp, value, f"{where}.{key}")  # type: ignore[arg-type]
        else:
            kwargs[key] = _coerce(value, tp, f"{where}.{key}")
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict of a config (tuples become lists), for logging and for writing files."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        elif isinstance(value, tuple):
            out[f.name] = list(value)
        else:
            out[f.name] = value
    return out


def flatten(cfg: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted ``section.key -> value`` view, e.g. for MLflow params."""
    flat: dict[str, Any] = {}
    for key, value in to_dict(cfg).items():
        _flatten_into(flat, f"{prefix}{key}", value)
    return flat


def _flatten_into(flat: dict[str, Any], key: str, value: Any) -> None:
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten_into(flat, f"{key}.{k}", v)
    else:
        flat[key] = value


def read_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML (``.toml``) or YAML (``.yaml``/``.yml``) config file into a mapping."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path}: config file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            with path.open("rb") as fh:
                return tomllib.load(fh)
        if suffix in {".yaml", ".yml"}:
            loaded = yaml.safe_load(path.read_text()) or {}
            if not isinstance(loaded, dict):
                raise ConfigError(f"{path}: the top level must be a mapping of sections")
            return loaded
    except (tomllib.TOMLDecodeError, yaml.YAMLError) as exc:
        raise ConfigError(f"{path}: cannot parse: {exc}") from exc
    raise ConfigError(f"{path}: unknown config format {suffix!r}; use .toml, .yaml or .yml")


def _parse_override(text: str) -> tuple[list[str], str]:
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected section.key=value")
    key, value = text.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if len(parts) < 2:
        raise ConfigError(f"override {text!r}: the key must be section.key, e.g. ppo.learning_rate")
    return parts, value.strip()


def merge(base: dict[str, Any], overrides: Iterable[str]) -> dict[str, Any]:
    """Apply ``section.key=value`` overrides (strings) onto a nested mapping, returning a new one."""
    merged: dict[str, Any] = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
    for text in overrides:
        parts, value = _parse_override(text)
        node = merged
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"override {text!r}: {part!r} is a value, not a section")
            node[part] = child = dict(child)
            node = child
        node[parts[-1]] = value
    return merged


def load_config(path: str | Path | None = None, overrides: Iterable[str] = ()) -> WorkbenchConfig:
    """Resolve the configuration: defaults < file at ``path`` < ``overrides`` (``section.key=value``)."""
    data = read_file(path) if path is not None else {}
    where = str(path) if path is not None else "config"
    return from_mapping(WorkbenchConfig, merge(data, overrides), where)


def replace(cfg: T, **changes: Any) -> T:
    """A copy of a frozen config section with some fields changed (type-checked)."""
    hints = get_type_hints(type(cfg))
    unknown = sorted(set(changes) - set(hints))
    if unknown:
        valid = ", ".join(sorted(hints))
        raise ConfigError(f"{type(cfg).__name__}: unknown key {unknown[0]!r}; valid keys are: {valid}")
    checked = {k: _coerce(v, hints[k], f"{type(cfg).__name__}.{k}") for k, v in changes.items()}
    return dataclasses.replace(cfg, **checked)  # type: ignore[type-var]
