"""Building a configuration from its layers: the defaults < the environment (:data:`ENV_VARS`) < a TOML or
YAML file < ``--set`` overrides; values parsed by type (never evaluated), unknown keys and wrong types
named; and the dict views of a config (MLflow params, registry keys)."""

from __future__ import annotations

import dataclasses
import os
import tomllib
import types
import typing
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

from workbench.config.schema import (
    MOVED_KEYS,
    RESULT_NEUTRAL,
    ConfigError,
    WorkbenchConfig,
    identifies,
    identity_name,
)


def result_sections(cfg: WorkbenchConfig) -> dict[str, dict[str, Any]]:
    """The config sections that decide a trained result, without their :data:`RESULT_NEUTRAL` fields:
    ``ppo`` and ``env``; with SAC or TD3 also ``agent`` and ``offpolicy``, with the DP clone ``agent``;
    and ``clone``, ``guided`` and ``offline`` when a field of them is off its default
    (:data:`OMITTED_AT_DEFAULT`).
    Under PPO ``agent`` and ``offpolicy`` are neutral (PPO reads neither), so a PPO run's registry keys
    are those from before they existed."""
    sections = {"ppo": result_dict(cfg.ppo, "ppo"), "env": result_dict(cfg.env, "env")}
    if cfg.agent.algo != "ppo":
        sections["agent"] = to_dict(cfg.agent)
    if cfg.agent.algo in ("sac", "td3"):
        sections["offpolicy"] = to_dict(cfg.offpolicy)
    clone = result_dict(cfg.clone, "clone")
    if clone:
        sections["clone"] = clone
    guided = result_dict(cfg.guided, "guided")
    if guided:
        sections["guided"] = guided
    offline = result_dict(cfg.offline, "offline")
    if offline:
        sections["offline"] = offline
    return sections


def neutral_keys(cfg: WorkbenchConfig) -> frozenset[str]:
    """The dotted keys of ``cfg`` that decide no result: :data:`RESULT_NEUTRAL`, under PPO every
    ``agent.*`` key, and unless SAC or TD3 every ``offpolicy.*`` key (see :func:`result_sections`)."""
    unused: set[str] = set()
    if cfg.agent.algo == "ppo":
        unused |= {f"agent.{k}" for k in to_dict(cfg.agent)}
    if cfg.agent.algo not in ("sac", "td3"):
        unused |= {f"offpolicy.{k}" for k in to_dict(cfg.offpolicy)}
    return RESULT_NEUTRAL | unused


# The environment layer: dotted key -> the variable that sets it (MLflow's names, so that a shell set up
# for MLflow points the workbench at the same store). An empty variable counts as unset.
ENV_VARS: Mapping[str, str] = {
    "tracking.mlflow_uri": "MLFLOW_TRACKING_URI",
    "tracking.experiment": "MLFLOW_EXPERIMENT_NAME",
}

SOURCE_DEFAULT = "default"
SOURCE_SET = "--set"


@dataclasses.dataclass(frozen=True)
class ResolvedConfig:
    """A resolved configuration and, per dotted key, the layer its value came from: ``default``,
    ``env VARIABLE``, the config file's path or ``--set``."""

    config: WorkbenchConfig
    sources: Mapping[str, str]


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


def from_mapping(
    cls: type[T],
    data: Mapping[str, Any],
    where: str = "config",
    name_of: Callable[[str], str | None] | None = None,
) -> T:
    """Build dataclass ``cls`` from a nested mapping, rejecting unknown keys and wrong types.

    Errors name ``where`` and the dotted key; ``name_of(dotted key)`` may name the key better (the layer
    the value came from: ``--set ppo.gamma``), None leaving ``where``'s name.
    """
    return _from_mapping(cls, data, where, "", name_of or (lambda key: None))


def _from_mapping(
    cls: type[T], data: Mapping[str, Any], where: str, prefix: str, name_of: Callable[[str], str | None]
) -> T:
    def named(key: str) -> str:
        return name_of(prefix + key) or f"{where}.{key}"

    if not isinstance(data, Mapping):
        raise ConfigError(f"{name_of(prefix.rstrip('.')) or where}: expected a table of keys, got {data!r}")
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if key not in fields:
            valid = ", ".join(sorted(fields))
            what = name_of(prefix + key) or where
            raise ConfigError(f"{what}: unknown key {key!r}; valid keys are: {valid}")
        tp = hints[key]
        if dataclasses.is_dataclass(tp):
            kwargs[key] = _from_mapping(tp, value, f"{where}.{key}", f"{prefix}{key}.", name_of)  # type: ignore[arg-type]
        else:
            kwargs[key] = _coerce(value, tp, named(key))
    try:
        return cls(**kwargs)
    except ConfigError as exc:  # a section's own check (__post_init__), keyed relative to the section
        field, sep, rest = str(exc).partition(":")
        better = name_of(prefix + field) if sep and field in fields else None
        raise ConfigError(f"{better}:{rest}" if better else f"{where}.{exc}") from exc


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


def setup_dict(section_cfg: Any, section: str) -> dict[str, Any]:
    """``to_dict`` of config section ``section`` without its :data:`RESULT_NEUTRAL` fields."""
    return {k: v for k, v in to_dict(section_cfg).items() if f"{section}.{k}" not in RESULT_NEUTRAL}


