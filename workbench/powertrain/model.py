"""The backward-facing power-split model: pure array functions shared by the env and the baselines.

The state-dependent part (steps 2-4 below) is computed state by state by the compiled scalar code of
:mod:`workbench.powertrain.kernel`; these functions broadcast their inputs, call it and reshape.

Time step 1 s. Everything broadcasts elementwise over any shape (one step of a batch of envs, a DP grid
``(n_soc, n_torque)`` at one time step, or ``(n_steps, n_soc, n_torque)``). Only +, -, *, /, sqrt,
min/max/where and linear interpolation are used, so a value does not depend on the shape it was computed
in (the batched env is bit-identical to single envs).

The chain of one step, in order:

1. :func:`cycle_demand` (cycle only, precomputed once per cycle): road load at the step's mean speed
   ``v + a/2`` (eqs. (1)-(2); with ``a[k] = v[k+1] - v[k]`` the inertial energy equals the kinetic-
   energy change exactly), wheel and ring (MG2) speed and torque, MG2 envelope and loss coefficients at
   that speed, MG1 speed with the engine stopped, and the engine-torque band that keeps MG1 within its
   speed limit given the OOL (Willis, see below).
2. :func:`feasible_engine_torque` (needs SOC): battery power bounds from the current, power and SOC
   limits (eq. (9) via eq. (5)); the regenerative-braking split; the interval ``[lo, hi]`` of feasible
   engine-on torque and whether engine-off is feasible, with the binding constraint of each bound.
3. :func:`project_engine_torque`: the projection rule (below).
4. :func:`step`: applies the projected torque and returns every power, torque, speed and ``soc_next``.

Conventions: torques in Nm, speeds in rad/s (``*_rpm`` only in outputs named so), powers in kW,
motoring positive. Battery power is terminal power, positive when discharging. Planetary gear (Willis):
``k_s w_mg1 + k_r w_ring = w_engine`` with ``k_s = Z_s/(Z_s+Z_r)``, ``k_r = Z_r/(Z_s+Z_r)``; in steady
state the engine torque splits as ``-k_s T_e`` on MG1 (its reaction torque) and ``k_r T_e`` on the
ring; gear and final drive are lossless, inertias are neglected.

Engine speed rule: the engine runs on its optimal operating line (OOL, see
:func:`workbench.powertrain.maps.derive_operating_line`), so its torque gives its speed. Torque 0 means
engine off (no fuel, speed 0), unless the projection had to keep the engine running at zero torque
(``engine_on`` tells; it then burns idle fuel at the OOL's lowest speed).

Braking: with the engine off, MG2 regenerates as much of the braking torque as its envelope, its
loss-optimal torque (beyond which more torque would recover less) and the battery's charge limit
allow; the friction brakes take the rest. That friction share is kept when the engine is on, so the
engine's ring torque must be absorbed by MG2 and the battery.

Projection rule: the feasible set is ``{0 (engine off)}`` (if engine-off is feasible) united with
``[lo, hi]`` (if not empty). A request is moved to the nearest point of that set (ties go to the
engine-on interval); the applied torque always lies in it. If the set is empty (the demand exceeds what
the powertrain can deliver or absorb) the engine runs at the highest torque its mechanical limits allow,
MG2 and the battery go to their limits, and the remainder of the wheel demand is reported as
``unmet_power_kw`` (traction the vehicle could not deliver) or extra friction braking, with binding
code ``INFEASIBLE``. Battery-limited bounds are solved by the secant method in engine power; at the
bound the battery power is within :data:`BATTERY_TOLERANCE_KW` of its limit (typically 1e-12 kW).
A SOC that ends within 1e-12 of a bound is set onto it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypeVar, cast

import numpy as np
import numpy.typing as npt

from workbench.powertrain import kernel as kn
from workbench.powertrain.kernel import (  # noqa: F401 (the constants of the model API, re-exported)
    BATTERY_CURRENT,
    BATTERY_POWER,
    BATTERY_TOLERANCE_KW,
    CONSTRAINT_NAMES,
    DT_S,
    ENGINE_ON_INFEASIBLE,
    ENGINE_TORQUE,
    INFEASIBLE,
    MG1_SPEED,
    MG1_TORQUE,
    MG2_SPEED,
    MG2_TORQUE,
    NONE,
    RAD_PER_S_TO_RPM,
    SOC_BOUND,
    kernel_tables,
)
from workbench.powertrain.maps import FloatArray
from workbench.powertrain.params import MotorTables, Powertrain

try:  # numpy's compiled interp: np.interp for real fp minus its Python-level checks (same values)
    from numpy._core.multiarray import interp as _compiled_interp
except ImportError:  # pragma: no cover - other numpy layouts
    _compiled_interp = np.interp
_interp = cast(Callable[[npt.ArrayLike, npt.ArrayLike, npt.ArrayLike], FloatArray], _compiled_interp)

BoolArray = npt.NDArray[np.bool_]
_S = TypeVar("_S", bound=np.generic)
IntArray = npt.NDArray[np.int8]

# The step, the tolerances and the binding-constraint codes (and names) are defined in the kernel.


class Demand(NamedTuple):
    """Everything of a step that depends on the cycle only (precompute once per cycle)."""

    speed_m_per_s: FloatArray  # the step's mean speed v + a/2 (>= 0)
    accel_m_per_s2: FloatArray
    wheel_force_n: FloatArray  # eqs. (1)-(2) as a force; 0 at standstill
    wheel_torque_nm: FloatArray
    wheel_speed_rad_per_s: FloatArray
    wheel_power_kw: FloatArray  # P_req of eq. (1)
    ring_speed_rad_per_s: FloatArray  # = MG2 speed
    ring_torque_nm: FloatArray  # wheel torque referred to the ring
    mg2_max_torque_nm: FloatArray  # MG2 envelope at the ring speed
    mg2_loss_c0_kw: FloatArray
    mg2_loss_c1_kw_per_nm: FloatArray
    mg2_loss_c2_kw_per_nm2: FloatArray
    mg2_overspeed: BoolArray
    mg1_off_speed_rad_per_s: FloatArray  # MG1 speed with the engine stopped
    mg1_off_loss_kw: FloatArray  # MG1 spin loss at zero torque with the engine stopped
    mg1_off_overspeed: BoolArray
    torque_lo_mg1_speed_nm: FloatArray  # engine-on torque band from the MG1 speed limit along the OOL
    torque_hi_mg1_speed_nm: FloatArray

    def take(self, index: int | slice | npt.NDArray[np.intp]) -> Demand:
        """The demand of some steps, e.g. ``demand.take(k)`` for step ``k`` (fields indexed alike)."""
        return Demand._make(np.asarray(field[index]) for field in self)

    def reshape(self, *shape: int) -> Demand:
        """All fields reshaped, e.g. ``demand.reshape(-1, 1, 1)`` to broadcast over a DP grid."""
        return Demand._make(np.reshape(field, shape) for field in self)


class Feasible(NamedTuple):
    """The feasible engine torque for given demand and SOC (see the module docstring)."""

    engine_on_lo_nm: FloatArray
    engine_on_hi_nm: FloatArray
    engine_on_ok: BoolArray  # lo <= hi and the powertrain is not overspeeding
    engine_off_ok: BoolArray
    lo_code: IntArray  # constraint setting lo (NONE when lo = 0)
    hi_code: IntArray  # constraint setting hi (ENGINE_TORQUE when hi = engine max)
    off_code: IntArray  # why engine-off is infeasible (NONE when feasible)
    relaxed_torque_nm: FloatArray  # engine torque used when nothing is feasible
    friction_ring_torque_nm: FloatArray  # friction brake torque at the ring (<= 0), from the regen split
    ring_torque_net_nm: FloatArray  # ring torque the engine and MG2 must deliver: demand - friction
    battery_power_lo_kw: FloatArray
    battery_power_hi_kw: FloatArray
    battery_lo_code: IntArray
    battery_hi_code: IntArray

    def take(self, index: int | slice | npt.NDArray[np.intp]) -> Feasible:
        """The entries of some steps, e.g. ``nominal.take(k)`` (fields indexed alike)."""
        return Feasible._make(np.asarray(field[index]) for field in self)

    def reshape(self, *shape: int) -> Feasible:
        """All fields reshaped, e.g. ``cache.reshape(-1, 1, 1)`` alongside ``demand.reshape(-1, 1, 1)``."""
        return Feasible._make(np.reshape(field, shape) for field in self)


class StepResult(NamedTuple):
    """Outcome of one step (all arrays broadcast to a common shape)."""

    engine_torque_requested_nm: FloatArray
    engine_torque_nm: FloatArray  # applied (projected)
    engine_on: BoolArray
    engine_speed_rad_per_s: FloatArray
    engine_speed_rpm: FloatArray
    engine_power_kw: FloatArray  # mechanical
    engine_loss_kw: FloatArray  # fuel chemical power minus mechanical power
    fuel_rate_g_per_s: FloatArray
    fuel_power_kw: FloatArray  # chemical, at LHV
    mg1_torque_nm: FloatArray
    mg1_speed_rad_per_s: FloatArray
    mg1_speed_rpm: FloatArray
    mg1_power_kw: FloatArray  # electrical (positive motoring)
    mg1_loss_kw: FloatArray
    mg2_torque_nm: FloatArray
    mg2_speed_rad_per_s: FloatArray
    mg2_speed_rpm: FloatArray
    mg2_power_kw: FloatArray  # electrical
    mg2_loss_kw: FloatArray
    battery_power_kw: FloatArray  # terminal, positive discharging
    battery_current_a: FloatArray
    battery_chemical_power_kw: FloatArray  # V_oc * I
    battery_loss_kw: FloatArray  # r0 * I^2
    wheel_power_kw: FloatArray  # demanded at the wheels (eq. (1))
    friction_brake_power_kw: FloatArray  # >= 0
    unmet_power_kw: FloatArray  # >= 0, traction demand not delivered (only when INFEASIBLE)
    soc: FloatArray
    soc_next: FloatArray
    binding_constraint: IntArray


class RewardTerms(NamedTuple):
    """Eq. (7) per step as rewards (negated costs): ``reward = reward_fuel + reward_soc``."""

    reward: FloatArray
    reward_fuel: FloatArray  # -fuel mass in g over the step
    reward_soc: FloatArray  # -lambda * delta_SOC^2


# --------------------------------------------------------------------------------------------------
# Components
# --------------------------------------------------------------------------------------------------


def road_load_force_n(
    pt: Powertrain, speed_m_per_s: npt.ArrayLike, accel_m_per_s2: npt.ArrayLike
) -> FloatArray:
    """Tractive force F with P_req = F v, eqs. (1)-(2): rolling + aerodynamic + inertial; 0 at standstill."""
    veh = pt.params.vehicle
    v = np.asarray(speed_m_per_s, dtype=np.float64)
    a = np.asarray(accel_m_per_s2, dtype=np.float64)
    rolling = veh.mass_kg * veh.gravity_m_per_s2 * veh.rolling_coeff  # eq. (2), P_ro / v
    aero = 0.5 * veh.air_density_kg_per_m3 * veh.frontal_area_m2 * veh.drag_coeff * v * v  # eq. (2), P_ae / v
    inertial = veh.mass_kg * a  # eq. (2), P_ine / v
    return np.where(v > 0.0, rolling + aero + inertial, 0.0)


def willis_mg1_speed_rad_per_s(
    pt: Powertrain, engine_speed_rad_per_s: npt.ArrayLike, ring_speed_rad_per_s: npt.ArrayLike
) -> FloatArray:
    """MG1 (sun) speed from the Willis equation ``k_s w_s + k_r w_r = w_c``."""
    k_s, k_r = pt.params.gear.sun_share, pt.params.gear.ring_share
    w_e = np.asarray(engine_speed_rad_per_s, dtype=np.float64)
    w_r = np.asarray(ring_speed_rad_per_s, dtype=np.float64)
    return np.asarray((w_e - k_r * w_r) / k_s)


def engine_ool(pt: Powertrain, torque_nm: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(speed rad/s, fuel g/s) of the running engine on its OOL at ``torque_nm`` (1-D tables)."""
    t = np.asarray(torque_nm, dtype=np.float64)
    ool = pt.ool
    return _interp(t, ool.torque_nm, ool.speed_rad_per_s), _interp(t, ool.torque_nm, ool.fuel_rate_g_per_s)


