"""Frozen parameter dataclasses of the power-split HEV and the two presets, ``paper`` and ``prius-nhw20``.

Every value names its source: ``paper`` = Table 1 / section 2.1 of Chen et al. as printed; ``NHW20`` =
Prius second generation (2004-2009) literature; ``assumed`` = engineering choice where no source gives
one. Where the paper contradicts itself (V_oc = 150 V in Table 1 and eq. (5) vs "nominal voltage of
200 V" in the text), the ``paper`` preset follows Table 1 and eq. (5): V_oc = 150 V.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path

import numpy as np

from workbench.powertrain.maps import (
    MG1_LOSS_FILE,
    MG2_LOSS_FILE,
    RPM_TO_RAD_PER_S,
    EngineMap,
    FloatArray,
    MotorMap,
    OperatingLine,
    derive_operating_line,
    read_engine_map,
    read_motor_map,
)

PRESETS = ("paper", "prius-nhw20")


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Road-load and driveline parameters, eqs. (1)-(2)."""

    mass_kg: float
    gravity_m_per_s2: float
    rolling_coeff: float
    air_density_kg_per_m3: float
    frontal_area_m2: float
    drag_coeff: float
    wheel_radius_m: float
    final_drive_ratio: float  # ring gear (MG2) speed / wheel speed; the final drive is taken as lossless


@dataclasses.dataclass(frozen=True)
class GearParams:
    """The planetary gear: engine on the carrier, MG1 on the sun, MG2 and the final drive on the ring."""

    sun_teeth: int
    ring_teeth: int

    @property
    def sun_share(self) -> float:
        """k_s = Z_s / (Z_s + Z_r): carrier torque share on the sun; Willis: k_s w_s + k_r w_r = w_c."""
        return self.sun_teeth / (self.sun_teeth + self.ring_teeth)

    @property
    def ring_share(self) -> float:
        """k_r = Z_r / (Z_s + Z_r): carrier torque share on the ring."""
        return self.ring_teeth / (self.sun_teeth + self.ring_teeth)


@dataclasses.dataclass(frozen=True)
class EngineParams:
    """Engine speed range and the action's torque range, eqs. (8) and (10)."""

    speed_min_rpm: float
    speed_max_rpm: float
    action_max_torque_nm: float  # the action's upper bound, eq. (8)


@dataclasses.dataclass(frozen=True)
class MotorParams:
    """MG speed limit; the torque envelope and losses are in the MG's :class:`MotorMap`."""

    max_speed_rpm: float


@dataclasses.dataclass(frozen=True)
class BatteryParams:
    """Internal-resistance battery, eqs. (3)-(5), with current, power and SOC limits, eq. (9)."""

    open_circuit_voltage_v: float
    capacity_ah: float
    internal_resistance_ohm: float
    current_min_a: float  # most negative (charging) current
    current_max_a: float  # most positive (discharging) current
    power_min_kw: float  # most negative (charging) terminal power
    power_max_kw: float  # most positive (discharging) terminal power
    soc_min: float
    soc_max: float

    @property
    def capacity_as(self) -> float:
        """Q_cap in ampere-seconds."""
        return self.capacity_ah * 3600.0


@dataclasses.dataclass(frozen=True)
class PresetParams:
    """The scalar parameters of one preset (maps are loaded separately)."""

    name: str
    vehicle: VehicleParams
    gear: GearParams
    engine: EngineParams
    mg1: MotorParams
    mg2: MotorParams
    battery: BatteryParams


_PRIUS_GEAR = GearParams(sun_teeth=30, ring_teeth=78)  # NHW20 power-split device (Toyota THS II)

