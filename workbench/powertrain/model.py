"""The backward-facing power-split model: pure array functions shared by the env and the baselines.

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

from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, TypeVar, cast

import numpy as np
import numpy.typing as npt

from workbench.powertrain.maps import LHV_J_PER_G, FloatArray
from workbench.powertrain.params import MotorTables, Powertrain

try:  # numpy's compiled interp: np.interp for real fp minus its Python-level checks (same values)
    from numpy._core.multiarray import interp as _compiled_interp
except ImportError:  # pragma: no cover - other numpy layouts
    _compiled_interp = np.interp
_interp = cast(Callable[[Any, Any, Any], FloatArray], _compiled_interp)

BoolArray = npt.NDArray[np.bool_]
_S = TypeVar("_S", bound=np.generic)
IntArray = npt.NDArray[np.int8]

DT_S = 1.0  # the paper's 1 s step
RAD_PER_S_TO_RPM = 30.0 / np.pi
BATTERY_TOLERANCE_KW = 1e-6  # battery power at a battery-limited bound is within this of the limit
_SECANT_ITERATIONS = 3  # always done; most states are solved to 1e-9 kW by then
_SECANT_MAX_ITERATIONS = 12  # then more only while some point is unsolved
_SECANT_TOLERANCE_KW = 1e-9
_SOC_SNAP = 1e-12  # SOC within this of a bound is set to the bound

# Binding-constraint codes (int8): the constraint on which the applied torque sits after projection.
NONE = 0  # the request was feasible and applied as is
ENGINE_TORQUE = 1  # top of the engine's OOL / action range
MG1_SPEED = 2  # MG1 speed limit (Willis), incl. engine-off at high vehicle speed
MG1_TORQUE = 3  # MG1 torque envelope (reaction torque k_s T_e)
MG2_TORQUE = 4  # MG2 torque/power envelope
MG2_SPEED = 5  # MG2 (ring) overspeed: the cycle is too fast for the powertrain
BATTERY_POWER = 6  # battery terminal power limit
BATTERY_CURRENT = 7  # battery current limit
SOC_BOUND = 8  # SOC would leave [soc_min, soc_max] within the step
ENGINE_ON_INFEASIBLE = 9  # engine-on interval empty, engine switched off
INFEASIBLE = 10  # nothing feasible; see the module docstring
CONSTRAINT_NAMES = (
    "none",
    "engine_torque",
    "mg1_speed",
    "mg1_torque",
    "mg2_torque",
    "mg2_speed",
    "battery_power",
    "battery_current",
    "soc_bound",
    "engine_on_infeasible",
    "infeasible",
)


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


def _mg_electric_kw(
    torque_nm: FloatArray, speed: FloatArray, c0: FloatArray, c1: FloatArray, c2: FloatArray
) -> FloatArray:
    """Electrical power = mechanical + loss (kW); the loss is ``c0 + c1 T + c2 T^2``."""
    return 1e-3 * torque_nm * speed + c0 + (c1 + c2 * torque_nm) * torque_nm


def _mg_torque_for_power(
    target_kw: FloatArray, speed: FloatArray, c0: FloatArray, c1: FloatArray, c2: FloatArray
) -> FloatArray:
    """Largest torque whose electrical power equals ``target_kw`` (the branch where power rises with torque).

    Solves ``c2 T^2 + (w/1000 + c1) T + c0 - target = 0`` for its larger root, in the cancellation-free
    form; if the target is below the quadratic's minimum, returns the minimising torque (the vertex).
    """
    b = 1e-3 * speed + c1
    c = c0 - target_kw
    disc = b * b - 4.0 * c2 * c
    root = np.sqrt(np.maximum(disc, 0.0))
    vertex = -b / (2.0 * c2)
    # Larger root: (-b + root) / (2 c2); when b > 0 use -2c / (b + root) to avoid cancellation
    # (there b + root >= b > 0; other lanes divide by 1 and are not selected).
    real = disc >= 0.0
    stable = (b > 0.0) & real
    larger = np.where(stable, -2.0 * c / np.where(stable, b + root, 1.0), (root - b) / (2.0 * c2))
    return np.where(real, larger, vertex)


def battery_current_a(pt: Powertrain, power_kw: npt.ArrayLike) -> FloatArray:
    """Current from terminal power, eqs. (4)-(5): ``I = (V - sqrt(V^2 - 4 r P)) / (2 r)`` (stable form)."""
    b = pt.params.battery
    p_w = np.asarray(power_kw, dtype=np.float64) * 1e3
    v, r = b.open_circuit_voltage_v, b.internal_resistance_ohm
    root = np.sqrt(np.maximum(v * v - 4.0 * r * p_w, 0.0))
    return np.asarray(2.0 * p_w / (v + root))


def soc_rate_per_s(pt: Powertrain, power_kw: npt.ArrayLike) -> FloatArray:
    """dSOC/dt in 1/s, eq. (5): ``-(V_oc - sqrt(V_oc^2 - 4 r0 P_bat)) / (2 Q_cap r0)``."""
    return -battery_current_a(pt, power_kw) / pt.params.battery.capacity_as


def _battery_power_from_current_kw(pt: Powertrain, current_a: FloatArray) -> FloatArray:
    b = pt.params.battery
    return 1e-3 * (b.open_circuit_voltage_v * current_a - b.internal_resistance_ohm * current_a * current_a)


def battery_power_bounds(
    pt: Powertrain, soc: npt.ArrayLike
) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
    """(P_lo, P_hi, lo_code, hi_code): terminal power bounds from power, current and SOC limits, eq. (9).

    The SOC bound is exact for the 1 s step: ``soc_next = soc - I dt / Q`` stays in [soc_min, soc_max].
    """
    bounds = _battery_power_kw(pt, np.asarray(soc, dtype=np.float64))
    return bounds[0], bounds[1], *_battery_bound_codes(pt, bounds)


_PowerBounds = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]


def _battery_power_kw(pt: Powertrain, s: FloatArray) -> _PowerBounds:
    """(P_lo, P_hi) of :func:`battery_power_bounds` and what its codes need (p_lo_i, p_hi_i, i_soc_lo/hi)."""
    b = pt.params.battery
    i_soc_hi = (s - b.soc_min) * b.capacity_as / DT_S  # discharge current that lands on soc_min
    i_soc_lo = (s - b.soc_max) * b.capacity_as / DT_S  # charge current (<= 0) that lands on soc_max
    i_hi = np.minimum(b.current_max_a, i_soc_hi)
    i_lo = np.maximum(b.current_min_a, i_soc_lo)
    p_hi_i = _battery_power_from_current_kw(pt, i_hi)
    p_lo_i = _battery_power_from_current_kw(pt, i_lo)
    p_hi = np.minimum(b.power_max_kw, p_hi_i)
    p_lo = np.maximum(b.power_min_kw, p_lo_i)
    return p_lo, p_hi, p_lo_i, p_hi_i, i_soc_lo, i_soc_hi


def _battery_bound_codes(pt: Powertrain, bounds: _PowerBounds) -> tuple[IntArray, IntArray]:
    """(lo_code, hi_code) of :func:`battery_power_bounds` (only needed where the bounds are solved)."""
    b = pt.params.battery
    _, _, p_lo_i, p_hi_i, i_soc_lo, i_soc_hi = bounds
    hi_code = np.where(
        b.power_max_kw <= p_hi_i,
        BATTERY_POWER,
        np.where(i_soc_hi < b.current_max_a, SOC_BOUND, BATTERY_CURRENT),
    ).astype(np.int8)
    lo_code = np.where(
        b.power_min_kw >= p_lo_i,
        BATTERY_POWER,
        np.where(i_soc_lo > b.current_min_a, SOC_BOUND, BATTERY_CURRENT),
    ).astype(np.int8)
    return lo_code, hi_code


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


def _engine_on_battery_power(
    pt: Powertrain, d: Demand, torque: FloatArray, ring_net: FloatArray
) -> FloatArray:
    """Battery power (kW) with the engine on the OOL at ``torque`` (the same formulas as :func:`step`)."""
    k_s, k_r = pt.params.gear.sun_share, pt.params.gear.ring_share
    w_e = _interp(torque, pt.ool.torque_nm, pt.ool.speed_rad_per_s)
    w_r = d.ring_speed_rad_per_s
    w1 = (w_e - k_r * w_r) / k_s
    a0, a1, a2 = mg_loss_coefficients(pt.mg1, w1)
    p1 = _mg_electric_kw(-k_s * torque, w1, a0, a1, a2)
    c0, c1, c2 = d.mg2_loss_c0_kw, d.mg2_loss_c1_kw_per_nm, d.mg2_loss_c2_kw_per_nm2
    return p1 + _mg_electric_kw(ring_net - k_r * torque, w_r, c0, c1, c2)


def _solve_battery_limited_torque(
    pt: Powertrain, d: Demand, ring_net: FloatArray, target_kw: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Engine torque at which the battery power meets ``target_kw``, and the residual P_bat - target.

    The secant method runs in engine power ``P_e`` (torque from the OOL), where the battery power falls
    with slope close to -1 even where the OOL speed rises steeply with torque: from the lossless guess,
    one step of slope -1, then secant steps, clamped to the OOL's power range.
    """
    ool = pt.ool
    t_top = pt.engine_max_torque_nm
    p_top = float(_interp(t_top, ool.torque_nm, ool.power_kw))

    def residual(p_e: FloatArray) -> tuple[FloatArray, FloatArray]:
        t = np.minimum(_interp(p_e, ool.power_kw, ool.torque_nm), t_top)
        return t, _engine_on_battery_power(pt, d, t, ring_net) - target_kw

    x0 = np.minimum(np.maximum(1e-3 * ring_net * d.ring_speed_rad_per_s - target_kw, 0.0), p_top)  # clip
    _, g0 = residual(x0)
    x1 = np.minimum(np.maximum(x0 + g0, 0.0), p_top)
    t1, g1 = residual(x1)
    for i in range(_SECANT_MAX_ITERATIONS):
        dx = x1 - x0
        dg = g1 - g0
        ok = dx * dg < 0.0  # a falling secant; otherwise use slope -1
        slope = np.where(ok, dg / np.where(ok, dx, 1.0), -1.0)
        x_new = np.minimum(np.maximum(x1 - g1 / slope, 0.0), p_top)
        if i >= _SECANT_ITERATIONS:
            # Rarely needed: only interior points not yet solved move on. Each point's iterations
            # depend on its own values only, so a result does not depend on the batch it is in.
            unsolved = (np.abs(g1) > _SECANT_TOLERANCE_KW) & (x1 > 0.0) & (x1 < p_top)
            if not bool(unsolved.any()):
                break
            x_new = np.where(unsolved, x_new, x1)
        x0, g0 = x1, g1
        x1 = x_new
        t1, g1 = residual(x1)
    return t1, g1


