"""Component maps: the parametric engine fuel map and MG loss maps, their CSV form, and the OOL.

No openly licensed 2-D map of the Prius engine or motors exists, so the maps are generated from small
physical models calibrated to published anchors (see :data:`ENGINE_ANCHORS`), written to
``data/maps/*.csv`` with a provenance file, and read back from there. A user can drop in CSVs of the
same shape (same columns and grid rules); :func:`read_engine_map` and :func:`read_motor_map` check them
and name the file, row, field and value of any bad entry.

Regenerate the committed tables with ``python -m workbench.powertrain.maps [--out DIR]``.

Engine (1NZ-FXE, 1.497 L Atkinson-cycle four-cylinder of the Prius NHW20):
    fuel power = (T + T_friction(n) + T_pumping(T, n)) * omega / eta_indicated(n)   (Willans form)
with a Heywood-style friction mean effective pressure quadratic in speed, a pumping term that vanishes
at full load, and an indicated efficiency with a mild optimum at mid speed. The full-load curve passes
through 115 Nm at 4200 rpm and 57 kW at 5000 rpm (the paper's text), 90 Nm at 1000 rpm (assumed).

MG1/MG2: loss power in quadratic-in-torque form per speed, ``loss = c0(n) + c1(n)*T + c2(n)*T**2``
(iron + windage in ``c0``, copper loss in ``c2`` with field weakening above base speed), tabulated over
speed with the torque envelope. The quadratic form lets the model invert electrical power to torque in
closed form (regenerative braking split, battery-limited motoring) instead of by search.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

RPM_TO_RAD_PER_S = math.pi / 30.0
LHV_J_PER_G = 42_600.0  # lower heating value of gasoline, 42.6 MJ/kg

ENGINE_FUEL_MAP_FILE = "engine_fuel_map.csv"
ENGINE_FULL_LOAD_FILE = "engine_full_load.csv"
MG1_LOSS_FILE = "mg1_loss_map.csv"
MG2_LOSS_FILE = "mg2_loss_map.csv"
PROVENANCE_FILE = "PROVENANCE.md"

ENGINE_FUEL_MAP_COLUMNS = ("speed_rpm", "torque_nm", "fuel_rate_g_per_s")
ENGINE_FULL_LOAD_COLUMNS = ("speed_rpm", "max_torque_nm")
MOTOR_LOSS_COLUMNS = ("speed_rpm", "max_torque_nm", "loss_c0_kw", "loss_c1_kw_per_nm", "loss_c2_kw_per_nm2")

# Calibration anchors the generated engine map must meet (pinned by tests/test_powertrain_maps.py).
ENGINE_ANCHORS = {
    "peak_torque_nm": 115.0,  # at 4200 rpm, paper section 2.1
    "peak_torque_speed_rpm": 4200.0,
    "peak_power_kw": 57.0,  # at 5000 rpm, paper section 2.1
    "peak_power_speed_rpm": 5000.0,
    "min_bsfc_g_per_kwh": 225.0,  # 1NZ-FXE, about 225 g/kWh near 1500-2500 rpm at high load
}


class MapError(ValueError):
    """A map file is missing or malformed; the message names the file, row, field and value."""


@dataclasses.dataclass(frozen=True, eq=False)
class EngineMap:
    """Engine fuel rate on a regular (speed, torque) grid plus the full-load torque curve."""

    speed_rpm: FloatArray  # (n_speed,) strictly increasing
    torque_nm: FloatArray  # (n_torque,) strictly increasing, starts at 0
    fuel_rate_g_per_s: FloatArray  # (n_speed, n_torque)
    full_load_speed_rpm: FloatArray  # (n_full_load,) strictly increasing
    full_load_torque_nm: FloatArray  # (n_full_load,)
    source: str = "generated"


@dataclasses.dataclass(frozen=True, eq=False)
class MotorMap:
    """An MG's torque envelope and quadratic loss coefficients over |speed|."""

    name: str
    speed_rpm: FloatArray  # (n,) strictly increasing, starts at 0
    max_torque_nm: FloatArray  # (n,) > 0, symmetric envelope for motoring and generating
    loss_c0_kw: FloatArray  # (n,) >= 0
    loss_c1_kw_per_nm: FloatArray  # (n,)
    loss_c2_kw_per_nm2: FloatArray  # (n,) > 0
    source: str = "generated"


