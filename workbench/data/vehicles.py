"""Vehicle files: ``data/vehicles/<name>.toml`` read, validated and built into a :class:`Powertrain`.

A vehicle file holds the scalar parameters of :class:`~workbench.powertrain.params.PowertrainParams`
(sections ``[vehicle]``, ``[gear]``, ``[engine]``, ``[mg1]``, ``[mg2]``, ``[battery]``, every value with
its unit in its name and a ``# source`` comment), the ``[maps]`` it runs on (a folder of map CSVs
relative to the file, and torque/fuel scale factors applied to them,
:func:`~workbench.powertrain.maps.scale_engine_map`), an optional ``[label]`` (EPA figures) and an
optional ``[provenance]`` (free text: where an imported file came from). The format is documented in
``docs/guides/vehicles.md``.

Invariants, checked by :func:`check_vehicle` and on every load: every error names the file, the field,
the value and what is allowed; a file's content, not its name, decides :func:`vehicle_hash`, which every
cache key and every run's provenance carry.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import re
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from workbench.paths import data_dir
from workbench.powertrain.maps import (
    MG1_LOSS_FILE,
    MG2_LOSS_FILE,
    MapError,
    read_engine_map,
    read_motor_map,
    scale_engine_map,
    scale_motor_map,
)
from workbench.powertrain.params import (
    BatteryParams,
    EngineParams,
    GearParams,
    MotorParams,
    Powertrain,
    PowertrainParams,
    VehicleParams,
    build_powertrain,
)

FORMAT = 1
SUFFIX = ".toml"
PARAM_SECTIONS: dict[str, type] = {
    "vehicle": VehicleParams,
    "gear": GearParams,
    "engine": EngineParams,
    "mg1": MotorParams,
    "mg2": MotorParams,
    "battery": BatteryParams,
}
# Sections whose every ``key = value`` line must end with a ``# source`` comment.
SOURCED_SECTIONS = (*PARAM_SECTIONS, "maps")
MPG_TO_L_PER_100KM = 235.2145833  # 100 km * 3.785411784 L/gal / 1.609344 km/mi


class VehicleError(ValueError):
    """A vehicle file is missing or invalid; the message names the file, the field, the value and the rule."""


class VehicleMapError(VehicleError, MapError):
    """A map of a vehicle file is missing or malformed: the vehicle file, then the map's file, row, field."""


@dataclasses.dataclass(frozen=True)
class MapsSpec:
    """Where a vehicle's maps are and how they are scaled from them (:mod:`workbench.powertrain.maps`)."""

    folder: str = "../maps"  # relative to the vehicle file
    engine_torque_scale: float = 1.0
    engine_fuel_scale: float = 1.0  # fuel rate factor on top of the torque scaling (BSFC ratio)
    mg1_torque_scale: float = 1.0
    mg2_torque_scale: float = 1.0
    rule: str = ""  # how the scale factors were chosen (imported files)


@dataclasses.dataclass(frozen=True)
class LabelSpec:
    """Label fuel economy of the real vehicle (miles per gallon gasoline equivalent), where known."""

    udds_mpgge: float | None = None
    hwy_mpgge: float | None = None
    comb_mpgge: float | None = None
    source: str = ""

    def l_per_100km(self, which: str) -> float | None:
        """``udds``/``hwy``/``comb`` figure in L/100 km, or None."""
        mpg = getattr(self, f"{which}_mpgge")
        return None if mpg is None else MPG_TO_L_PER_100KM / float(mpg)


@dataclasses.dataclass(frozen=True)
class VehicleFile:
    """A parsed and validated vehicle file."""

    path: Path
    params: PowertrainParams
    maps: MapsSpec
    description: str
    label: LabelSpec | None
    provenance: Mapping[str, str]

    @property
    def maps_folder(self) -> Path:
        folder = Path(self.maps.folder)
        return (folder if folder.is_absolute() else self.path.parent / folder).resolve()


def vehicles_dir() -> Path:
    """``data/vehicles/``: the committed vehicle files."""
    return data_dir() / "vehicles"