def _feasible_for_bounds(
    pt: Powertrain, d: Demand, p_lo: FloatArray, p_hi: FloatArray, b_lo_code: IntArray, b_hi_code: IntArray
) -> Feasible:
    """:func:`feasible_engine_torque` for given battery power bounds (the SOC enters only through them)."""
    k_s, k_r = pt.params.gear.sun_share, pt.params.gear.ring_share
    w_r = d.ring_speed_rad_per_s
    c0, c1, c2 = d.mg2_loss_c0_kw, d.mg2_loss_c1_kw_per_nm, d.mg2_loss_c2_kw_per_nm2
    t2_max = d.mg2_max_torque_nm

    # Regenerative braking split (engine off): most negative MG2 torque the envelope, the loss-optimal
    # vertex and the battery's charge limit allow; friction takes the rest of a braking demand.
    t2_batt = _mg_torque_for_power(p_lo - d.mg1_off_loss_kw, w_r, c0, c1, c2)
    t2_floor = np.minimum(np.maximum(-t2_max, t2_batt), 0.0)
    braking = d.ring_torque_nm < 0.0
    t2_off = np.where(braking, np.maximum(d.ring_torque_nm, t2_floor), d.ring_torque_nm)
    friction = np.where(braking, d.ring_torque_nm - t2_off, 0.0)
    ring_net = d.ring_torque_nm - friction

    # Engine off: MG1 spins unloaded, MG2 takes the net ring torque.
    p_off = _mg_electric_kw(t2_off, w_r, c0, c1, c2) + d.mg1_off_loss_kw
    off_code = np.where(p_off < p_lo - BATTERY_TOLERANCE_KW, b_lo_code, NONE)
    off_code = np.where(p_off > p_hi + BATTERY_TOLERANCE_KW, b_hi_code, off_code)
    off_code = np.where(np.abs(t2_off) > t2_max, MG2_TORQUE, off_code)
    off_code = np.where(d.mg1_off_overspeed, MG1_SPEED, off_code)
    off_code = np.where(d.mg2_overspeed, MG2_SPEED, off_code).astype(np.int8)

    # Engine on: mechanical bounds, then the battery's. P_bat falls with engine torque, so
    # P_bat <= p_hi gives T >= t_a and P_bat >= p_lo gives T <= t_b.
    t_top = pt.engine_max_torque_nm
    t_mg2_lo = (ring_net - t2_max) / k_r
    t_mg2_hi = (ring_net + t2_max) / k_r
    t_mg1 = pt.mg1.min_envelope_torque_nm / k_s
    if np.shape(p_hi) == np.shape(p_lo) == np.shape(ring_net):
        targets = np.stack((p_hi, p_lo))  # both bounds in one solve
    else:
        targets = np.stack(np.broadcast_arrays(p_hi, p_lo, ring_net)[:2])
    t_ab, g_ab = _solve_battery_limited_torque(pt, d, ring_net, targets)
    t_a, t_b, g_a, g_b = t_ab[0], t_ab[1], g_ab[0], g_ab[1]
    t_a = np.where(g_a <= BATTERY_TOLERANCE_KW, t_a, np.inf)
    t_b = np.where(g_b >= -BATTERY_TOLERANCE_KW, t_b, -np.inf)

    lo, lo_code = (
        np.maximum(d.torque_lo_mg1_speed_nm, 0.0),
        np.where(d.torque_lo_mg1_speed_nm > 0.0, MG1_SPEED, NONE),
    )
    lo_code = np.where(t_mg2_lo > lo, MG2_TORQUE, lo_code)
    lo = np.maximum(lo, t_mg2_lo)
    lo_code = np.where(t_a > lo, b_hi_code, lo_code).astype(np.int8)
    lo = np.maximum(lo, t_a)
    hi, hi_code = (
        np.minimum(d.torque_hi_mg1_speed_nm, t_top),
        np.where(d.torque_hi_mg1_speed_nm < t_top, MG1_SPEED, ENGINE_TORQUE),
    )
    hi_code = np.where(t_mg1 < hi, MG1_TORQUE, hi_code)
    mech_hi = np.minimum(hi, t_mg1)
    hi_code = np.where(t_mg2_hi < mech_hi, MG2_TORQUE, hi_code)
    hi = np.minimum(mech_hi, t_mg2_hi)
    hi_code = np.where(t_b < hi, b_lo_code, hi_code).astype(np.int8)
    hi = np.minimum(hi, t_b)
    on_ok = (lo <= hi) & ~d.mg2_overspeed
    mech_lo = np.maximum(d.torque_lo_mg1_speed_nm, 0.0)
    relaxed = np.clip(t_mg2_hi, mech_lo, np.maximum(mech_hi, mech_lo))
    return Feasible(
        engine_on_lo_nm=np.where(on_ok, lo, np.nan),
        engine_on_hi_nm=np.where(on_ok, hi, np.nan),
        engine_on_ok=on_ok,
        engine_off_ok=off_code == NONE,
        lo_code=lo_code,
        hi_code=hi_code,
        off_code=off_code,
        relaxed_torque_nm=relaxed,
        friction_ring_torque_nm=friction,
        ring_torque_net_nm=ring_net,
        battery_power_lo_kw=_broadcast(p_lo, on_ok.shape),
        battery_power_hi_kw=_broadcast(p_hi, on_ok.shape),
        battery_lo_code=_broadcast(b_lo_code, on_ok.shape),
        battery_hi_code=_broadcast(b_hi_code, on_ok.shape),
    )