def result_dict(section_cfg: Any, section: str) -> dict[str, Any]:
    """``to_dict`` of config section ``section`` with only the fields that :func:`identifies`."""
    return {
        identity_name(f"{section}.{k}").partition(".")[2]: v
        for k, v in to_dict(section_cfg).items()
        if identifies(f"{section}.{k}", v)
    }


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


def _env_layer(environ: Mapping[str, str]) -> dict[str, dict[str, Any]]:
    """The nested mapping the set variables of :data:`ENV_VARS` give."""
    layer: dict[str, dict[str, Any]] = {}
    for key, var in ENV_VARS.items():
        value = environ.get(var, "")
        if value:
            section, field = key.split(".")
            layer.setdefault(section, {})[field] = value
    return layer


def _deep_merge(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, section by section (``top``'s values win)."""
    out: dict[str, Any] = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = _deep_merge(out[key], value)
        else:
            out[key] = value
    return out


def _dotted_keys(data: Mapping[str, Any]) -> list[str]:
    """The ``section.key`` names of a nested mapping's values (lists are values: tuple fields)."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        _flatten_into(flat, key, value)
    return list(flat)


# Keys that name a vehicle's file rather than a built-in preset (old key -> new key): refused with the new
# name (resolve), as MOVED_KEYS are.
VEHICLE_KEYS_RENAMED: Mapping[str, str] = {"env.preset": "env.vehicle"}


def _refuse_moved(key: str, where: str) -> None:
    """A :class:`ConfigError` when dotted ``key`` is one of :data:`MOVED_KEYS` or
    :data:`VEHICLE_KEYS_RENAMED`, naming its new name."""
    if key in VEHICLE_KEYS_RENAMED:
        raise ConfigError(
            f"{where}: {key} is {VEHICLE_KEYS_RENAMED[key]}: a vehicle is a file, named as in data/vehicles/ "
            "(paper, prius-nhw20, ...) or given as a path to one; rename the key, e.g. "
            "vehicle = 'paper' under env in the file, or --set env.vehicle=paper (`workbench vehicle list` "
            "lists the vehicles)"
        )
    if key in MOVED_KEYS:
        raise ConfigError(
            f"{where}: {key} is now {MOVED_KEYS[key]} (the clone's options moved from [ppo] to their own "
            f"section [clone], without the bc_ prefix); rename the key"
        )


def resolve(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    environ: Mapping[str, str] | None = None,
) -> ResolvedConfig:
    """Resolve the configuration, defaults < environment < file at ``path`` < ``overrides``
    (``section.key=value``), and record which layer each value came from.

    ``environ`` defaults to ``os.environ``; only the variables of :data:`ENV_VARS` are read.
    """
    overrides = list(overrides)
    env = _env_layer(os.environ if environ is None else environ)
    data = read_file(path) if path is not None else {}
    where = str(path) if path is not None else "config"
    for key in _dotted_keys(data):
        _refuse_moved(key, where)
    for text in overrides:
        _refuse_moved(".".join(_parse_override(text)[0]), f"override {text!r}")
    layers = {key: f"env {ENV_VARS[key]}" for key in _dotted_keys(env)}
    layers.update(dict.fromkeys(_dotted_keys(data), str(path)))
    layers.update({".".join(_parse_override(text)[0]): SOURCE_SET for text in overrides})
    cfg = from_mapping(
        WorkbenchConfig, merge(_deep_merge(env, data), overrides), where, lambda key: _named(key, layers)
    )
    sources = dict.fromkeys(flatten(cfg), SOURCE_DEFAULT)
    sources.update(layers)
    return ResolvedConfig(cfg, sources)


def _named(key: str, layers: Mapping[str, str]) -> str | None:
    """Dotted ``key`` (or the first given key under it) named with the layer its value came from, as
    ``config show`` names it: ``--set ppo.gamma``, ``env MLFLOW_TRACKING_URI (tracking.mlflow_uri)``,
    ``FILE: ppo.gamma``; None for a key no layer gave."""
    found = key if key in layers else next((k for k in layers if k.startswith(key + ".")), None)
    if found is None:
        return None
    source = layers[found]
    if source == SOURCE_SET:
        return f"--set {found}"
    if source.startswith("env "):
        return f"{source} ({found})"
    return f"{source}: {found}"


def load_config(
    path: str | Path | None = None,
    overrides: Iterable[str] = (),
    environ: Mapping[str, str] | None = None,
) -> WorkbenchConfig:
    """The configuration of :func:`resolve` (defaults < environment < file < ``overrides``)."""
    return resolve(path, overrides, environ).config


def replace(cfg: T, **changes: Any) -> T:
    """A copy of a frozen config section with some fields changed (type-checked)."""
    hints = get_type_hints(type(cfg))
    unknown = sorted(set(changes) - set(hints))
    if unknown:
        valid = ", ".join(sorted(hints))
        raise ConfigError(f"{type(cfg).__name__}: unknown key {unknown[0]!r}; valid keys are: {valid}")
    checked = {k: _coerce(v, hints[k], f"{type(cfg).__name__}.{k}") for k, v in changes.items()}
    try:
        return dataclasses.replace(cfg, **checked)  # type: ignore[type-var]
    except ConfigError as exc:  # the section's own check, as in from_mapping
        raise ConfigError(f"{type(cfg).__name__}.{exc}") from exc