PAPER = PresetParams(
    name="paper",
    vehicle=VehicleParams(
        mass_kg=1325.0,  # paper Table 1
        gravity_m_per_s2=9.8,  # paper Table 1
        rolling_coeff=0.012,  # paper Table 1
        air_density_kg_per_m3=1.225,  # paper Table 1
        frontal_area_m2=2.16,  # paper Table 1
        drag_coeff=0.26,  # paper Table 1
        wheel_radius_m=0.287,  # NHW20 (185/65 R15 dynamic radius); the paper gives none
        final_drive_ratio=3.93,  # Prius literature value; the paper gives none
    ),
    gear=_PRIUS_GEAR,
    engine=EngineParams(
        speed_min_rpm=1000.0,  # paper section 2.1: speed range [1000, 4500] rpm
        speed_max_rpm=4500.0,  # paper section 2.1 (its 57 kW at 5000 rpm lies outside this range)
        action_max_torque_nm=115.0,  # paper eq. (8); peak torque 115 Nm at 4200 rpm
    ),
    mg1=MotorParams(max_speed_rpm=10000.0),  # NHW20 MG1 about 10000 rpm; the paper gives none
    mg2=MotorParams(max_speed_rpm=6000.0),  # NHW20 MG2 6000 rpm; the paper gives none
    battery=BatteryParams(
        open_circuit_voltage_v=150.0,  # paper Table 1 and eq. (5), not the text's "200 V"
        capacity_ah=8.1,  # paper section 2.1
        internal_resistance_ohm=0.25,  # paper section 2.1
        current_min_a=-200.0,  # assumed: order of the NHW20 pack's peak current; the paper gives none
        current_max_a=200.0,  # assumed (at 150 V this allows 20 kW, below the 21 kW power limit)
        power_min_kw=-21.0,  # NHW20 pack rating 21 kW (Toyota), applied to charging as well
        power_max_kw=21.0,  # NHW20 pack rating 21 kW (Toyota)
        soc_min=0.0,  # paper section 2.1: "the range of SOC is [0, 1]"
        soc_max=1.0,  # paper section 2.1
    ),
)

PRIUS_NHW20 = PresetParams(
    name="prius-nhw20",
    vehicle=VehicleParams(
        mass_kg=1447.0,  # NHW20 curb mass 1311 kg (2890 lb) + 136 kg (300 lb) EPA test load
        gravity_m_per_s2=9.81,  # standard gravity
        rolling_coeff=0.009,  # low-rolling-resistance tyres, typical for the NHW20 (assumed)
        air_density_kg_per_m3=1.2,  # air at 20 degC, sea level
        frontal_area_m2=2.16,  # NHW20 literature (same as the paper)
        drag_coeff=0.26,  # NHW20 (Toyota: Cd 0.26)
        wheel_radius_m=0.287,  # NHW20, 185/65 R15
        final_drive_ratio=4.113,  # NHW20 final drive 4.113 (THS II); the NHW11 had 3.93
    ),
    gear=_PRIUS_GEAR,
    engine=EngineParams(
        speed_min_rpm=1000.0,  # 1NZ-FXE lowest loaded speed on the OOL (assumed, as paper)
        speed_max_rpm=5000.0,  # 1NZ-FXE in the NHW20: 57 kW at 5000 rpm, its speed limit
        action_max_torque_nm=115.0,  # 1NZ-FXE peak torque, 115 Nm at 4200 rpm
    ),
    mg1=MotorParams(max_speed_rpm=10000.0),  # NHW20 MG1 10000 rpm
    mg2=MotorParams(max_speed_rpm=6000.0),  # NHW20 MG2 6000 rpm
    battery=BatteryParams(
        open_circuit_voltage_v=201.6,  # NHW20 pack: 28 modules x 7.2 V NiMH
        capacity_ah=6.5,  # NHW20 pack: Panasonic 6.5 Ah modules
        internal_resistance_ohm=0.25,  # assumed as the paper (no openly documented NHW20 pack value)
        current_min_a=-200.0,  # assumed
        current_max_a=200.0,  # assumed; power binds first (21 kW at about 113 A)
        power_min_kw=-21.0,  # NHW20 pack rating 21 kW, applied to charging as well (assumed)
        power_max_kw=21.0,  # NHW20 pack rating 21 kW (Toyota)
        soc_min=0.4,  # THS II charge-sustaining window about 40-80 % (literature)
        soc_max=0.8,
    ),
)

_PRESETS = {PAPER.name: PAPER, PRIUS_NHW20.name: PRIUS_NHW20}


@dataclasses.dataclass(frozen=True, eq=False)
class MotorTables:
    """An MG's map in model units (speed in rad/s) for fast lookup."""

    speed_rad_per_s: FloatArray
    max_torque_nm: FloatArray
    loss_c0_kw: FloatArray
    loss_c1_kw_per_nm: FloatArray
    loss_c2_kw_per_nm2: FloatArray
    max_speed_rad_per_s: float
    min_envelope_torque_nm: float  # min of the envelope over speed, used for the MG1 torque bound


@dataclasses.dataclass(frozen=True, eq=False)
class Powertrain:
    """Everything the model needs: scalar parameters, maps and the tables derived from them."""

    params: PresetParams
    engine_map: EngineMap
    mg1_map: MotorMap
    mg2_map: MotorMap
    ool: OperatingLine
    mg1: MotorTables
    mg2: MotorTables
    engine_max_torque_nm: float  # min(action bound, top of the OOL)
    maps_dir: str

    @property
    def name(self) -> str:
        return self.params.name