def list_vehicles(folder: Path | None = None) -> list[str]:
    """Names of the vehicle files in ``folder`` (default :func:`vehicles_dir`), sorted."""
    return sorted(p.stem for p in (folder or vehicles_dir()).glob(f"*{SUFFIX}") if p.is_file())


def vehicle_path(vehicle: str | Path) -> Path:
    """The file of ``vehicle``: a name in ``data/vehicles/`` or a path (a ``.toml`` or with a ``/``)."""
    text = str(vehicle)
    if isinstance(vehicle, Path) or text.endswith(SUFFIX) or "/" in text:
        path = Path(text).expanduser().resolve()
        if not path.is_file():
            raise VehicleError(f"{path}: vehicle file not found")
        return path
    path = vehicles_dir() / f"{text}{SUFFIX}"
    if not path.is_file():
        known = ", ".join(list_vehicles()) or "(none)"
        raise VehicleError(
            f"env.vehicle: unknown vehicle {text!r}; choose one of {known} (data/vehicles/*.toml) or give a"
            " path to a vehicle file"
        )
    return path


# --------------------------------------------------------------------------------------------------
# Parsing and validation of the scalars
# --------------------------------------------------------------------------------------------------


def _fail(path: Path, field: str, value: object, allowed: str) -> VehicleError:
    return VehicleError(f"{path}: {field} = {value!r}: {allowed}")


def _table(path: Path, data: Mapping[str, Any], name: str, required: bool) -> Mapping[str, Any]:
    value = data.get(name)
    if value is None:
        if required:
            raise VehicleError(f"{path}: missing section [{name}]")
        return {}
    if not isinstance(value, dict):
        raise _fail(path, name, value, "must be a table [" + name + "]")
    return value