# --------------------------------------------------------------------------------------------------
# Parametric generation
# --------------------------------------------------------------------------------------------------

_DISPLACEMENT_M3 = 1.497e-3  # 1NZ-FXE displacement (Toyota)
_NM_PER_BAR = _DISPLACEMENT_M3 * 1e5 / (4.0 * math.pi)  # four-stroke: T = mep * V_d / (4 pi)
_FMEP_BAR = (0.60, 0.12, 0.04)  # friction mep = a0 + a1 (n/1000) + a2 (n/1000)^2, Heywood form, calibrated
_PUMPING_MEP_BAR = 0.40  # pumping mep at zero load, falling linearly to 0 at full load (assumed)
_ETA_INDICATED_PEAK = 0.421  # calibrated so that min BSFC = 225 g/kWh
_ETA_PEAK_SPEED_RPM = 2500.0
_ETA_SPEED_CURVATURE = 0.02  # relative efficiency drop per (1000 rpm)^2 away from the peak speed
_FULL_LOAD_AT_1000_RPM_NM = 90.0  # assumed; the paper gives only the peak values


def full_load_torque_nm(speed_rpm: npt.ArrayLike) -> FloatArray:
    """Generated full-load curve: parabolas meeting at 115 Nm / 4200 rpm, through 57 kW at 5000 rpm."""
    n = np.asarray(speed_rpm, dtype=np.float64)
    t_peak = ENGINE_ANCHORS["peak_torque_nm"]
    n_peak = ENGINE_ANCHORS["peak_torque_speed_rpm"]
    n_rated = ENGINE_ANCHORS["peak_power_speed_rpm"]
    t_rated = ENGINE_ANCHORS["peak_power_kw"] * 1e3 / (n_rated * RPM_TO_RAD_PER_S)
    k_low = (t_peak - _FULL_LOAD_AT_1000_RPM_NM) / (n_peak - 1000.0) ** 2
    k_high = (t_peak - t_rated) / (n_rated - n_peak) ** 2
    k = np.where(n <= n_peak, k_low, k_high)
    return np.asarray(t_peak - k * (n - n_peak) ** 2, dtype=np.float64)


def parametric_fuel_rate_g_per_s(torque_nm: npt.ArrayLike, speed_rpm: npt.ArrayLike) -> FloatArray:
    """Willans-form fuel rate in g/s of the generated 1NZ-FXE map (engine on, torque >= 0)."""
    t = np.asarray(torque_nm, dtype=np.float64)
    n = np.asarray(speed_rpm, dtype=np.float64)
    omega_rad_per_s = n * RPM_TO_RAD_PER_S
    krpm = n / 1000.0
    friction_nm = _NM_PER_BAR * (_FMEP_BAR[0] + _FMEP_BAR[1] * krpm + _FMEP_BAR[2] * krpm**2)
    load = np.clip(t / full_load_torque_nm(n), 0.0, 1.0)
    pumping_nm = _NM_PER_BAR * _PUMPING_MEP_BAR * (1.0 - load)
    eta = _ETA_INDICATED_PEAK * (1.0 - _ETA_SPEED_CURVATURE * ((n - _ETA_PEAK_SPEED_RPM) / 1000.0) ** 2)
    return np.asarray((t + friction_nm + pumping_nm) * omega_rad_per_s / (eta * LHV_J_PER_G))


def generate_engine_map() -> EngineMap:
    """The parametric 1NZ-FXE map on a 100 rpm x 2.5 Nm grid, 1000-5000 rpm, 0-120 Nm."""
    speed = np.arange(1000.0, 5000.0 + 1e-9, 100.0)
    torque = np.arange(0.0, 120.0 + 1e-9, 2.5)
    fuel = parametric_fuel_rate_g_per_s(torque[None, :], speed[:, None])
    return EngineMap(speed, torque, fuel, speed.copy(), full_load_torque_nm(speed), "generated")