def engine_fuel_rate_g_per_s(
    pt: Powertrain, torque_nm: npt.ArrayLike, speed_rad_per_s: npt.ArrayLike
) -> FloatArray:
    """Fuel rate of the 2-D map, eq. (6), at any (torque, speed) (bilinear); for plots and checks."""
    from workbench.powertrain.maps import bilinear

    m = pt.engine_map
    return bilinear(
        m.speed_rpm,
        m.torque_nm,
        m.fuel_rate_g_per_s,
        np.asarray(speed_rad_per_s) * RAD_PER_S_TO_RPM,
        torque_nm,
    )


def mg_loss_coefficients(
    tables: MotorTables, speed_rad_per_s: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Loss coefficients (c0 kW, c1 kW/Nm, c2 kW/Nm^2) at |speed|: loss = c0 + c1 T + c2 T^2."""
    w = np.abs(np.asarray(speed_rad_per_s, dtype=np.float64))
    s = tables.speed_rad_per_s
    return (
        _interp(w, s, tables.loss_c0_kw),
        _interp(w, s, tables.loss_c1_kw_per_nm),
        _interp(w, s, tables.loss_c2_kw_per_nm2),
    )


def mg_max_torque_nm(tables: MotorTables, speed_rad_per_s: npt.ArrayLike) -> FloatArray:
    """MG torque envelope at |speed| (same for motoring and generating)."""
    w = np.abs(np.asarray(speed_rad_per_s, dtype=np.float64))
    return _interp(w, tables.speed_rad_per_s, tables.max_torque_nm)


def battery_current_a(pt: Powertrain, power_kw: npt.ArrayLike) -> FloatArray:
    """Current from terminal power, eqs. (4)-(5): ``I = (V - sqrt(V^2 - 4 r P)) / (2 r)`` (stable form)."""
    b = pt.params.battery
    p = np.asarray(power_kw, dtype=np.float64)
    out = np.empty(p.size)
    kn.battery_current_array(
        b.open_circuit_voltage_v, b.internal_resistance_ohm, np.ascontiguousarray(p.reshape(-1)), out
    )
    return out.reshape(p.shape)


def soc_rate_per_s(pt: Powertrain, power_kw: npt.ArrayLike) -> FloatArray:
    """dSOC/dt in 1/s, eq. (5): ``-(V_oc - sqrt(V_oc^2 - 4 r0 P_bat)) / (2 Q_cap r0)``."""
    return -battery_current_a(pt, power_kw) / pt.params.battery.capacity_as


def battery_power_bounds(
    pt: Powertrain, soc: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
    """(P_lo, P_hi, lo_code, hi_code): terminal power bounds from power, current and SOC limits, eq. (9).

    The SOC bound is exact for the 1 s step: ``soc_next = soc - I dt / Q`` stays in [soc_min, soc_max].
    """
    s = np.asarray(soc, dtype=np.float64)
    flat = np.ascontiguousarray(s.reshape(-1))
    out_f = np.empty((flat.size, 2))
    out_i = np.empty((flat.size, 2), dtype=np.int8)
    kn.battery_bounds_array(kernel_tables(pt).scalars, flat, out_f, out_i)
    shape = s.shape
    return (
        out_f[:, 0].reshape(shape),
        out_f[:, 1].reshape(shape),
        out_i[:, 0].reshape(shape),
        out_i[:, 1].reshape(shape),
    )


# --------------------------------------------------------------------------------------------------
# The model API
# --------------------------------------------------------------------------------------------------


def _ool_torque_for_speed(pt: Powertrain, speed: FloatArray, side: str) -> FloatArray:
    """Inverse of the OOL speed(torque): smallest torque with speed >= w (side 'left') or largest torque
    with speed <= w (side 'right'); exact for the piecewise-linear table, clamped to its ends."""
    t_tab, s_tab = pt.ool.torque_nm, pt.ool.speed_rad_per_s
    n = s_tab.size
    if side == "left":
        i = np.searchsorted(s_tab, speed, side="left")  # first node with s >= w
        j = np.clip(i, 1, n - 1)
        ds = s_tab[j] - s_tab[j - 1]
        frac = (speed - s_tab[j - 1]) / np.where(ds > 0.0, ds, 1.0)
        t = t_tab[j - 1] + frac * (t_tab[j] - t_tab[j - 1])
        return np.where(i <= 0, t_tab[0], np.where(i >= n, np.inf, t))
    i = np.searchsorted(s_tab, speed, side="right")  # first node with s > w
    j = np.clip(i, 1, n - 1)
    ds = s_tab[j] - s_tab[j - 1]
    frac = (speed - s_tab[j - 1]) / np.where(ds > 0.0, ds, 1.0)
    t = t_tab[j - 1] + frac * (t_tab[j] - t_tab[j - 1])
    return np.where(i >= n, t_tab[-1], np.where(i <= 0, -np.inf, t))


def cycle_demand(pt: Powertrain, speed_m_per_s: npt.ArrayLike, accel_m_per_s2: npt.ArrayLike) -> Demand:
    """Cycle-only quantities of each step from the sample speed ``v[k]`` and acceleration ``a[k]``.

    The road load uses the step's mean speed ``v + a/2`` (eqs. (1)-(2)), see the module docstring.
    """
    veh = pt.params.vehicle
    k_s, k_r = pt.params.gear.sun_share, pt.params.gear.ring_share
    v0 = np.asarray(speed_m_per_s, dtype=np.float64)
    a = np.broadcast_to(np.asarray(accel_m_per_s2, dtype=np.float64), v0.shape).copy()
    v = np.maximum(v0 + 0.5 * a * DT_S, 0.0)
    force = road_load_force_n(pt, v, a)
    wheel_speed = v / veh.wheel_radius_m
    wheel_torque = force * veh.wheel_radius_m
    wheel_power = 1e-3 * force * v  # eq. (1)
    ring_speed = wheel_speed * veh.final_drive_ratio
    ring_torque = wheel_torque / veh.final_drive_ratio
    c0, c1, c2 = mg_loss_coefficients(pt.mg2, ring_speed)
    mg1_off_speed = -k_r * ring_speed / k_s  # Willis with the carrier (engine) stopped
    mg1_off_c0, _, _ = mg_loss_coefficients(pt.mg1, mg1_off_speed)
    w1_max = pt.mg1.max_speed_rad_per_s
    # MG1 within +-w1_max  <=>  engine speed in [k_r w_r - k_s w1_max, k_r w_r + k_s w1_max] (Willis).
    t_lo = _ool_torque_for_speed(pt, k_r * ring_speed - k_s * w1_max, "left")
    t_hi = _ool_torque_for_speed(pt, k_r * ring_speed + k_s * w1_max, "right")
    return Demand(
        speed_m_per_s=v,
        accel_m_per_s2=a,
        wheel_force_n=force,
        wheel_torque_nm=wheel_torque,
        wheel_speed_rad_per_s=wheel_speed,
        wheel_power_kw=wheel_power,
        ring_speed_rad_per_s=ring_speed,
        ring_torque_nm=ring_torque,
        mg2_max_torque_nm=mg_max_torque_nm(pt.mg2, ring_speed),
        mg2_loss_c0_kw=c0,
        mg2_loss_c1_kw_per_nm=c1,
        mg2_loss_c2_kw_per_nm2=c2,
        mg2_overspeed=ring_speed > pt.mg2.max_speed_rad_per_s,
        mg1_off_speed_rad_per_s=mg1_off_speed,
        mg1_off_loss_kw=mg1_off_c0,
        mg1_off_overspeed=np.abs(mg1_off_speed) > w1_max,
        torque_lo_mg1_speed_nm=np.maximum(t_lo, 0.0),
        torque_hi_mg1_speed_nm=t_hi,
    )


def _feasible_for_bounds(
    pt: Powertrain, d: Demand, p_lo: FloatArray, p_hi: FloatArray, b_lo_code: IntArray, b_hi_code: IntArray
) -> Feasible:
    """:func:`feasible_engine_torque` for given battery power bounds (the SOC enters only through them).

    Computed state by state by :func:`workbench.powertrain.kernel.feasible` (the secant solve of the
    battery-limited bounds included).
    """
    shape = np.broadcast_shapes(*(np.shape(x) for x in (*d, p_lo, p_hi, b_lo_code, b_hi_code)))
    n = math.prod(shape)
    tab = kernel_tables(pt)
    out_f = np.empty((n, kn.N_FEASIBLE_FLOATS))
    out_i = np.empty((n, kn.N_FEASIBLE_INTS), dtype=np.int8)
    kn.feasible_array(
        tab.scalars,
        tab.ool,
        tab.ool_torque_index,
        tab.ool_power_index,
        tab.mg1,
        tab.mg1_speed_index,
        _pack_demand(d, n, shape),
        _flat(p_lo, shape, np.float64),
        _flat(p_hi, shape, np.float64),
        _flat(b_lo_code, shape, np.int8),
        _flat(b_hi_code, shape, np.int8),
        out_f,
        out_i,
    )
    return _unpack_feasible(out_f, out_i, shape)


def _flat(x: npt.ArrayLike, shape: tuple[int, ...], dtype: type[_S]) -> npt.NDArray[_S]:
    """``x`` broadcast to ``shape``, as a contiguous 1-D array of ``dtype``."""
    return np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=dtype), shape).reshape(-1))


def _pack_demand(d: Demand, n: int, shape: tuple[int, ...]) -> FloatArray:
    """The kernel's demand matrix (a row per state, columns ``kernel.DEMAND_ROWS``)."""
    fields = d._asdict()
    return kn.pack_demand({k: np.broadcast_to(fields[k], shape).reshape(-1) for k in kn.DEMAND_ROWS}, n)


# Where each Feasible field sits in the kernel's feasibility matrices (float columns F_*, int8 FI_*).
_FEASIBLE_FLOAT_COLUMNS = {
    "engine_on_lo_nm": kn.F_LO,
    "engine_on_hi_nm": kn.F_HI,
    "relaxed_torque_nm": kn.F_RELAXED,
    "friction_ring_torque_nm": kn.F_FRICTION,
    "ring_torque_net_nm": kn.F_RING_NET,
    "battery_power_lo_kw": kn.F_P_LO,
    "battery_power_hi_kw": kn.F_P_HI,
}
_FEASIBLE_INT_COLUMNS = {
    "engine_on_ok": kn.FI_ON_OK,
    "engine_off_ok": kn.FI_OFF_OK,
    "lo_code": kn.FI_LO_CODE,
    "hi_code": kn.FI_HI_CODE,
    "off_code": kn.FI_OFF_CODE,
    "battery_lo_code": kn.FI_B_LO_CODE,
    "battery_hi_code": kn.FI_B_HI_CODE,
}
_FEASIBLE_BOOLS = ("engine_on_ok", "engine_off_ok")


def _unpack_feasible(out_f: FloatArray, out_i: IntArray, shape: tuple[int, ...]) -> Feasible:
    """A :class:`Feasible` from the kernel's feasibility matrices (a row per state), reshaped to ``shape``."""
    fields: dict[str, npt.NDArray[Any]] = {
        k: out_f[:, c].reshape(shape) for k, c in _FEASIBLE_FLOAT_COLUMNS.items()
    }
    for k, c in _FEASIBLE_INT_COLUMNS.items():
        col = out_i[:, c].reshape(shape)
        fields[k] = col.astype(np.bool_) if k in _FEASIBLE_BOOLS else col
    return Feasible(**fields)


def pack_feasible(f: Feasible) -> tuple[FloatArray, IntArray]:
    """The kernel's feasibility matrices (a row per state, C order) of ``f``."""
    shape = np.broadcast_shapes(*(np.shape(x) for x in f))
    return _pack_feasible(f, math.prod(shape), shape)


def _pack_feasible(f: Feasible, n: int, shape: tuple[int, ...]) -> tuple[FloatArray, IntArray]:
    """The kernel's feasibility matrices of ``f`` broadcast to ``shape`` (inverse of _unpack_feasible)."""
    out_f = np.empty((n, kn.N_FEASIBLE_FLOATS))
    out_i = np.empty((n, kn.N_FEASIBLE_INTS), dtype=np.int8)
    values = f._asdict()
    for k, c in _FEASIBLE_FLOAT_COLUMNS.items():
        out_f[:, c] = np.broadcast_to(values[k], shape).reshape(-1)
    for k, c in _FEASIBLE_INT_COLUMNS.items():
        out_i[:, c] = np.broadcast_to(values[k], shape).reshape(-1)
    return out_f, out_i


def nominal_battery_power_bounds(pt: Powertrain) -> tuple[float, float]:
    """(P_lo, P_hi) in kW away from the SOC bounds: the power and current limits only."""
    p_lo, p_hi, _, _ = kn.nominal_battery_bounds(kernel_tables(pt).scalars)
    return p_lo, p_hi


def nominal_feasible(pt: Powertrain, demand: Demand) -> Feasible:
    """:func:`feasible_engine_torque` at the nominal battery bounds (SOC away from its limits).

    Cycle-only, so it can be precomputed per cycle and passed as ``nominal=`` to
    :func:`feasible_engine_torque`, which then solves only for states whose bounds differ.
    """
    p_lo, p_hi, lo_code, hi_code = kn.nominal_battery_bounds(kernel_tables(pt).scalars)
    shape = np.shape(demand.ring_speed_rad_per_s)
    return _feasible_for_bounds(
        pt,
        demand,
        np.full(shape, p_lo),
        np.full(shape, p_hi),
        np.full(shape, lo_code, dtype=np.int8),
        np.full(shape, hi_code, dtype=np.int8),
    )


def feasible_cache(pt: Powertrain, demand: Demand) -> tuple[Feasible, Feasible, Feasible]:
    """Cycle-only caches for :func:`feasible_engine_torque`: at the nominal battery bounds and with the
    SOC exactly at ``soc_max`` and at ``soc_min`` (where a charge-sustaining or random policy sits)."""
    b = pt.params.battery
    shape = np.shape(demand.ring_speed_rad_per_s)
    pinned = []
    for soc in (b.soc_max, b.soc_min):
        p_lo, p_hi, lo_code, hi_code = battery_power_bounds(pt, np.full(shape, soc))
        pinned.append(_feasible_for_bounds(pt, demand, p_lo, p_hi, lo_code, hi_code))
    return nominal_feasible(pt, demand), pinned[0], pinned[1]


def feasible_engine_torque(
    pt: Powertrain,
    demand: Demand,
    soc: npt.ArrayLike,
    nominal: Feasible | Sequence[Feasible] | None = None,
) -> Feasible:
    """Feasible engine torque for each (demand, SOC): engine-on interval ``[lo, hi]`` and engine-off flag.

    Constraints: engine torque range and OOL (eq. (10)), MG1 speed (Willis) and torque envelope, MG2
    torque/power envelope and speed, battery power and current limits and SOC bounds (eq. (9)). The
    battery constraints are monotone in engine torque (more engine power, less battery power), so they
    cut the interval where the battery power meets its limits (solved to :data:`BATTERY_TOLERANCE_KW`).
    See the module docstring for the braking split and :func:`project_engine_torque`.

    ``nominal`` is an optional cache for the same demand: a :class:`Feasible` from
    :func:`nominal_feasible` or the tuple of :func:`feasible_cache`. The SOC enters only through the
    battery bounds, so states whose bounds equal a cache entry's take that entry (identical values);
    only the others are solved.
    """
    p_lo, p_hi, b_lo_code, b_hi_code = battery_power_bounds(pt, soc)
    if nominal is None:
        return _feasible_for_bounds(pt, demand, p_lo, p_hi, b_lo_code, b_hi_code)
    caches = [nominal] if isinstance(nominal, Feasible) else list(nominal)
    which = _cache_hits(p_lo, p_hi, caches)  # the cache each state takes (-1: none)
    first = int(which.flat[0]) if which.size else 0
    if first >= 0 and bool(np.all(which == first)):
        return caches[first]  # every state takes this entry
    shape = np.broadcast_shapes(which.shape, np.shape(caches[0].engine_on_ok))
    covered = which >= 0
    if shape == () and not bool(covered):
        return _feasible_for_bounds(pt, demand, p_lo, p_hi, b_lo_code, b_hi_code)
    # Merge the cache entries that have hits.
    used = [c for c in range(len(caches)) if bool(np.any(which == c))]
    fields: list[npt.NDArray[np.generic]] = []
    fresh = False  # whether the merged fields are new arrays (np.where) that may be written to
    if used:
        fields = [np.asarray(x) for x in caches[used[-1]]]
        for c in used[-2::-1]:
            hit = which == c
            fields = [np.where(hit, np.asarray(x), y) for x, y in zip(caches[c], fields, strict=True)]
            fresh = True
    if bool(covered.all()):
        return Feasible._make(fields)
    idx = np.nonzero(~np.broadcast_to(covered, shape))

    def sub(x: npt.NDArray[_S]) -> npt.NDArray[_S]:
        a = np.asarray(x)
        return a[idx] if a.shape == shape else np.broadcast_to(a, shape)[idx]

    solved = _feasible_for_bounds(
        pt,
        Demand._make(sub(x) for x in demand),
        sub(p_lo),
        sub(p_hi),
        sub(b_lo_code),
        sub(b_hi_code),
    )
    if not used:  # nothing cached: the solved values are all (in C order)
        return Feasible._make(np.reshape(part, shape) for part in solved)
    out = []
    for base, part in zip(fields, solved, strict=True):
        if base.shape != shape:
            full = np.array(np.broadcast_to(base, shape))
        else:
            full = base if fresh else base.copy()  # never write into the caller's cache
        full[idx] = part
        out.append(full)
    return Feasible._make(out)


def _cache_hits(p_lo: FloatArray, p_hi: FloatArray, caches: Sequence[Feasible]) -> npt.NDArray[np.int64]:
    """:func:`workbench.powertrain.kernel.cache_hit` of every state (broadcast with the caches' bounds)."""
    shape = np.broadcast_shapes(
        np.shape(p_lo),
        np.shape(p_hi),
        *(np.shape(c.battery_power_lo_kw) for c in caches),
        *(np.shape(c.battery_power_hi_kw) for c in caches),
    )
    cache_p_lo = np.stack([_flat(c.battery_power_lo_kw, shape, np.float64) for c in caches])
    cache_p_hi = np.stack([_flat(c.battery_power_hi_kw, shape, np.float64) for c in caches])
    out = np.empty(math.prod(shape), dtype=np.int64)
    kn.cache_hit_array(
        _flat(p_lo, shape, np.float64), _flat(p_hi, shape, np.float64), cache_p_lo, cache_p_hi, out
    )
    return out.reshape(shape)


class Projection(NamedTuple):
    """Applied engine torque, whether the engine runs, and the binding-constraint code."""

    engine_torque_nm: FloatArray
    engine_on: BoolArray
    binding_constraint: IntArray
    infeasible: BoolArray


def project_engine_torque(pt: Powertrain, feasible: Feasible, requested_nm: npt.ArrayLike) -> Projection:
    """Move a requested torque onto the feasible set ``{0 if engine-off ok} | [lo, hi]`` (nearest point).

    The request is first clipped to the action range ``[0, engine max]``. A request of 0 (engine off)
    that is infeasible goes to ``lo`` (engine on). A request > 0 goes to ``clip(request, lo, hi)`` unless
    engine-off is feasible and nearer. If nothing is feasible, the engine runs at ``relaxed_torque_nm``.
    (Computed by :func:`workbench.powertrain.kernel.project`, the rule :func:`step` applies.)
    """
    requested = np.asarray(requested_nm, dtype=np.float64)
    shape = np.broadcast_shapes(requested.shape, *(np.shape(x) for x in feasible))
    n = math.prod(shape)
    feas_f, feas_i = _pack_feasible(feasible, n, shape)
    torque = np.empty(n)
    on = np.empty(n, dtype=np.bool_)
    code = np.empty(n, dtype=np.int8)
    infeasible = np.empty(n, dtype=np.bool_)
    kn.project_array(pt.engine_max_torque_nm, feas_f, feas_i, _flat(requested, shape, np.float64),
                     torque, on, code, infeasible)  # fmt: skip
    return Projection(
        torque.reshape(shape), on.reshape(shape), code.reshape(shape), infeasible.reshape(shape)
    )


def step(
    pt: Powertrain,
    demand: Demand,
    soc: npt.ArrayLike,
    engine_torque_nm: npt.ArrayLike,
    feasible: Feasible | None = None,
) -> StepResult:
    """One 1 s step: project the requested engine torque, then all torques, speeds, powers and SOC.

    ``feasible`` may be passed when already computed for the same (demand, soc) (e.g. by a DP that
    evaluates many torques per state). ``soc_next`` follows eq. (5) over the step. Computed state by
    state by :func:`workbench.powertrain.kernel.step_one`.
    """
    soc_a = np.asarray(soc, dtype=np.float64)
    requested = np.asarray(engine_torque_nm, dtype=np.float64)
    f = feasible if feasible is not None else feasible_engine_torque(pt, demand, soc_a)
    shape = np.broadcast_shapes(
        soc_a.shape, requested.shape, *(np.shape(x) for x in demand), *(np.shape(x) for x in f)
    )
    n = math.prod(shape)
    feas_f, feas_i = _pack_feasible(f, n, shape)
    out = np.empty((n, kn.N_STEP_FLOATS))
    on = np.empty(n, dtype=np.bool_)
    code = np.empty(n, dtype=np.int8)
    tab = kernel_tables(pt)
    kn.step_array(
        tab.scalars,
        tab.ool,
        tab.ool_torque_index,
        tab.mg1,
        tab.mg1_speed_index,
        _pack_demand(demand, n, shape),
        feas_f,
        feas_i,
        _flat(soc_a, shape, np.float64),
        _flat(requested, shape, np.float64),
        out,
        on,
        code,
    )
    return step_result(out, on, code, shape)


def step_result(
    out: FloatArray, on: BoolArray, code: IntArray, shape: tuple[int, ...] | None = None
) -> StepResult:
    """A :class:`StepResult` from the kernel's step output (a row per state), fields reshaped to ``shape``."""
    shp = (out.shape[0],) if shape is None else shape
    values = {name: out[:, i].reshape(shp) for i, name in enumerate(kn.STEP_FLOAT_FIELDS)}
    return StepResult(engine_on=on.reshape(shp), binding_constraint=code.reshape(shp), **values)


def reward_terms(
    fuel_rate_g_per_s: npt.ArrayLike, soc: npt.ArrayLike, soc_ref: float, weight: float
) -> RewardTerms:
    """Eq. (7) as a reward: ``-(fuel_rate * dt + weight * delta_SOC^2)``, delta_SOC = min(SOC - ref, 0).

    ``soc`` is the SOC the step ends with (``soc_next``): the penalty then scores the state the action
    produced, and the sum over an episode charges every visited SOC after the initial one. Computed by
    :func:`workbench.powertrain.kernel.reward`, as the env's reward.
    """
    fuel = np.asarray(fuel_rate_g_per_s, dtype=np.float64)
    s = np.asarray(soc, dtype=np.float64)
    shape = np.broadcast_shapes(fuel.shape, s.shape)
    out = np.empty((math.prod(shape), len(kn.REWARD_FIELDS)))
    kn.reward_array(
        _flat(fuel, shape, np.float64), _flat(s, shape, np.float64), float(soc_ref), float(weight), out
    )
    return RewardTerms._make(out[:, j].reshape(shape) for j in range(len(kn.REWARD_FIELDS)))


def soc_penalty(soc: npt.ArrayLike, soc_ref: float, weight: float) -> FloatArray:
    """Eq. (7)'s SOC term ``weight * min(soc - soc_ref, 0)^2`` (a cost, >= 0), as in :func:`reward_terms`."""
    s = np.asarray(soc, dtype=np.float64)
    out = np.empty(s.size)
    kn.soc_penalty_array(np.ascontiguousarray(s.reshape(-1)), float(soc_ref), float(weight), out)
    return out.reshape(s.shape)