def _section(path: Path, name: str, table: Mapping[str, Any], cls: type) -> Any:
    """Build dataclass ``cls`` from ``table``: unknown, missing and wrongly typed keys are errors."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise VehicleError(
            f"{path}: unknown key {name}.{unknown[0]}; the keys of [{name}] are {', '.join(fields)}"
        )
    values: dict[str, Any] = {}
    for key, f in fields.items():
        where = f"{name}.{key}"
        if key not in table:
            if f.default is dataclasses.MISSING:
                raise VehicleError(f"{path}: missing key {where}")
            continue
        raw = table[key]
        kind = str(f.type)
        if kind == "int":
            if isinstance(raw, bool) or not isinstance(raw, int):
                raise _fail(path, where, raw, "must be an integer")
            values[key] = raw
        elif kind == "str":
            if not isinstance(raw, str):
                raise _fail(path, where, raw, "must be a string")
            values[key] = raw
        else:
            if isinstance(raw, bool) or not isinstance(raw, int | float):
                raise _fail(path, where, raw, "must be a number")
            if not math.isfinite(float(raw)):
                raise _fail(path, where, raw, "must be finite")
            values[key] = float(raw)
    return cls(**values)


def _positive(path: Path, section: str, obj: object, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise _fail(path, f"{section}.{name}", value, "must be > 0")


def _check_scalars(path: Path, p: PowertrainParams, maps: MapsSpec) -> None:
    """The rules on the scalars alone (the maps are checked against them in :func:`_check_maps`)."""
    v = p.vehicle
    _positive(path, "vehicle", v, "mass_kg", "gravity_m_per_s2", "air_density_kg_per_m3", "frontal_area_m2")
    _positive(path, "vehicle", v, "drag_coeff", "wheel_radius_m", "final_drive_ratio")
    if not 0.0 <= v.rolling_coeff < 0.1:
        raise _fail(path, "vehicle.rolling_coeff", v.rolling_coeff, "must lie in [0, 0.1)")
    _positive(path, "gear", p.gear, "sun_teeth", "ring_teeth")
    e = p.engine
    _positive(path, "engine", e, "speed_min_rpm", "action_max_torque_nm")
    if not e.speed_max_rpm > e.speed_min_rpm:
        raise _fail(path, "engine.speed_max_rpm", e.speed_max_rpm, f"must be > engine.speed_min_rpm = {e.speed_min_rpm}")
    _positive(path, "mg1", p.mg1, "max_speed_rpm")
    _positive(path, "mg2", p.mg2, "max_speed_rpm")
    b = p.battery
    _positive(path, "battery", b, "open_circuit_voltage_v", "capacity_ah", "internal_resistance_ohm")
    if not 0.0 <= b.soc_min < 1.0:
        raise _fail(path, "battery.soc_min", b.soc_min, "must lie in [0, 1) (a fraction)")
    if not b.soc_min < b.soc_max <= 1.0:
        raise _fail(path, "battery.soc_max", b.soc_max, f"must lie in (battery.soc_min = {b.soc_min}, 1]")
    i_peak_a = b.open_circuit_voltage_v / (2.0 * b.internal_resistance_ohm)  # eq. (5) has a real root below it
    if not b.current_min_a < 0.0:
        raise _fail(path, "battery.current_min_a", b.current_min_a, "must be < 0 A (charging)")
    if not 0.0 < b.current_max_a < i_peak_a:
        raise _fail(
            path,
            "battery.current_max_a",
            b.current_max_a,
            f"must lie in (0, V_oc / (2 R0)) = (0, {i_peak_a:.6g}) A with V_oc = {b.open_circuit_voltage_v} V"
            f" and R0 = {b.internal_resistance_ohm} ohm (beyond it eq. (5) has no real solution)",
        )
    p_peak_kw = b.open_circuit_voltage_v**2 / (4.0 * b.internal_resistance_ohm) / 1e3
    if not b.power_min_kw < 0.0:
        raise _fail(path, "battery.power_min_kw", b.power_min_kw, "must be < 0 kW (charging)")
    if not 0.0 < b.power_max_kw <= p_peak_kw:
        raise _fail(
            path,
            "battery.power_max_kw",
            b.power_max_kw,
            f"must lie in (0, V_oc^2 / (4 R0)] = (0, {p_peak_kw:.6g}] kW, the most a battery of V_oc ="
            f" {b.open_circuit_voltage_v} V and R0 = {b.internal_resistance_ohm} ohm can deliver",
        )
    for name in ("engine_torque_scale", "engine_fuel_scale", "mg1_torque_scale", "mg2_torque_scale"):
        value = getattr(maps, name)
        if not (math.isfinite(value) and value > 0):
            raise _fail(path, f"maps.{name}", value, "must be a finite number > 0")


_LINE = re.compile(r"^\s*([A-Za-z0-9_]+)\s*=\s*(.*)$")
_SECTION = re.compile(r"^\s*\[([A-Za-z0-9_.]+)\]\s*(#.*)?$")
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')


def _check_comments(path: Path, text: str) -> None:
    """Every ``key = value`` line of a parameter section ends with a ``# source`` comment."""
    section = ""
    for number, line in enumerate(text.splitlines(), start=1):
        head = _SECTION.match(line)
        if head:
            section = head.group(1)
            continue
        match = _LINE.match(line)
        if not match or section not in SOURCED_SECTIONS:
            continue
        if "#" not in _STRING.sub('""', match.group(2)):
            raise VehicleError(
                f"{path}: line {number}, {section}.{match.group(1)}: no source comment; every parameter ends"
                " with '# <where the value comes from>'"
            )