def preset(name: str) -> PresetParams:
    """The scalar parameters of preset ``name`` (``paper`` or ``prius-nhw20``)."""
    try:
        return _PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown powertrain preset {name!r}; choose one of {', '.join(PRESETS)}") from None


def _motor_tables(mg: MotorMap, params: MotorParams) -> MotorTables:
    speed = mg.speed_rpm * RPM_TO_RAD_PER_S
    max_speed = params.max_speed_rpm * RPM_TO_RAD_PER_S
    in_range = mg.speed_rpm <= params.max_speed_rpm
    return MotorTables(
        speed_rad_per_s=speed,
        max_torque_nm=mg.max_torque_nm,
        loss_c0_kw=mg.loss_c0_kw,
        loss_c1_kw_per_nm=mg.loss_c1_kw_per_nm,
        loss_c2_kw_per_nm2=mg.loss_c2_kw_per_nm2,
        max_speed_rad_per_s=max_speed,
        min_envelope_torque_nm=float(np.min(mg.max_torque_nm[in_range])),
    )


def _check_params(p: PresetParams) -> None:
    b = p.battery
    if not 0.0 <= b.soc_min < b.soc_max <= 1.0:
        raise ValueError(f"preset {p.name!r}: need 0 <= soc_min < soc_max <= 1, got {b.soc_min}, {b.soc_max}")
    i_peak = b.open_circuit_voltage_v / (2.0 * b.internal_resistance_ohm)
    if not (b.current_min_a < 0.0 < b.current_max_a < i_peak):
        raise ValueError(
            f"preset {p.name!r}: need current_min_a < 0 < current_max_a < V_oc / (2 r0) = {i_peak:.1f} A"
            f" (beyond it eq. (5) has no real solution), got {b.current_min_a}, {b.current_max_a}"
        )
    if not (b.power_min_kw < 0.0 < b.power_max_kw):
        raise ValueError(f"preset {p.name!r}: need power_min_kw < 0 < power_max_kw")


def load_powertrain(preset_name: str = "paper", maps_dir: str | Path | None = None) -> Powertrain:
    """Build the :class:`Powertrain` of a preset from the map CSVs in ``maps_dir`` (default ``data/maps``).

    The engine's optimal operating line is derived here from the fuel map, so a user-supplied map gets
    its own OOL. Raises :class:`~workbench.powertrain.maps.MapError` naming the file and value of any
    bad map entry and ``ValueError`` for an unknown preset. Results are cached per (preset, folder,
    file modification times), so building many envs reads the maps once.
    """
    from workbench.paths import maps_dir as default_maps_dir

    params = preset(preset_name)
    _check_params(params)
    folder = (Path(maps_dir) if maps_dir is not None else default_maps_dir()).resolve()
    stamps = tuple((p.name, p.stat().st_mtime_ns) for p in sorted(folder.glob("*.csv")) if p.is_file())
    return _load_cached(preset_name, str(folder), stamps)


@functools.lru_cache(maxsize=8)
def _load_cached(preset_name: str, folder_name: str, _stamps: tuple[tuple[str, int], ...]) -> Powertrain:
    params = preset(preset_name)
    folder = Path(folder_name)
    engine_map = read_engine_map(folder)
    mg1_map = read_motor_map(folder / MG1_LOSS_FILE, "mg1")
    mg2_map = read_motor_map(folder / MG2_LOSS_FILE, "mg2")
    ool = derive_operating_line(engine_map, params.engine.speed_min_rpm, params.engine.speed_max_rpm)
    engine_max = min(params.engine.action_max_torque_nm, float(ool.torque_nm[-1]))
    if not math.isfinite(engine_max) or engine_max <= 0:
        raise ValueError(f"preset {preset_name!r}: the engine's usable torque range is empty")
    for table in (ool.torque_nm, ool.speed_rad_per_s, ool.fuel_rate_g_per_s, ool.power_kw):
        table.setflags(write=False)
    return Powertrain(
        params=params,
        engine_map=engine_map,
        mg1_map=mg1_map,
        mg2_map=mg2_map,
        ool=ool,
        mg1=_motor_tables(mg1_map, params.mg1),
        mg2=_motor_tables(mg2_map, params.mg2),
        engine_max_torque_nm=engine_max,
        maps_dir=str(folder),
    )