def generate_motor_map(
    name: str,
    *,
    peak_torque_nm: float,
    max_speed_rpm: float,
    peak_power_kw: float | None,
    base_speed_rpm: float,
    copper_kw_per_nm2: float,
    iron_kw: float,
    windage_kw: float,
) -> MotorMap:
    """Loss-model MG map on a 100 rpm grid.

    ``c0 = iron_kw * (omega/omega_ref)**1.5 + windage_kw * (omega/omega_ref)**2`` with omega_ref =
    1000 rad/s, ``c2 = copper_kw_per_nm2 * max(1, omega/omega_base)`` (field weakening raises the current
    per unit torque above base speed), ``c1 = 0``; envelope ``min(peak torque, peak power / omega)``.
    """
    speed = np.arange(0.0, max_speed_rpm + 1e-9, 100.0)
    omega = speed * RPM_TO_RAD_PER_S
    if peak_power_kw is None:
        max_torque = np.full_like(omega, peak_torque_nm)
    else:
        limit = np.divide(peak_power_kw * 1e3, omega, out=np.full_like(omega, np.inf), where=omega > 0)
        max_torque = np.minimum(peak_torque_nm, limit)
    x = omega / 1000.0
    c0 = iron_kw * x**1.5 + windage_kw * x**2
    c2 = copper_kw_per_nm2 * np.maximum(1.0, speed / base_speed_rpm)
    return MotorMap(name, speed, max_torque, c0, np.zeros_like(c0), c2, "generated")


# MG2 (traction): 50 kW, 400 Nm, 6000 rpm (Prius NHW20, ORNL 2004 Prius evaluation); base speed
# 50 kW / 400 Nm = 1194 rpm. Loss coefficients calibrated to a peak efficiency of about 0.95.
MG2_GENERATOR_ARGS: dict[str, float | None] = {
    "peak_torque_nm": 400.0,
    "max_speed_rpm": 6000.0,
    "peak_power_kw": 50.0,
    "base_speed_rpm": 50e3 / 400.0 / RPM_TO_RAD_PER_S,
    "copper_kw_per_nm2": 4.5e-5,
    "iron_kw": 4.43,  # 1.4e-4 kW at omega^1.5 in (rad/s)^1.5
    "windage_kw": 1.0,
}
# MG1 (generator): about 76 Nm up to 10000 rpm (no power rating is published, so the
# envelope is the constant torque); loss shape with an assumed 3800 rpm base speed, peak eff. ~0.95.
MG1_GENERATOR_ARGS: dict[str, float | None] = {
    "peak_torque_nm": 76.0,
    "max_speed_rpm": 10000.0,
    "peak_power_kw": None,
    "base_speed_rpm": 3800.0,
    "copper_kw_per_nm2": 1.8e-4,
    "iron_kw": 2.21,  # 0.7e-4 kW at omega^1.5 in (rad/s)^1.5
    "windage_kw": 0.5,
}


def generate_motor_maps() -> tuple[MotorMap, MotorMap]:
    """(MG1, MG2) loss maps from the documented generator arguments."""
    mg1 = generate_motor_map("mg1", **MG1_GENERATOR_ARGS)  # type: ignore[arg-type]
    mg2 = generate_motor_map("mg2", **MG2_GENERATOR_ARGS)  # type: ignore[arg-type]
    return mg1, mg2


# --------------------------------------------------------------------------------------------------
# CSV writing and reading
# --------------------------------------------------------------------------------------------------


def _fmt(x: float) -> str:
    return repr(float(x))  # shortest round-tripping decimal: reading back gives the same float


def _write_rows(path: Path, columns: Sequence[str], rows: Sequence[Sequence[float]]) -> None:
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh, lineterminator="\n")
        writer.writerow(columns)
        for row in rows:
            writer.writerow([_fmt(v) for v in row])