def read_vehicle(vehicle: str | Path) -> VehicleFile:
    """Parse and validate the scalars of a vehicle file (a name in ``data/vehicles/`` or a path)."""
    path = vehicle_path(vehicle)
    text = path.read_text()
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise VehicleError(f"{path}: not valid TOML: {exc}") from None
    known = {"format", "name", "description", *PARAM_SECTIONS, "maps", "label", "provenance"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise VehicleError(f"{path}: unknown key {unknown[0]!r}; the top-level keys are {', '.join(sorted(known))}")
    if data.get("format") != FORMAT:
        raise _fail(path, "format", data.get("format"), f"must be {FORMAT} (the vehicle file format)")
    name = data.get("name")
    if not isinstance(name, str) or not re.fullmatch(r"[a-z0-9][a-z0-9._-]*", name):
        raise _fail(path, "name", name, "must be a lower-case name of letters, digits, '.', '_' or '-'")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise _fail(path, "description", description, "must be a string")
    _check_comments(path, text)
    sections = {s: _section(path, s, _table(path, data, s, True), cls) for s, cls in PARAM_SECTIONS.items()}
    params = PowertrainParams(name=name, **sections)
    maps = _section(path, "maps", _table(path, data, "maps", True), MapsSpec)
    label_table = _table(path, data, "label", False)
    label = _section(path, "label", label_table, _LabelFields) if label_table else None
    provenance = _table(path, data, "provenance", False)
    for key, value in provenance.items():
        if not isinstance(value, str):
            raise _fail(path, f"provenance.{key}", value, "must be a string")
    _check_scalars(path, params, maps)
    return VehicleFile(
        path,
        params,
        maps,
        description,
        None if label is None else LabelSpec(label.udds_mpgge, label.hwy_mpgge, label.comb_mpgge, label.source),
        dict(provenance),
    )


@dataclasses.dataclass(frozen=True)
class _LabelFields:
    """``[label]`` as read (floats; absent figures stay None)."""

    udds_mpgge: float | None = None
    hwy_mpgge: float | None = None
    comb_mpgge: float | None = None
    source: str = ""


# --------------------------------------------------------------------------------------------------
# Maps against the declared ranges, the powertrain and its hash
# --------------------------------------------------------------------------------------------------


def _check_maps(vf: VehicleFile, pt: Powertrain) -> None:
    """The maps cover the declared ranges: engine speeds and action torque, MG speeds."""
    path, e = vf.path, vf.params.engine
    em = pt.engine_map
    lo, hi = float(em.speed_rpm[0]), float(em.speed_rpm[-1])
    fl_lo, fl_hi = float(em.full_load_speed_rpm[0]), float(em.full_load_speed_rpm[-1])
    if e.speed_min_rpm < max(lo, fl_lo) or e.speed_max_rpm > min(hi, fl_hi):
        raise VehicleError(
            f"{path}: engine.speed_min_rpm..speed_max_rpm = {e.speed_min_rpm}..{e.speed_max_rpm}: the engine"
            f" maps ({em.source}) cover only {max(lo, fl_lo)}..{min(hi, fl_hi)} rpm; narrow the range or"
            " extend the maps"
        )
    top_nm = float(em.torque_nm[-1])
    if e.action_max_torque_nm > top_nm + 1e-9:
        raise _fail(
            path,
            "engine.action_max_torque_nm",
            e.action_max_torque_nm,
            f"the engine fuel map ({em.source}, torque x {vf.maps.engine_torque_scale}) reaches only"
            f" {top_nm:.6g} Nm; must be <= that",
        )
    for name, mg in (("mg1", pt.mg1_map), ("mg2", pt.mg2_map)):
        limit = getattr(vf.params, name).max_speed_rpm
        if limit > float(mg.speed_rpm[-1]):
            raise _fail(
                path,
                f"{name}.max_speed_rpm",
                limit,
                f"the {name} map ({mg.source}) reaches only {float(mg.speed_rpm[-1])!r} rpm; must be <= that",
            )


def build_vehicle(vf: VehicleFile, maps_dir: str | Path | None = None) -> Powertrain:
    """The :class:`Powertrain` of a parsed vehicle file; ``maps_dir`` replaces its maps folder."""
    folder = Path(maps_dir).resolve() if maps_dir is not None else vf.maps_folder
    m = vf.maps
    try:
        engine = read_engine_map(folder)
        if m.engine_torque_scale != 1.0 or m.engine_fuel_scale != 1.0:
            engine = scale_engine_map(engine, m.engine_torque_scale)
            if m.engine_fuel_scale != 1.0:
                engine = dataclasses.replace(engine, fuel_rate_g_per_s=engine.fuel_rate_g_per_s * m.engine_fuel_scale)
        mg1 = scale_motor_map(read_motor_map(folder / MG1_LOSS_FILE, "mg1"), m.mg1_torque_scale)
        mg2 = scale_motor_map(read_motor_map(folder / MG2_LOSS_FILE, "mg2"), m.mg2_torque_scale)
        pt = build_powertrain(vf.params, engine, mg1, mg2, str(folder))
    except MapError as exc:
        raise VehicleMapError(f"{vf.path}: maps.folder = {m.folder!r}: {exc}") from None
    except ValueError as exc:
        raise VehicleError(f"{vf.path}: {exc}") from None
    _check_maps(vf, pt)
    return pt


def load_powertrain(vehicle: str | Path = "paper", maps_dir: str | Path | None = None) -> Powertrain:
    """The :class:`Powertrain` of ``vehicle`` (a name in ``data/vehicles/`` or a path), validated.

    ``maps_dir`` replaces the file's maps folder (a user's own CSVs). Cached per (file, maps folder,
    modification times), so building many envs reads the files once. Raises :class:`VehicleError`.
    """
    path = vehicle_path(vehicle)
    vf_folder = Path(maps_dir).resolve() if maps_dir is not None else None
    folder = vf_folder if vf_folder is not None else read_vehicle(path).maps_folder
    stamps = tuple((p.name, p.stat().st_mtime_ns) for p in sorted(folder.glob("*.csv")) if p.is_file())
    return _load_cached(str(path), path.stat().st_mtime_ns, None if vf_folder is None else str(vf_folder), stamps)


@functools.lru_cache(maxsize=16)
def _load_cached(path: str, _mtime: int, maps_dir: str | None, _stamps: tuple[tuple[str, int], ...]) -> Powertrain:
    return build_vehicle(read_vehicle(Path(path)), maps_dir)


def check_vehicle(vehicle: str | Path) -> Powertrain:
    """Read, validate and build ``vehicle``; raises :class:`VehicleError` naming what is wrong."""
    return build_vehicle(read_vehicle(vehicle))


def vehicle_hash(vehicle: str | Path | Powertrain) -> str:
    """Content hash of a vehicle: its parameters (without the name) and its scaled maps, 16 hex digits.

    Two files with the same content hash the same; a changed value or map entry changes it. Part of every
    DP and baseline cache key and of every run's provenance (:data:`workbench.tags.VEHICLE_HASH`).
    """
    pt = vehicle if isinstance(vehicle, Powertrain) else load_powertrain(vehicle)
    params = dataclasses.asdict(pt.params)
    params.pop("name")
    h = hashlib.sha256(json.dumps(params, sort_keys=True).encode())
    em, mg1, mg2 = pt.engine_map, pt.mg1_map, pt.mg2_map
    arrays = [em.speed_rpm, em.torque_nm, em.fuel_rate_g_per_s, em.full_load_speed_rpm, em.full_load_torque_nm]
    for mg in (mg1, mg2):
        arrays += [mg.speed_rpm, mg.max_torque_nm, mg.loss_c0_kw, mg.loss_c1_kw_per_nm, mg.loss_c2_kw_per_nm2]
    for array in arrays:
        h.update(np.ascontiguousarray(array, dtype="<f8").tobytes())
    return h.hexdigest()[:16]


# Content hashes of the two vehicles that were built-in presets (paper, prius-nhw20) before vehicles were
# files, whose results are keyed by their name alone (:data:`workbench.config.IDENTITY_NAMES`). With this
# content a vehicle's hash is left out of result identities, as an option at its default is, so stored
# experts, students and studies stay found; any other content (another vehicle, an edited file) enters
# them (:func:`vehicle_identity`).
NAME_KEYED_HASHES = frozenset({"3185d5db080763c4", "f2b88f323b338a86"})


def vehicle_identity(vehicle: str | Path | Powertrain) -> dict[str, str]:
    """``{"vehicle_hash": ...}`` for the registry keys and study hashes, empty for a vehicle of
    :data:`NAME_KEYED_HASHES`: a result's identity holds the vehicle's content, not only its name."""
    digest = vehicle_hash(vehicle)
    return {} if digest in NAME_KEYED_HASHES else {"vehicle_hash": digest}