def _where(cond: Any, a: Any, b: Any, kind: type[np.generic]) -> Any:
    """``np.where(cond, a, b)``; for a numpy-bool scalar ``cond`` and scalar ``a``, ``b`` the selected value
    as a ``kind`` scalar (the same value, without the cost of a 0-d array, e.g. in the single env)."""
    if type(cond) is np.bool_ and not isinstance(a, np.ndarray) and not isinstance(b, np.ndarray):
        return kind(a if cond else b)
    return np.where(cond, a, b)


def _any(x: Any) -> bool:
    """``bool(np.any(x))``, cheap for a numpy-bool scalar."""
    return bool(x) if type(x) is np.bool_ else bool(np.any(x))


def _all(x: Any) -> bool:
    """``bool(np.all(x))``, cheap for a numpy-bool scalar."""
    return bool(x) if type(x) is np.bool_ else bool(np.all(x))


def _broadcast(x: npt.NDArray[_S], shape: tuple[int, ...]) -> npt.NDArray[_S]:
    """``np.broadcast_to`` without its cost when ``x`` already has the shape."""
    return x if np.shape(x) == shape else np.broadcast_to(x, shape)


def nominal_battery_power_bounds(pt: Powertrain) -> tuple[float, float]:
    """(P_lo, P_hi) in kW away from the SOC bounds: the power and current limits only."""
    b = pt.params.battery
    i = np.array([b.current_min_a, b.current_max_a])
    p = _battery_power_from_current_kw(pt, i)
    return max(b.power_min_kw, float(p[0])), min(b.power_max_kw, float(p[1]))


