"""Frozen parameter dataclasses of the power-split HEV and the pure builder of its :class:`Powertrain`.

The values come from a vehicle file (``data/vehicles/<name>.toml``, read and validated by
:mod:`workbench.data.vehicles`); this module only turns parameters and maps into the model's tables.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from workbench.powertrain.maps import (
    RPM_TO_RAD_PER_S,
    EngineMap,
    FloatArray,
    MotorMap,
    OperatingLine,
    derive_operating_line,
)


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
class PowertrainParams:
    """The scalar parameters of one vehicle (its maps are loaded separately)."""

    name: str
    vehicle: VehicleParams
    gear: GearParams
    engine: EngineParams
    mg1: MotorParams
    mg2: MotorParams
    battery: BatteryParams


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

    params: PowertrainParams
    engine_map: EngineMap
    mg1_map: MotorMap
    mg2_map: MotorMap
    ool: OperatingLine
    mg1: MotorTables
    mg2: MotorTables
    engine_max_torque_nm: float  # min(action bound, top of the OOL)
    maps_dir: str  # where the maps were read (for messages)

    @property
    def name(self) -> str:
        return self.params.name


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


def build_powertrain(
    params: PowertrainParams, engine_map: EngineMap, mg1_map: MotorMap, mg2_map: MotorMap, maps_dir: str
) -> Powertrain:
    """The :class:`Powertrain` of ``params`` on these maps: derives the engine's optimal operating line
    from the fuel map (so every map gets its own OOL) and the MG lookup tables. Raises ``ValueError``
    when the engine's usable torque range is empty."""
    ool = derive_operating_line(engine_map, params.engine.speed_min_rpm, params.engine.speed_max_rpm)
    engine_max = min(params.engine.action_max_torque_nm, float(ool.torque_nm[-1]))
    if not math.isfinite(engine_max) or engine_max <= 0:
        raise ValueError(f"vehicle {params.name!r}: the engine's usable torque range is empty")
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
        maps_dir=maps_dir,
    )