def write_maps(out_dir: Path) -> list[Path]:
    """Generate all maps, write them as CSV into ``out_dir`` with ``PROVENANCE.md``; return the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    engine = generate_engine_map()
    mg1, mg2 = generate_motor_maps()
    written: list[Path] = []
    path = out_dir / ENGINE_FUEL_MAP_FILE
    rows = [
        (n, t, engine.fuel_rate_g_per_s[i, j])
        for i, n in enumerate(engine.speed_rpm)
        for j, t in enumerate(engine.torque_nm)
    ]
    _write_rows(path, ENGINE_FUEL_MAP_COLUMNS, rows)
    written.append(path)
    path = out_dir / ENGINE_FULL_LOAD_FILE
    _write_rows(
        path,
        ENGINE_FULL_LOAD_COLUMNS,
        list(zip(engine.full_load_speed_rpm, engine.full_load_torque_nm, strict=True)),
    )
    written.append(path)
    for mg, fname in ((mg1, MG1_LOSS_FILE), (mg2, MG2_LOSS_FILE)):
        path = out_dir / fname
        cols = (mg.speed_rpm, mg.max_torque_nm, mg.loss_c0_kw, mg.loss_c1_kw_per_nm, mg.loss_c2_kw_per_nm2)
        _write_rows(path, MOTOR_LOSS_COLUMNS, list(zip(*cols, strict=True)))
        written.append(path)
    written.append(_write_provenance(out_dir, written))
    return written


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _write_provenance(out_dir: Path, files: Sequence[Path]) -> Path:
    lines = [
        "# Component maps: provenance",
        "",
        "Generated by `python -m workbench.powertrain.maps` (module `workbench/powertrain/maps.py`).",
        "No openly licensed 2-D map of the Prius NHW20 engine or motors exists, so these are physically",
        "based parametric maps calibrated to published anchors. They are synthetic, not measured.",
        "",
        "## Engine (`engine_fuel_map.csv`, `engine_full_load.csv`)",
        "",
        "Toyota 1NZ-FXE, 1.497 L Atkinson cycle. Willans form: fuel power = (T + T_friction(n) +",
        "T_pumping(T, n)) * omega / eta_indicated(n), LHV 42.6 MJ/kg.",
        "",
        f"- friction mep (bar) = {_FMEP_BAR[0]} + {_FMEP_BAR[1]} n/1000 + {_FMEP_BAR[2]} (n/1000)^2"
        " (Heywood form, calibrated)",
        f"- pumping mep {_PUMPING_MEP_BAR} bar at zero load, linear to 0 at full load (assumed)",
        f"- indicated efficiency {_ETA_INDICATED_PEAK} at {_ETA_PEAK_SPEED_RPM:.0f} rpm, relative drop"
        f" {_ETA_SPEED_CURVATURE} per (1000 rpm)^2",
        "- full load: 115 Nm at 4200 rpm and 57 kW at 5000 rpm (paper, section 2.1);"
        f" {_FULL_LOAD_AT_1000_RPM_NM} Nm at 1000 rpm (assumed)",
        "- anchors met: minimum BSFC 225 g/kWh at 2000 rpm, full load (1NZ-FXE literature: about 225 g/kWh",
        "  near 1500-2500 rpm at high load)",
        "- grid: 1000-5000 rpm by 100 rpm, 0-120 Nm by 2.5 Nm; long format, one row per grid point",
        "",
        "## MG1 and MG2 (`mg1_loss_map.csv`, `mg2_loss_map.csv`)",
        "",
        "Loss power in kW = c0 + c1*T + c2*T^2 at each |speed| (linear in speed between rows);",
        "max_torque_nm is the torque envelope for motoring and generating.",
        "",
        "- MG2 (traction): 50 kW, 400 Nm, 6000 rpm (Prius NHW20; ORNL evaluation of the 2004 Prius drive)",
        "- MG1 (generator): 76 Nm to 10000 rpm (Prius NHW20 literature; no power rating published)",
        "- c0: iron (omega^1.5) + windage (omega^2); c2: copper, times max(1, n/n_base) for field weakening",
        "- peak efficiency about 0.95 for both machines",
        f"- MG2 generator arguments: {MG2_GENERATOR_ARGS}",
        f"- MG1 generator arguments: {MG1_GENERATOR_ARGS}",
        "",
        "## Files (sha256)",
        "",
    ]
    lines += [f"- `{p.name}`: `{_sha256(p)}`" for p in files]
    lines += [
        "",
        "User maps: replace any CSV by one with the same columns (same grid rules: speeds strictly",
        "increasing, a complete regular engine grid starting at 0 Nm); `load_powertrain(maps_dir=...)`",
        "reads a folder of them and names the file, row and field of any bad value.",
        "",
    ]
    path = out_dir / PROVENANCE_FILE
    path.write_text("\n".join(lines))
    return path


def _read_columns(path: Path, columns: Sequence[str]) -> dict[str, FloatArray]:
    """Read a numeric CSV with exactly ``columns``; errors name file, row (1-based, header = 1), field."""
    if not path.is_file():
        raise MapError(f"{path}: map file not found (expected columns {', '.join(columns)})")
    with path.open(newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            raise MapError(f"{path}: empty file; expected the header {','.join(columns)}")
        header = [h.strip() for h in header]
        if tuple(header) != tuple(columns):
            raise MapError(f"{path}: header is {','.join(header)!r}; expected {','.join(columns)!r}")
        values: list[list[float]] = [[] for _ in columns]
        for row_no, row in enumerate(reader, start=2):
            if not row or all(not cell.strip() for cell in row):
                continue
            if len(row) != len(columns):
                raise MapError(f"{path}: row {row_no} has {len(row)} fields; expected {len(columns)}")
            for k, (name, cell) in enumerate(zip(columns, row, strict=True)):
                try:
                    x = float(cell)
                except ValueError:
                    raise MapError(f"{path}: row {row_no}, field {name}: {cell!r} is not a number") from None
                if not math.isfinite(x):
                    raise MapError(f"{path}: row {row_no}, field {name}: {cell!r} is not finite")
                values[k].append(x)
    if not values[0]:
        raise MapError(f"{path}: no data rows")
    return {name: np.asarray(v, dtype=np.float64) for name, v in zip(columns, values, strict=True)}


def _require(ok: npt.NDArray[np.bool_], path: Path, field: str, values: FloatArray, rule: str) -> None:
    """Raise naming the first row (1-based, header = row 1) whose ``field`` breaks ``rule``."""
    if not bool(np.all(ok)):
        bad = int(np.argmin(ok))
        raise MapError(f"{path}: row {bad + 2}, field {field}: {float(values[bad])!r} breaks: {rule}")


def _strictly_increasing(path: Path, field: str, x: FloatArray) -> None:
    if x.size < 2:
        raise MapError(f"{path}: field {field} needs at least 2 distinct values, got {x.size}")
    ok = np.concatenate([[True], np.diff(x) > 0])
    _require(ok, path, field, x, "values must be strictly increasing")


MAX_GAP_FRACTION = 0.125  # no step of a map axis may exceed this share of the axis' span


def _no_gaps(path: Path, field: str, axis: FloatArray) -> None:
    """An axis whose steps are at most :data:`MAX_GAP_FRACTION` of its span (interpolation over a wider gap
    would invent the map between its ends)."""
    steps = np.diff(axis)
    limit = MAX_GAP_FRACTION * float(axis[-1] - axis[0])
    if steps.size and float(np.max(steps)) > limit:
        k = int(np.argmax(steps))
        raise MapError(
            f"{path}: field {field}: a gap from {float(axis[k])!r} to {float(axis[k + 1])!r};"
            f" steps must be at most {MAX_GAP_FRACTION:g} of the axis span ({limit:g})"
        )


def read_engine_map(maps_dir: Path) -> EngineMap:
    """Read and check ``engine_fuel_map.csv`` (long format, regular grid) and ``engine_full_load.csv``."""
    path = maps_dir / ENGINE_FUEL_MAP_FILE
    cols = _read_columns(path, ENGINE_FUEL_MAP_COLUMNS)
    speed_col, torque_col, fuel_col = (cols[c] for c in ENGINE_FUEL_MAP_COLUMNS)
    _require(speed_col > 0, path, "speed_rpm", speed_col, "speed must be > 0 rpm")
    _require(torque_col >= 0, path, "torque_nm", torque_col, "torque must be >= 0 Nm")
    _require(fuel_col >= 0, path, "fuel_rate_g_per_s", fuel_col, "fuel rate must be >= 0 g/s")
    speeds = np.unique(speed_col)
    torques = np.unique(torque_col)
    if speeds.size < 2 or torques.size < 2:
        raise MapError(f"{path}: need at least 2 speeds and 2 torques, got {speeds.size} x {torques.size}")
    if torques[0] != 0.0:
        raise MapError(f"{path}: field torque_nm: the grid must start at 0 Nm, lowest is {torques[0]!r}")
    _no_gaps(path, "speed_rpm", speeds)
    _no_gaps(path, "torque_nm", torques)
    expected = speeds.size * torques.size
    if speed_col.size != expected:
        raise MapError(
            f"{path}: {speed_col.size} rows but the grid has {speeds.size} speeds x {torques.size} torques"
            f" = {expected}; give one row per (speed, torque) grid point"
        )
    order = np.lexsort((torque_col, speed_col))
    s_sorted, t_sorted = speed_col[order], torque_col[order]
    grid_s = np.repeat(speeds, torques.size)
    grid_t = np.tile(torques, speeds.size)
    mismatch = (s_sorted != grid_s) | (t_sorted != grid_t)
    if bool(np.any(mismatch)):
        k = int(np.argmax(mismatch))
        raise MapError(
            f"{path}: the grid is not complete: point speed_rpm={grid_s[k]!r}, torque_nm={grid_t[k]!r}"
            " is missing or duplicated"
        )
    fuel = fuel_col[order].reshape(speeds.size, torques.size)
    rising = np.diff(fuel, axis=1) >= 0
    if not bool(np.all(rising)):
        i, j = np.argwhere(~rising)[0]
        raise MapError(
            f"{path}: field fuel_rate_g_per_s: at speed_rpm={speeds[i]!r} the fuel rate falls from"
            f" {fuel[i, j]!r} to {fuel[i, j + 1]!r} g/s between {torques[j]!r} and {torques[j + 1]!r} Nm;"
            " it must not decrease with torque"
        )
    fl_path = maps_dir / ENGINE_FULL_LOAD_FILE
    fl = _read_columns(fl_path, ENGINE_FULL_LOAD_COLUMNS)
    _strictly_increasing(fl_path, "speed_rpm", fl["speed_rpm"])
    _no_gaps(fl_path, "speed_rpm", fl["speed_rpm"])
    _require(fl["max_torque_nm"] > 0, fl_path, "max_torque_nm", fl["max_torque_nm"], "torque must be > 0 Nm")
    _require(
        fl["max_torque_nm"] <= torques[-1],
        fl_path,
        "max_torque_nm",
        fl["max_torque_nm"],
        f"full-load torque must lie within the fuel map's torque grid (<= {torques[-1]!r} Nm)",
    )
    if fl["speed_rpm"][0] < speeds[0] or fl["speed_rpm"][-1] > speeds[-1]:
        raise MapError(
            f"{fl_path}: field speed_rpm: the full-load speeds {fl['speed_rpm'][0]!r}-{fl['speed_rpm'][-1]!r}"
            f" must lie within the fuel map's speeds {speeds[0]!r}-{speeds[-1]!r}"
        )
    return EngineMap(speeds, torques, fuel, fl["speed_rpm"], fl["max_torque_nm"], str(path))


def read_motor_map(path: Path, name: str) -> MotorMap:
    """Read and check an MG loss map CSV (columns :data:`MOTOR_LOSS_COLUMNS`)."""
    cols = _read_columns(path, MOTOR_LOSS_COLUMNS)
    speed = cols["speed_rpm"]
    _strictly_increasing(path, "speed_rpm", speed)
    _no_gaps(path, "speed_rpm", speed)
    if speed[0] != 0.0:
        raise MapError(f"{path}: row 2, field speed_rpm: {speed[0]!r}; the table must start at 0 rpm")
    _require(cols["max_torque_nm"] > 0, path, "max_torque_nm", cols["max_torque_nm"], "torque must be > 0 Nm")
    _require(cols["loss_c0_kw"] >= 0, path, "loss_c0_kw", cols["loss_c0_kw"], "spin loss must be >= 0 kW")
    _require(
        cols["loss_c2_kw_per_nm2"] > 0,
        path,
        "loss_c2_kw_per_nm2",
        cols["loss_c2_kw_per_nm2"],
        "the copper-loss coefficient must be > 0 (losses grow with torque squared)",
    )
    return MotorMap(
        name,
        speed,
        cols["max_torque_nm"],
        cols["loss_c0_kw"],
        cols["loss_c1_kw_per_nm"],
        cols["loss_c2_kw_per_nm2"],
        str(path),
    )


# --------------------------------------------------------------------------------------------------
# Scaling a reference map to another machine
# --------------------------------------------------------------------------------------------------


def scale_engine_map(engine: EngineMap, torque_scale: float) -> EngineMap:
    """The engine map of a machine ``torque_scale`` times as large at the same speeds.

    Torque axis and full-load torque times ``k``; the fuel rate ``k * fuel_ref(n, T / k)``, so the scaled
    engine burns the same BSFC at the same relative load and speed (a displacement scaling: peak power
    times ``k`` over an equal speed range). ``k = 1`` returns the map unchanged.
    """
    if torque_scale == 1.0:
        return engine
    k = float(torque_scale)
    return EngineMap(
        engine.speed_rpm,
        engine.torque_nm * k,
        engine.fuel_rate_g_per_s * k,
        engine.full_load_speed_rpm,
        engine.full_load_torque_nm * k,
        f"{engine.source} (torque x {k!r})",
    )


def scale_motor_map(mg: MotorMap, torque_scale: float) -> MotorMap:
    """An MG map ``torque_scale`` times as strong at equal speeds, equally efficient at equal relative load.

    Envelope times ``k``; loss ``k * loss_ref(T / k)``: ``c0 * k``, ``c1`` unchanged, ``c2 / k``.
    ``k = 1`` returns the map unchanged.
    """
    if torque_scale == 1.0:
        return mg
    k = float(torque_scale)
    return MotorMap(
        mg.name,
        mg.speed_rpm,
        mg.max_torque_nm * k,
        mg.loss_c0_kw * k,
        mg.loss_c1_kw_per_nm,
        mg.loss_c2_kw_per_nm2 / k,
        f"{mg.source} (torque x {k!r})",
    )


# --------------------------------------------------------------------------------------------------
# Optimal operating line
# --------------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True, eq=False)
class OperatingLine:
    """The engine's optimal operating line as 1-D tables over torque (torque strictly increasing).

    ``torque_nm[0] == 0`` is the engine running unloaded at the lowest speed (idle fuel); torque 0 as an
    *action* means engine off and is handled by the model, not by this table.
    """

    torque_nm: FloatArray
    speed_rad_per_s: FloatArray  # non-decreasing
    fuel_rate_g_per_s: FloatArray
    power_kw: FloatArray  # strictly increasing


def bilinear(
    x_grid: FloatArray, y_grid: FloatArray, z: FloatArray, x: npt.ArrayLike, y: npt.ArrayLike
) -> FloatArray:
    """Bilinear interpolation of ``z[i, j]`` on the regular grid (x_grid[i], y_grid[j]), clamped at edges."""
    xa = np.clip(np.asarray(x, dtype=np.float64), x_grid[0], x_grid[-1])
    ya = np.clip(np.asarray(y, dtype=np.float64), y_grid[0], y_grid[-1])
    i = np.clip(np.searchsorted(x_grid, xa, side="right") - 1, 0, x_grid.size - 2)
    j = np.clip(np.searchsorted(y_grid, ya, side="right") - 1, 0, y_grid.size - 2)
    fx = (xa - x_grid[i]) / (x_grid[i + 1] - x_grid[i])
    fy = (ya - y_grid[j]) / (y_grid[j + 1] - y_grid[j])
    z00, z01, z10, z11 = z[i, j], z[i, j + 1], z[i + 1, j], z[i + 1, j + 1]
    return np.asarray((1 - fx) * ((1 - fy) * z00 + fy * z01) + fx * ((1 - fy) * z10 + fy * z11))


def derive_operating_line(
    engine: EngineMap,
    speed_min_rpm: float,
    speed_max_rpm: float,
    *,
    speed_step_rpm: float = 5.0,
    power_step_kw: float = 0.05,
    torque_step_nm: float = 0.05,
) -> OperatingLine:
    """Minimum-fuel (speed, torque) for each engine power, made monotone so that torque gives speed.

    For each power on a grid, the fuel rate is minimised over engine speed (a fine grid plus the exact
    full-load speed for that power) subject to the full-load curve. The resulting line is then replaced
    by its running maximum in torque and speed (the monotone envelope), which cuts it at the power of
    peak torque; this makes speed a single-valued non-decreasing function of torque, as the paper's
    torque-only action requires. Finally the line is resampled on a uniform torque grid and the fuel rate
    is read from the map at each point, so the OOL fuel is a 1-D table over torque.
    """
    lo = max(speed_min_rpm, float(engine.speed_rpm[0]), float(engine.full_load_speed_rpm[0]))
    hi = min(speed_max_rpm, float(engine.speed_rpm[-1]), float(engine.full_load_speed_rpm[-1]))
    if not hi > lo:
        raise MapError(
            f"{engine.source}: the engine speed range {speed_min_rpm}-{speed_max_rpm} rpm does not overlap"
            f" the map's {engine.speed_rpm[0]}-{engine.speed_rpm[-1]} rpm"
        )
    speeds = np.unique(np.concatenate([np.arange(lo, hi, speed_step_rpm), [hi]]))
    tmax = np.interp(speeds, engine.full_load_speed_rpm, engine.full_load_torque_nm)
    omega = speeds * RPM_TO_RAD_PER_S
    p_wot_kw = tmax * omega * 1e-3
    p_top = float(np.max(p_wot_kw))
    # The full-load curve's own vertices are on the grid, so that e.g. peak torque is hit exactly.
    fl_in = (engine.full_load_speed_rpm >= lo) & (engine.full_load_speed_rpm <= hi)
    p_nodes = (engine.full_load_torque_nm * engine.full_load_speed_rpm * RPM_TO_RAD_PER_S * 1e-3)[fl_in]
    powers = np.unique(np.concatenate([np.arange(0.0, p_top, power_step_kw), p_nodes, [p_top]]))
    # Exact full-load speed for each power (on the rising part of the full-load power curve).
    rising = np.concatenate([[True], np.diff(p_wot_kw) > 0])
    last_rising = int(np.argmin(rising)) - 1 if not bool(np.all(rising)) else speeds.size - 1
    n_wot = np.interp(powers, p_wot_kw[: last_rising + 1], speeds[: last_rising + 1])
    cand_n = np.concatenate([np.broadcast_to(speeds, (powers.size, speeds.size)), n_wot[:, None]], axis=1)
    cand_omega = cand_n * RPM_TO_RAD_PER_S
    cand_t = powers[:, None] * 1e3 / cand_omega
    cand_tmax = np.interp(cand_n, engine.full_load_speed_rpm, engine.full_load_torque_nm)
    fuel = bilinear(engine.speed_rpm, engine.torque_nm, engine.fuel_rate_g_per_s, cand_n, cand_t)
    fuel = np.where(cand_t <= cand_tmax * (1 + 1e-12), fuel, np.inf)
    best = np.argmin(fuel, axis=1)
    rows = np.arange(powers.size)
    t_opt = cand_t[rows, best]
    n_opt = cand_n[rows, best]
    t_env = np.maximum.accumulate(t_opt)
    n_env = np.maximum.accumulate(n_opt)
    t_unique, first = np.unique(t_env, return_index=True)
    n_unique = n_env[first]
    t_top = float(t_unique[-1])
    torque = np.unique(np.concatenate([np.arange(0.0, t_top, torque_step_nm), [t_top]]))
    speed_rpm = np.interp(torque, t_unique, n_unique)
    fuel_line = bilinear(engine.speed_rpm, engine.torque_nm, engine.fuel_rate_g_per_s, speed_rpm, torque)
    speed_rad = speed_rpm * RPM_TO_RAD_PER_S
    power = torque * speed_rad * 1e-3
    return OperatingLine(torque, speed_rad, fuel_line, power)


def main(argv: Sequence[str] | None = None) -> None:
    """Regenerate the map CSVs and the provenance file (default: ``data/maps``)."""
    from workbench.paths import maps_dir

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--out", type=Path, default=maps_dir(), help="output folder (default data/maps)")
    args = parser.parse_args(argv)
    for path in write_maps(args.out):
        print(path)


if __name__ == "__main__":
    main()