def nominal_feasible(pt: Powertrain, demand: Demand) -> Feasible:
    """:func:`feasible_engine_torque` at the nominal battery bounds (SOC away from its limits).

    Cycle-only, so it can be precomputed per cycle and passed as ``nominal=`` to
    :func:`feasible_engine_torque`, which then solves only for states whose bounds differ.
    """
    p_lo, p_hi = nominal_battery_power_bounds(pt)
    b = pt.params.battery
    p_lo_i, p_hi_i = _battery_power_from_current_kw(pt, np.array([b.current_min_a, b.current_max_a]))
    lo_code = np.int8(BATTERY_POWER if b.power_min_kw >= p_lo_i else BATTERY_CURRENT)
    hi_code = np.int8(BATTERY_POWER if b.power_max_kw <= p_hi_i else BATTERY_CURRENT)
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
    if nominal is None:
        p_lo, p_hi, b_lo_code, b_hi_code = battery_power_bounds(pt, soc)
        return _feasible_for_bounds(pt, demand, p_lo, p_hi, b_lo_code, b_hi_code)
    bounds = _battery_power_kw(pt, np.asarray(soc, dtype=np.float64))
    p_lo, p_hi = bounds[0], bounds[1]
    caches = [nominal] if isinstance(nominal, Feasible) else list(nominal)
    hits: list[BoolArray] = []
    has_hit: list[bool] = []
    for cache in caches:
        hit = (p_lo == cache.battery_power_lo_kw) & (p_hi == cache.battery_power_hi_kw)
        if not any(has_hit) and _all(hit):
            return cache  # every state takes this entry (the first that hits wins)
        hits.append(hit)
        has_hit.append(_any(hit))
    shape = np.broadcast_shapes(np.shape(hits[0]), np.shape(caches[0].engine_on_ok))
    covered = np.logical_or.reduce(hits) if len(hits) > 1 else hits[0]
    if shape == () and not bool(covered):
        b_lo_code, b_hi_code = _battery_bound_codes(pt, bounds)
        return _feasible_for_bounds(pt, demand, p_lo, p_hi, b_lo_code, b_hi_code)
    # Merge the cache entries that have hits (later entries first, so the first hit wins).
    used = [(c, h) for c, h, has in zip(caches, hits, has_hit, strict=True) if has]
    fields: list[npt.NDArray[np.generic]] = []
    fresh = False  # whether the merged fields are new arrays (np.where) that may be written to
    if used:
        fields = [np.asarray(x) for x in used[-1][0]]
        for cache, hit in used[-2::-1]:
            fields = [np.where(hit, np.asarray(x), y) for x, y in zip(cache, fields, strict=True)]
            fresh = True
    if bool(covered.all()):
        return Feasible._make(fields)
    b_lo_code, b_hi_code = _battery_bound_codes(pt, bounds)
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
    """
    f = feasible
    r = np.minimum(np.maximum(np.asarray(requested_nm, dtype=np.float64), 0.0), pt.engine_max_torque_nm)
    on_ok, off_ok = f.engine_on_ok, f.engine_off_ok
    lo = _where(on_ok, f.engine_on_lo_nm, 0.0, np.float64)
    hi = _where(on_ok, f.engine_on_hi_nm, 0.0, np.float64)
    c_on = np.minimum(np.maximum(r, lo), hi)  # = np.clip(r, lo, hi)
    dist_on = np.abs(c_on - r)
    want_on = r > 0.0
    not_ = np.logical_not  # = ~ on bools (cheaper on numpy scalars)
    use_on = on_ok & (not_(off_ok) | (want_on & (dist_on <= r)))
    use_off = not_(use_on) & off_ok
    infeasible = not_(on_ok) & not_(off_ok)
    torque = _where(use_on, c_on, _where(use_off, 0.0, f.relaxed_torque_nm, np.float64), np.float64)
    engine_on = not_(use_off)
    i8 = np.int8
    code = _where(c_on < r, f.hi_code, _where(c_on > r, f.lo_code, NONE, i8), i8)
    code = _where(use_on & not_(want_on), _where(lo > 0.0, f.lo_code, f.off_code, i8), code, i8)
    code = _where(use_off, _where(want_on, ENGINE_ON_INFEASIBLE, NONE, i8), code, i8)
    code = _where(infeasible, INFEASIBLE, code, i8)
    if isinstance(code, np.ndarray):
        code = code.astype(np.int8)
    return Projection(torque, engine_on, code, infeasible)


def step(
    pt: Powertrain,
    demand: Demand,
    soc: npt.ArrayLike,
    engine_torque_nm: npt.ArrayLike,
    feasible: Feasible | None = None,
) -> StepResult:
    """One 1 s step: project the requested engine torque, then all torques, speeds, powers and SOC.

    ``feasible`` may be passed when already computed for the same (demand, soc) (e.g. by a DP that
    evaluates many torques per state). ``soc_next`` follows eq. (5) over the step.
    """
    k_s, k_r = pt.params.gear.sun_share, pt.params.gear.ring_share
    bat = pt.params.battery
    d = demand
    soc_a = np.asarray(soc, dtype=np.float64)
    requested = np.asarray(engine_torque_nm, dtype=np.float64)
    f = feasible if feasible is not None else feasible_engine_torque(pt, d, soc_a)
    proj = project_engine_torque(pt, f, requested)
    t_e = proj.engine_torque_nm
    ool = pt.ool
    w_e = _where(proj.engine_on, _interp(t_e, ool.torque_nm, ool.speed_rad_per_s), 0.0, np.float64)
    fuel = _where(proj.engine_on, _interp(t_e, ool.torque_nm, ool.fuel_rate_g_per_s), 0.0, np.float64)
    p_e = 1e-3 * t_e * w_e
    w_r = d.ring_speed_rad_per_s
    t1 = -k_s * t_e  # reaction torque of the sun
    w1 = (w_e - k_r * w_r) / k_s  # Willis
    a0, a1, a2 = mg_loss_coefficients(pt.mg1, w1)
    p1 = _mg_electric_kw(t1, w1, a0, a1, a2)
    c0, c1, c2 = d.mg2_loss_c0_kw, d.mg2_loss_c1_kw_per_nm, d.mg2_loss_c2_kw_per_nm2
    t2_nominal = f.ring_torque_net_nm - k_r * t_e
    # Only when nothing is feasible: MG2 to its envelope and the battery's limits; the rest is unmet.
    if _any(proj.infeasible):
        t2_min = np.maximum(
            -d.mg2_max_torque_nm, _mg_torque_for_power(f.battery_power_lo_kw - p1, w_r, c0, c1, c2)
        )
        t2_max = np.minimum(
            d.mg2_max_torque_nm, _mg_torque_for_power(f.battery_power_hi_kw - p1, w_r, c0, c1, c2)
        )
        t2 = np.where(proj.infeasible, np.minimum(np.maximum(t2_nominal, t2_min), t2_max), t2_nominal)
    else:
        t2 = t2_nominal
    residual = t2_nominal - t2  # > 0: traction not delivered, < 0: extra friction braking
    p2 = _mg_electric_kw(t2, w_r, c0, c1, c2)
    p_bat = p1 + p2
    current = battery_current_a(pt, p_bat)
    soc_next = soc_a - current * DT_S / bat.capacity_as  # eq. (3) with eq. (5)'s current
    # A step that ends on a SOC bound lands on it up to rounding; snap it there exactly (<= 1e-12), so
    # that the next step's battery bounds hit the cache of feasible_cache().
    soc_next = _where(np.abs(soc_next - bat.soc_max) <= _SOC_SNAP, bat.soc_max, soc_next, np.float64)
    soc_next = _where(np.abs(soc_next - bat.soc_min) <= _SOC_SNAP, bat.soc_min, soc_next, np.float64)
    friction_kw = (
        0.0 - 1e-3 * (f.friction_ring_torque_nm + np.minimum(residual, 0.0)) * w_r
    )  # 0.0 - : no -0.0
    unmet_kw = 1e-3 * np.maximum(residual, 0.0) * w_r
    fuel_kw = fuel * LHV_J_PER_G * 1e-3
    shape = np.broadcast(t_e, soc_a, requested, d.wheel_power_kw, w_r).shape

    def b(x: npt.NDArray[_S]) -> npt.NDArray[_S]:
        return x if x.shape == shape else np.broadcast_to(x, shape)

    return StepResult(
        engine_torque_requested_nm=b(requested),
        engine_torque_nm=b(t_e),
        engine_on=b(proj.engine_on),
        engine_speed_rad_per_s=b(w_e),
        engine_speed_rpm=b(w_e * RAD_PER_S_TO_RPM),
        engine_power_kw=b(p_e),
        engine_loss_kw=b(fuel_kw - p_e),
        fuel_rate_g_per_s=b(fuel),
        fuel_power_kw=b(fuel_kw),
        mg1_torque_nm=b(t1),
        mg1_speed_rad_per_s=b(w1),
        mg1_speed_rpm=b(w1 * RAD_PER_S_TO_RPM),
        mg1_power_kw=b(p1),
        mg1_loss_kw=b(p1 - 1e-3 * t1 * w1),
        mg2_torque_nm=b(t2),
        mg2_speed_rad_per_s=b(w_r),
        mg2_speed_rpm=b(w_r * RAD_PER_S_TO_RPM),
        mg2_power_kw=b(p2),
        mg2_loss_kw=b(p2 - 1e-3 * t2 * w_r),
        battery_power_kw=b(p_bat),
        battery_current_a=b(current),
        battery_chemical_power_kw=b(1e-3 * bat.open_circuit_voltage_v * current),
        battery_loss_kw=b(1e-3 * bat.internal_resistance_ohm * current * current),
        wheel_power_kw=b(np.asarray(d.wheel_power_kw)),
        friction_brake_power_kw=b(friction_kw),
        unmet_power_kw=b(unmet_kw),
        soc=b(soc_a),
        soc_next=b(soc_next),
        binding_constraint=b(proj.binding_constraint),
    )


def reward_terms(
    fuel_rate_g_per_s: npt.ArrayLike, soc: npt.ArrayLike, soc_ref: float, weight: float
) -> RewardTerms:
    """Eq. (7) as a reward: ``-(fuel_rate * dt + weight * delta_SOC^2)``, delta_SOC = min(SOC - ref, 0).

    ``soc`` is the SOC the step ends with (``soc_next``): the penalty then scores the state the action
    produced, and the sum over an episode charges every visited SOC after the initial one.
    """
    fuel = np.asarray(fuel_rate_g_per_s, dtype=np.float64)
    delta = np.minimum(np.asarray(soc, dtype=np.float64) - soc_ref, 0.0)  # eq. (7): 0 when SOC >= ref
    reward_fuel = -fuel * DT_S
    reward_soc = -weight * delta * delta * DT_S
    return RewardTerms(reward_fuel + reward_soc, reward_fuel, reward_soc)
