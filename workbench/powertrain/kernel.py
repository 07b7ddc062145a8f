"""The model's per-state arithmetic as compiled scalar code (numba), shared by the env, the DP and the API.

:mod:`workbench.powertrain.model` documents the model (conventions, the OOL rule, braking, projection);
this module is where its state-dependent part is computed: battery power bounds (eq. (9) via eq. (5)),
the feasible engine-torque interval with the battery-limited bounds solved by the secant method, the
projection, and the step (powers, torques, speeds, eq. (5)'s SOC update, eq. (7)'s reward). Each state is
computed on its own by the same scalar code, so a value does not depend on the batch it is in: N envs
stepped together equal N single envs bit for bit, and the DP sees exactly what the env applies.

Why compiled: the vectorised numpy form of the same chain made about 60 numpy calls per step, whose
per-call overhead bounded the single env at ~10k steps/s, and the secant solve of the battery-limited
bound cost the batched env half its time. One scalar loop does it in a few microseconds.

Only +, -, *, /, sqrt, comparisons and numpy's own linear interpolation rule are used, in the order of
the model's pure-numpy expressions (no fast-math, so no reassociation or fused multiply-add), and the
outputs reproduce that form's pinned values (``tests/test_powertrain_regression.py``).

Packing (see :func:`kernel_tables`): the powertrain's scalars in one float64 vector (indices ``S_*``),
its 1-D tables as arrays, and a cycle's demand as a float64 matrix, a row per step with columns ``D_*``
(booleans as 0/1).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple, TypeVar, cast

import numba
import numpy as np
import numpy.typing as npt

from workbench.powertrain.maps import LHV_J_PER_G, FloatArray
from workbench.powertrain.params import Powertrain

# Scalars of the powertrain (indices into KernelTables.scalars).
S_K_S, S_K_R, S_T_TOP, S_P_TOP, S_MG1_MIN_ENVELOPE = 0, 1, 2, 3, 4
S_V_OC, S_R0, S_CAP_AS, S_I_MIN, S_I_MAX = 5, 6, 7, 8, 9
S_P_MIN, S_P_MAX, S_SOC_MIN, S_SOC_MAX = 10, 11, 12, 13
S_OOL_T_SCALE, S_OOL_P_SCALE, S_MG1_SCALE = 14, 15, 16  # buckets per unit of each table's x
N_SCALARS = 17

# Columns of a packed demand matrix, one row per state: the cycle-only quantities the kernel reads.
D_RING_SPEED, D_RING_TORQUE, D_MG2_MAX_TORQUE, D_C0, D_C1, D_C2 = 0, 1, 2, 3, 4, 5
D_MG2_OVERSPEED, D_MG1_OFF_LOSS, D_MG1_OFF_OVERSPEED, D_TORQUE_LO, D_TORQUE_HI, D_WHEEL_POWER = (
    6,
    7,
    8,
    9,
    10,
    11,
)
DEMAND_ROWS = (
    "ring_speed_rad_per_s",
    "ring_torque_nm",
    "mg2_max_torque_nm",
    "mg2_loss_c0_kw",
    "mg2_loss_c1_kw_per_nm",
    "mg2_loss_c2_kw_per_nm2",
    "mg2_overspeed",
    "mg1_off_loss_kw",
    "mg1_off_overspeed",
    "torque_lo_mg1_speed_nm",
    "torque_hi_mg1_speed_nm",
    "wheel_power_kw",
)

# Columns of the float output of a feasibility evaluation (one row per state).
F_LO, F_HI, F_RELAXED, F_FRICTION, F_RING_NET, F_P_LO, F_P_HI = 0, 1, 2, 3, 4, 5, 6
N_FEASIBLE_FLOATS = 7
# Columns of its int8 output: codes, then the two booleans.
FI_LO_CODE, FI_HI_CODE, FI_OFF_CODE, FI_B_LO_CODE, FI_B_HI_CODE, FI_ON_OK, FI_OFF_OK = 0, 1, 2, 3, 4, 5, 6
N_FEASIBLE_INTS = 7

# Columns of the float output of a step (a row per state): StepResult's float fields, then eq. (7)'s terms.
STEP_FLOAT_FIELDS = (
    "engine_torque_requested_nm",
    "engine_torque_nm",
    "engine_speed_rad_per_s",
    "engine_speed_rpm",
    "engine_power_kw",
    "engine_loss_kw",
    "fuel_rate_g_per_s",
    "fuel_power_kw",
    "mg1_torque_nm",
    "mg1_speed_rad_per_s",
    "mg1_speed_rpm",
    "mg1_power_kw",
    "mg1_loss_kw",
    "mg2_torque_nm",
    "mg2_speed_rad_per_s",
    "mg2_speed_rpm",
    "mg2_power_kw",
    "mg2_loss_kw",
    "battery_power_kw",
    "battery_current_a",
    "battery_chemical_power_kw",
    "battery_loss_kw",
    "wheel_power_kw",
    "friction_brake_power_kw",
    "unmet_power_kw",
    "soc",
    "soc_next",
)
REWARD_FIELDS = ("reward", "reward_fuel", "reward_soc")
N_STEP_FLOATS = len(STEP_FLOAT_FIELDS)
# The column of each field, named after it (the kernel writes through these; a test checks that they
# cover STEP_FLOAT_FIELDS once each).
_O = {name: i for i, name in enumerate(STEP_FLOAT_FIELDS)}
O_ENGINE_TORQUE_REQUESTED = _O["engine_torque_requested_nm"]
O_ENGINE_TORQUE = _O["engine_torque_nm"]
O_ENGINE_SPEED = _O["engine_speed_rad_per_s"]
O_ENGINE_SPEED_RPM = _O["engine_speed_rpm"]
O_ENGINE_POWER = _O["engine_power_kw"]
O_ENGINE_LOSS = _O["engine_loss_kw"]
O_FUEL = _O["fuel_rate_g_per_s"]
O_FUEL_POWER = _O["fuel_power_kw"]
O_MG1_TORQUE = _O["mg1_torque_nm"]
O_MG1_SPEED = _O["mg1_speed_rad_per_s"]
O_MG1_SPEED_RPM = _O["mg1_speed_rpm"]
O_MG1_POWER = _O["mg1_power_kw"]
O_MG1_LOSS = _O["mg1_loss_kw"]
O_MG2_TORQUE = _O["mg2_torque_nm"]
O_MG2_SPEED = _O["mg2_speed_rad_per_s"]
O_MG2_SPEED_RPM = _O["mg2_speed_rpm"]
O_MG2_POWER = _O["mg2_power_kw"]
O_MG2_LOSS = _O["mg2_loss_kw"]
O_BATTERY_POWER = _O["battery_power_kw"]
O_BATTERY_CURRENT = _O["battery_current_a"]
O_BATTERY_CHEMICAL_POWER = _O["battery_chemical_power_kw"]
O_BATTERY_LOSS = _O["battery_loss_kw"]
O_WHEEL_POWER = _O["wheel_power_kw"]
O_FRICTION_BRAKE_POWER = _O["friction_brake_power_kw"]
O_UNMET_POWER = _O["unmet_power_kw"]
O_SOC = _O["soc"]
O_SOC_NEXT = _O["soc_next"]
O_REWARD = N_STEP_FLOATS  # then REWARD_FIELDS in order
N_ADVANCE_FLOATS = N_STEP_FLOATS + len(REWARD_FIELDS)

# The model's constants, compile-time literals for the compiled code (model.py re-exports them).
DT_S = 1.0
RAD_PER_S_TO_RPM = 30.0 / math.pi
BATTERY_TOLERANCE_KW = 1e-6
SECANT_ITERATIONS = 3
SECANT_MAX_ITERATIONS = 12
SECANT_TOLERANCE_KW = 1e-9
SOC_SNAP = 1e-12
LHV = LHV_J_PER_G
# Binding-constraint codes (int8): the constraint on which the applied torque sits after projection.
# A code is the index of its name in CONSTRAINT_NAMES (the name of the constant, lower case).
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
_CODE = {name: code for code, name in enumerate(CONSTRAINT_NAMES)}
NONE = _CODE["none"]  # the request was feasible and applied as is
ENGINE_TORQUE = _CODE["engine_torque"]  # top of the engine's OOL / action range
MG1_SPEED = _CODE["mg1_speed"]  # MG1 speed limit (Willis), incl. engine-off at high vehicle speed
MG1_TORQUE = _CODE["mg1_torque"]  # MG1 torque envelope (reaction torque k_s T_e)
MG2_TORQUE = _CODE["mg2_torque"]  # MG2 torque/power envelope
MG2_SPEED = _CODE["mg2_speed"]  # MG2 (ring) overspeed: the cycle is too fast for the powertrain
BATTERY_POWER = _CODE["battery_power"]  # battery terminal power limit
BATTERY_CURRENT = _CODE["battery_current"]  # battery current limit
SOC_BOUND = _CODE["soc_bound"]  # SOC would leave [soc_min, soc_max] within the step
ENGINE_ON_INFEASIBLE = _CODE["engine_on_infeasible"]  # engine-on interval empty, engine switched off
INFEASIBLE = _CODE["infeasible"]  # nothing feasible; see workbench.powertrain.model

_F = TypeVar("_F", bound=Callable[..., Any])


def _jit(fn: _F) -> _F:
    """Compile ``fn`` with numba (cached on disk, no GIL, numpy's error model); typed as ``fn`` for mypy."""
    return cast(_F, numba.njit(cache=True, nogil=True, error_model="numpy")(fn))


IndexArray = npt.NDArray[np.int64]


class KernelTables(NamedTuple):
    """A powertrain packed for the kernel: scalars, the OOL over torque (rows OOL_*), MG1's loss
    coefficients over speed (rows MG1_*), and a bucket index of each table searched (see :func:`locate`)."""

    scalars: FloatArray
    ool: FloatArray
    ool_torque_index: npt.NDArray[np.int64]
    ool_power_index: npt.NDArray[np.int64]
    mg1: FloatArray
    mg1_speed_index: npt.NDArray[np.int64]


# Rows of the OOL table: the nodes, then the segment slopes numpy's interp uses (precomputed, as
# numpy does for long inputs: the same quotient, so the same values).
OOL_TORQUE, OOL_SPEED, OOL_FUEL, OOL_POWER = 0, 1, 2, 3
OOL_SPEED_SLOPE, OOL_FUEL_SLOPE, OOL_TORQUE_PER_POWER_SLOPE = 4, 5, 6  # over torque, torque, power
MG1_SPEED_ROW, MG1_C0, MG1_C1, MG1_C2 = 0, 1, 2, 3
MG1_C0_SLOPE, MG1_C1_SLOPE, MG1_C2_SLOPE = 4, 5, 6  # over speed
BUCKETS_PER_NODE = 4

_TABLES: weakref.WeakKeyDictionary[Powertrain, KernelTables] = weakref.WeakKeyDictionary()


def _slopes(xp: FloatArray, fp: FloatArray) -> FloatArray:
    """Segment slopes ``(fp[j+1] - fp[j]) / (xp[j+1] - xp[j])`` (padded with 0 to the table's length)."""
    out = np.zeros(xp.size)
    out[:-1] = (fp[1:] - fp[:-1]) / (xp[1:] - xp[:-1])
    return out


def bucket_index(xp: FloatArray) -> npt.NDArray[np.int64]:
    """Start nodes of :func:`locate`: for ``m`` equal buckets over ``[xp[0], xp[-1]]``, the last node at or
    below each bucket's left edge. Any values give exact results (``locate`` walks to the right node);
    these make the walk a step or two."""
    m = BUCKETS_PER_NODE * xp.size
    edges = xp[0] + (xp[-1] - xp[0]) * np.arange(m + 1) / m
    starts: IndexArray = np.clip(np.searchsorted(xp, edges, side="right") - 1, 0, xp.size - 1).astype(
        np.int64
    )
    return starts


def kernel_tables(pt: Powertrain) -> KernelTables:
    """The packed form of ``pt`` (built once per powertrain object)."""
    cached = _TABLES.get(pt)
    if cached is not None:
        return cached
    b = pt.params.battery
    ool = pt.ool
    scalars = np.zeros(N_SCALARS)
    scalars[S_K_S] = pt.params.gear.sun_share
    scalars[S_K_R] = pt.params.gear.ring_share
    scalars[S_T_TOP] = pt.engine_max_torque_nm
    scalars[S_P_TOP] = float(np.interp(pt.engine_max_torque_nm, ool.torque_nm, ool.power_kw))
    scalars[S_MG1_MIN_ENVELOPE] = pt.mg1.min_envelope_torque_nm
    scalars[S_V_OC] = b.open_circuit_voltage_v
    scalars[S_R0] = b.internal_resistance_ohm
    scalars[S_CAP_AS] = b.capacity_as
    scalars[S_I_MIN], scalars[S_I_MAX] = b.current_min_a, b.current_max_a
    scalars[S_P_MIN], scalars[S_P_MAX] = b.power_min_kw, b.power_max_kw
    scalars[S_SOC_MIN], scalars[S_SOC_MAX] = b.soc_min, b.soc_max
    t, w, fuel, p = (
        np.asarray(x, dtype=np.float64)
        for x in (ool.torque_nm, ool.speed_rad_per_s, ool.fuel_rate_g_per_s, ool.power_kw)
    )
    ool_rows = np.ascontiguousarray(np.stack([t, w, fuel, p, _slopes(t, w), _slopes(t, fuel), _slopes(p, t)]))
    mg1 = pt.mg1
    ws, c0, c1, c2 = (
        np.asarray(x, dtype=np.float64)
        for x in (mg1.speed_rad_per_s, mg1.loss_c0_kw, mg1.loss_c1_kw_per_nm, mg1.loss_c2_kw_per_nm2)
    )
    mg1_rows = np.ascontiguousarray(
        np.stack([ws, c0, c1, c2, _slopes(ws, c0), _slopes(ws, c1), _slopes(ws, c2)])
    )
    for row, xp in ((S_OOL_T_SCALE, t), (S_OOL_P_SCALE, p), (S_MG1_SCALE, ws)):
        span = float(xp[-1] - xp[0])
        scalars[row] = BUCKETS_PER_NODE * xp.size / span if span > 0.0 else 0.0
    tables = KernelTables(
        scalars,
        ool_rows,
        bucket_index(ool_rows[OOL_TORQUE]),
        bucket_index(ool_rows[OOL_POWER]),
        mg1_rows,
        bucket_index(mg1_rows[MG1_SPEED_ROW]),
    )
    _TABLES[pt] = tables
    return tables


# --------------------------------------------------------------------------------------------------
# Scalar building blocks
# --------------------------------------------------------------------------------------------------


@_jit
def fmax(a: float, b: float) -> float:
    """``np.maximum`` of two floats (a NaN propagates)."""
    return a if (a >= b or a != a) else b


@_jit
def fmin(a: float, b: float) -> float:
    """``np.minimum`` of two floats (a NaN propagates)."""
    return a if (a <= b or a != a) else b


@_jit
def locate(x: float, xp: FloatArray, starts: IndexArray, scale: float) -> int:
    """The node of ``x`` by numpy's interp rule: -1 below ``xp[0]``, ``n`` above ``xp[n-1]``, -2 for NaN,
    else the largest ``j`` with ``xp[j] <= x``. Starts at the bucket ``(x - xp[0]) * scale`` of
    :func:`bucket_index`, then walks to the node (exact whatever the bucket)."""
    n = xp.size
    if x != x:
        return -2
    if x < xp[0]:
        return -1
    if x > xp[n - 1]:
        return n
    m = starts.size - 1
    b = int((x - xp[0]) * scale)
    j = int(starts[min(max(b, 0), m)])
    while j > 0 and xp[j] > x:
        j -= 1
    while j + 1 < n and xp[j + 1] <= x:
        j += 1
    return j


@_jit
def interp_at(j: int, x: float, xp: FloatArray, fp: FloatArray, slopes: FloatArray) -> float:
    """``np.interp(x, xp, fp)`` given ``j = locate(x, xp, ...)`` and the segment slopes of (xp, fp)."""
    n = xp.size
    if j == -2:
        return x
    if j < 0:
        return float(fp[0])
    if j >= n:
        return float(fp[n - 1])
    if j == n - 1 or xp[j] == x:
        return float(fp[j])
    slope = float(slopes[j])
    y: float = slope * (x - xp[j]) + fp[j]
    if y != y:  # numpy: if NaN in one direction, try the other
        y = slope * (x - xp[j + 1]) + fp[j + 1]
        if y != y and fp[j] == fp[j + 1]:
            y = float(fp[j])
    return y


@_jit
def mg1_electric_kw(sc: FloatArray, m1: FloatArray, m1i: IndexArray, torque: float, speed: float) -> float:
    """MG1's electrical power at (torque, speed): its loss coefficients interpolated at |speed|."""
    aw = abs(speed)
    w = m1[MG1_SPEED_ROW]
    j = locate(aw, w, m1i, sc[S_MG1_SCALE])
    c0 = interp_at(j, aw, w, m1[MG1_C0], m1[MG1_C0_SLOPE])
    c1 = interp_at(j, aw, w, m1[MG1_C1], m1[MG1_C1_SLOPE])
    c2 = interp_at(j, aw, w, m1[MG1_C2], m1[MG1_C2_SLOPE])
    return mg_electric_kw(torque, speed, c0, c1, c2)


@_jit
def mg_electric_kw(torque: float, speed: float, c0: float, c1: float, c2: float) -> float:
    """Electrical power = mechanical + loss (kW); the loss is ``c0 + c1 T + c2 T^2``."""
    return 1e-3 * torque * speed + c0 + (c1 + c2 * torque) * torque


@_jit
def mg_torque_for_power(target_kw: float, speed: float, c0: float, c1: float, c2: float) -> float:
    """Largest torque whose electrical power is ``target_kw`` (the vertex if the target is below it)."""
    b = 1e-3 * speed + c1
    c = c0 - target_kw
    disc = b * b - 4.0 * c2 * c
    if disc >= 0.0:
        root = math.sqrt(disc)
        if b > 0.0:
            return -2.0 * c / (b + root)  # cancellation-free form of the larger root
        return (root - b) / (2.0 * c2)
    return -b / (2.0 * c2)


@_jit
def battery_current_from_power_a(v_oc: float, r0: float, power_kw: float) -> float:
    """Battery current at terminal power ``power_kw``, eqs. (4)-(5): ``(V - sqrt(V^2 - 4 r P)) / (2 r)``,
    in the cancellation-free form ``2 P / (V + sqrt(V^2 - 4 r P))``."""
    p_w = power_kw * 1e3
    return 2.0 * p_w / (v_oc + math.sqrt(fmax(v_oc * v_oc - 4.0 * r0 * p_w, 0.0)))


@_jit
def battery_power_from_current_kw(v_oc: float, r0: float, current_a: float) -> float:
    """Terminal power at ``current_a``, eq. (4): ``V I - r I^2`` in kW (the inverse of eq. (5))."""
    return 1e-3 * (v_oc * current_a - r0 * current_a * current_a)


@_jit
def battery_bounds_for_currents(
    sc: FloatArray, i_soc_lo: float, i_soc_hi: float
) -> tuple[float, float, int, int]:
    """(P_lo, P_hi, lo_code, hi_code) from the power and current limits and the currents (A) at which the
    step ends on ``soc_max`` (``i_soc_lo`` <= 0) and ``soc_min`` (``i_soc_hi``), eq. (9)."""
    v, r = sc[S_V_OC], sc[S_R0]
    i_hi = fmin(sc[S_I_MAX], i_soc_hi)
    i_lo = fmax(sc[S_I_MIN], i_soc_lo)
    p_hi_i = battery_power_from_current_kw(v, r, i_hi)
    p_lo_i = battery_power_from_current_kw(v, r, i_lo)
    p_hi = fmin(sc[S_P_MAX], p_hi_i)
    p_lo = fmax(sc[S_P_MIN], p_lo_i)
    if sc[S_P_MAX] <= p_hi_i:
        hi_code = BATTERY_POWER
    elif i_soc_hi < sc[S_I_MAX]:
        hi_code = SOC_BOUND
    else:
        hi_code = BATTERY_CURRENT
    if sc[S_P_MIN] >= p_lo_i:
        lo_code = BATTERY_POWER
    elif i_soc_lo > sc[S_I_MIN]:
        lo_code = SOC_BOUND
    else:
        lo_code = BATTERY_CURRENT
    return p_lo, p_hi, lo_code, hi_code


@_jit
def battery_bounds(sc: FloatArray, soc: float) -> tuple[float, float, int, int]:
    """(P_lo, P_hi, lo_code, hi_code): terminal power bounds from power, current and SOC limits, eq. (9)."""
    i_soc_hi = (soc - sc[S_SOC_MIN]) * sc[S_CAP_AS] / DT_S  # discharge current that lands on soc_min
    i_soc_lo = (soc - sc[S_SOC_MAX]) * sc[S_CAP_AS] / DT_S  # charge current (<= 0) that lands on soc_max
    return battery_bounds_for_currents(sc, i_soc_lo, i_soc_hi)


@_jit
def nominal_battery_bounds(sc: FloatArray) -> tuple[float, float, int, int]:
    """:func:`battery_bounds` away from the SOC limits: the power and current limits only."""
    return battery_bounds_for_currents(sc, -math.inf, math.inf)


@_jit
def soc_penalty(soc: float, soc_ref: float, weight: float) -> float:
    """Eq. (7)'s SOC term ``weight * min(soc - soc_ref, 0)^2`` (0 when SOC >= ref)."""
    delta = fmin(soc - soc_ref, 0.0)
    return weight * delta * delta


@_jit
def reward(
    fuel_rate_g_per_s: float, soc_next: float, soc_ref: float, weight: float
) -> tuple[float, float, float]:
    """Eq. (7) as a reward, (reward, reward_fuel, reward_soc): ``-(fuel rate * dt + soc_penalty * dt)``."""
    reward_fuel = -fuel_rate_g_per_s * DT_S
    reward_soc = -soc_penalty(soc_next, soc_ref, weight) * DT_S
    return reward_fuel + reward_soc, reward_fuel, reward_soc


@_jit
def cache_hit(p_lo: float, p_hi: float, cache_p_lo: FloatArray, cache_p_hi: FloatArray) -> int:
    """The first cache ``c`` whose battery bounds ``(cache_p_lo[c], cache_p_hi[c])`` equal the state's, or -1.

    The SOC enters the feasibility only through these bounds, so such a state takes cache ``c``'s entry.
    """
    for c in range(cache_p_lo.size):
        if p_lo == cache_p_lo[c] and p_hi == cache_p_hi[c]:
            return c
    return -1


@_jit
def engine_on_battery_power(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    d: FloatArray,
    torque: float,
    ring_net: float,
) -> float:
    """Battery power (kW) with the engine on the OOL at ``torque`` (the same formulas as the step)."""
    k_s, k_r = sc[S_K_S], sc[S_K_R]
    t_tab = ool[OOL_TORQUE]
    w_e = interp_at(
        locate(torque, t_tab, oti, sc[S_OOL_T_SCALE]), torque, t_tab, ool[OOL_SPEED], ool[OOL_SPEED_SLOPE]
    )
    w_r = d[D_RING_SPEED]
    w1 = (w_e - k_r * w_r) / k_s
    p1 = mg1_electric_kw(sc, m1, m1i, -k_s * torque, w1)
    return p1 + mg_electric_kw(ring_net - k_r * torque, w_r, d[D_C0], d[D_C1], d[D_C2])


@_jit
def ool_torque_for_power(sc: FloatArray, ool: FloatArray, opi: IndexArray, power_kw: float) -> float:
    """Engine torque on the OOL at engine power ``power_kw`` (capped at the engine's top torque)."""
    p_tab = ool[OOL_POWER]
    j = locate(power_kw, p_tab, opi, sc[S_OOL_P_SCALE])
    return fmin(interp_at(j, power_kw, p_tab, ool[OOL_TORQUE], ool[OOL_TORQUE_PER_POWER_SLOPE]), sc[S_T_TOP])


@_jit
def solve_battery_limited_torque(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    opi: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    d: FloatArray,
    ring_net: float,
    target_kw: float,
) -> tuple[float, float]:
    """Engine torque at which the battery power meets ``target_kw``, and the residual P_bat - target.

    Secant method in engine power ``P_e`` (torque from the OOL), where the battery power falls with
    slope close to -1: from the lossless guess, one step of slope -1, then secant steps, clamped to the
    OOL's power range; :data:`SECANT_ITERATIONS` always, then more while unsolved.
    """
    p_top = sc[S_P_TOP]
    x0 = fmin(fmax(1e-3 * ring_net * d[D_RING_SPEED] - target_kw, 0.0), p_top)
    t0 = ool_torque_for_power(sc, ool, opi, x0)
    g0 = engine_on_battery_power(sc, ool, oti, m1, m1i, d, t0, ring_net) - target_kw
    x1 = fmin(fmax(x0 + g0, 0.0), p_top)
    t1 = ool_torque_for_power(sc, ool, opi, x1)
    g1 = engine_on_battery_power(sc, ool, oti, m1, m1i, d, t1, ring_net) - target_kw
    for i in range(SECANT_MAX_ITERATIONS):
        if i >= SECANT_ITERATIONS and not (abs(g1) > SECANT_TOLERANCE_KW and x1 > 0.0 and x1 < p_top):
            break
        dx = x1 - x0
        dg = g1 - g0
        slope = dg / dx if dx * dg < 0.0 else -1.0  # a falling secant; otherwise slope -1
        x_new = fmin(fmax(x1 - g1 / slope, 0.0), p_top)
        x0, g0 = x1, g1
        x1 = x_new
        t1 = ool_torque_for_power(sc, ool, opi, x1)
        g1 = engine_on_battery_power(sc, ool, oti, m1, m1i, d, t1, ring_net) - target_kw
    return t1, g1


@_jit
def feasible(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    opi: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    d: FloatArray,
    p_lo: float,
    p_hi: float,
    b_lo_code: int,
    b_hi_code: int,
    out_f: FloatArray,
    out_i: npt.NDArray[np.int8],
) -> None:
    """The feasible engine torque of one state given its battery bounds, into ``out_f`` / ``out_i``.

    Rows ``F_*`` and ``FI_*``; see :func:`workbench.powertrain.feasible_engine_torque` for the rules.
    """
    k_s, k_r = sc[S_K_S], sc[S_K_R]
    w_r = d[D_RING_SPEED]
    c0, c1, c2 = d[D_C0], d[D_C1], d[D_C2]
    t2_max = d[D_MG2_MAX_TORQUE]
    ring = d[D_RING_TORQUE]
    mg2_over = d[D_MG2_OVERSPEED] != 0.0

    # Regenerative braking split (engine off): most negative MG2 torque the envelope, the loss-optimal
    # vertex and the battery's charge limit allow; friction takes the rest of a braking demand.
    t2_batt = mg_torque_for_power(p_lo - d[D_MG1_OFF_LOSS], w_r, c0, c1, c2)
    t2_floor = fmin(fmax(-t2_max, t2_batt), 0.0)
    if ring < 0.0:
        t2_off = fmax(ring, t2_floor)
        friction = ring - t2_off
    else:
        t2_off = ring
        friction = 0.0
    ring_net = ring - friction

    # Engine off: MG1 spins unloaded, MG2 takes the net ring torque.
    p_off = mg_electric_kw(t2_off, w_r, c0, c1, c2) + d[D_MG1_OFF_LOSS]
    off_code = NONE
    if p_off < p_lo - BATTERY_TOLERANCE_KW:
        off_code = b_lo_code
    if p_off > p_hi + BATTERY_TOLERANCE_KW:
        off_code = b_hi_code
    if abs(t2_off) > t2_max:
        off_code = MG2_TORQUE
    if d[D_MG1_OFF_OVERSPEED] != 0.0:
        off_code = MG1_SPEED
    if mg2_over:
        off_code = MG2_SPEED

    # Engine on: mechanical bounds, then the battery's. P_bat falls with engine torque, so
    # P_bat <= p_hi gives T >= t_a and P_bat >= p_lo gives T <= t_b.
    t_top = sc[S_T_TOP]
    t_mg2_lo = (ring_net - t2_max) / k_r
    t_mg2_hi = (ring_net + t2_max) / k_r
    t_mg1 = sc[S_MG1_MIN_ENVELOPE] / k_s
    t_a, g_a = solve_battery_limited_torque(sc, ool, oti, opi, m1, m1i, d, ring_net, p_hi)
    t_b, g_b = solve_battery_limited_torque(sc, ool, oti, opi, m1, m1i, d, ring_net, p_lo)
    if not g_a <= BATTERY_TOLERANCE_KW:
        t_a = math.inf
    if not g_b >= -BATTERY_TOLERANCE_KW:
        t_b = -math.inf

    t_lo_mg1 = d[D_TORQUE_LO]
    lo = fmax(t_lo_mg1, 0.0)
    lo_code = MG1_SPEED if t_lo_mg1 > 0.0 else NONE
    if t_mg2_lo > lo:
        lo_code = MG2_TORQUE
    lo = fmax(lo, t_mg2_lo)
    if t_a > lo:
        lo_code = b_hi_code
    lo = fmax(lo, t_a)
    t_hi_mg1 = d[D_TORQUE_HI]
    hi = fmin(t_hi_mg1, t_top)
    hi_code = MG1_SPEED if t_hi_mg1 < t_top else ENGINE_TORQUE
    if t_mg1 < hi:
        hi_code = MG1_TORQUE
    mech_hi = fmin(hi, t_mg1)
    if t_mg2_hi < mech_hi:
        hi_code = MG2_TORQUE
    hi = fmin(mech_hi, t_mg2_hi)
    if t_b < hi:
        hi_code = b_lo_code
    hi = fmin(hi, t_b)
    on_ok = lo <= hi and not mg2_over
    mech_lo = fmax(t_lo_mg1, 0.0)
    relaxed = fmin(fmax(t_mg2_hi, mech_lo), fmax(mech_hi, mech_lo))  # np.clip

    out_f[F_LO] = lo if on_ok else math.nan
    out_f[F_HI] = hi if on_ok else math.nan
    out_f[F_RELAXED] = relaxed
    out_f[F_FRICTION] = friction
    out_f[F_RING_NET] = ring_net
    out_f[F_P_LO] = p_lo
    out_f[F_P_HI] = p_hi
    out_i[FI_LO_CODE] = lo_code
    out_i[FI_HI_CODE] = hi_code
    out_i[FI_OFF_CODE] = off_code
    out_i[FI_B_LO_CODE] = b_lo_code
    out_i[FI_B_HI_CODE] = b_hi_code
    out_i[FI_ON_OK] = 1 if on_ok else 0
    out_i[FI_OFF_OK] = 1 if off_code == NONE else 0


@_jit
def project(
    t_top: float, f: FloatArray, fi: npt.NDArray[np.int8], requested: float
) -> tuple[float, bool, int, bool]:
    """(applied torque, engine on, binding code, infeasible): the request moved onto the feasible set.

    See :func:`workbench.powertrain.project_engine_torque` for the rule.
    """
    r = fmin(fmax(requested, 0.0), t_top)
    on_ok = fi[FI_ON_OK] != 0
    off_ok = fi[FI_OFF_OK] != 0
    lo = f[F_LO] if on_ok else 0.0
    hi = f[F_HI] if on_ok else 0.0
    c_on = fmin(fmax(r, lo), hi)
    dist_on = abs(c_on - r)
    want_on = r > 0.0
    use_on = on_ok and ((not off_ok) or (want_on and dist_on <= r))
    use_off = (not use_on) and off_ok
    infeasible = (not on_ok) and (not off_ok)
    if use_on:
        torque = c_on
    elif use_off:
        torque = 0.0
    else:
        torque = f[F_RELAXED]
    if c_on < r:
        code = int(fi[FI_HI_CODE])
    elif c_on > r:
        code = int(fi[FI_LO_CODE])
    else:
        code = NONE
    if use_on and not want_on:
        code = int(fi[FI_LO_CODE]) if lo > 0.0 else int(fi[FI_OFF_CODE])
    if use_off:
        code = ENGINE_ON_INFEASIBLE if want_on else NONE
    if infeasible:
        code = INFEASIBLE
    return torque, not use_off, code, infeasible


@_jit
def step_one(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    d: FloatArray,
    f: FloatArray,
    fi: npt.NDArray[np.int8],
    soc: float,
    requested: float,
    out: FloatArray,
) -> tuple[bool, int]:
    """One 1 s step of one state with its feasibility ``f``/``fi``: STEP_FLOAT_FIELDS into ``out``.

    Returns (engine on, binding code). ``soc_next`` follows eq. (5) over the step.
    """
    k_s, k_r = sc[S_K_S], sc[S_K_R]
    t_e, engine_on, code, infeasible = project(sc[S_T_TOP], f, fi, requested)
    if engine_on:
        t_tab = ool[OOL_TORQUE]
        j = locate(t_e, t_tab, oti, sc[S_OOL_T_SCALE])
        w_e = interp_at(j, t_e, t_tab, ool[OOL_SPEED], ool[OOL_SPEED_SLOPE])
        fuel = interp_at(j, t_e, t_tab, ool[OOL_FUEL], ool[OOL_FUEL_SLOPE])
    else:
        w_e = 0.0
        fuel = 0.0
    p_e = 1e-3 * t_e * w_e
    w_r = d[D_RING_SPEED]
    t1 = -k_s * t_e  # reaction torque of the sun
    w1 = (w_e - k_r * w_r) / k_s  # Willis
    p1 = mg1_electric_kw(sc, m1, m1i, t1, w1)
    c0, c1, c2 = d[D_C0], d[D_C1], d[D_C2]
    t2_nominal = f[F_RING_NET] - k_r * t_e
    if infeasible:  # MG2 to its envelope and the battery's limits; the rest is unmet
        t2_env = d[D_MG2_MAX_TORQUE]
        t2_min = fmax(-t2_env, mg_torque_for_power(f[F_P_LO] - p1, w_r, c0, c1, c2))
        t2_max = fmin(t2_env, mg_torque_for_power(f[F_P_HI] - p1, w_r, c0, c1, c2))
        t2 = fmin(fmax(t2_nominal, t2_min), t2_max)
    else:
        t2 = t2_nominal
    residual = t2_nominal - t2  # > 0: traction not delivered, < 0: extra friction braking
    p2 = mg_electric_kw(t2, w_r, c0, c1, c2)
    p_bat = p1 + p2
    v, r0 = sc[S_V_OC], sc[S_R0]
    current = battery_current_from_power_a(v, r0, p_bat)
    soc_next = soc - current * DT_S / sc[S_CAP_AS]  # eq. (3) with eq. (5)'s current
    # A step that ends on a SOC bound lands on it up to rounding; snap it there exactly.
    if abs(soc_next - sc[S_SOC_MAX]) <= SOC_SNAP:
        soc_next = sc[S_SOC_MAX]
    if abs(soc_next - sc[S_SOC_MIN]) <= SOC_SNAP:
        soc_next = sc[S_SOC_MIN]
    fuel_kw = fuel * LHV * 1e-3
    out[O_ENGINE_TORQUE_REQUESTED] = requested
    out[O_ENGINE_TORQUE] = t_e
    out[O_ENGINE_SPEED] = w_e
    out[O_ENGINE_SPEED_RPM] = w_e * RAD_PER_S_TO_RPM
    out[O_ENGINE_POWER] = p_e
    out[O_ENGINE_LOSS] = fuel_kw - p_e
    out[O_FUEL] = fuel
    out[O_FUEL_POWER] = fuel_kw
    out[O_MG1_TORQUE] = t1
    out[O_MG1_SPEED] = w1
    out[O_MG1_SPEED_RPM] = w1 * RAD_PER_S_TO_RPM
    out[O_MG1_POWER] = p1
    out[O_MG1_LOSS] = p1 - 1e-3 * t1 * w1
    out[O_MG2_TORQUE] = t2
    out[O_MG2_SPEED] = w_r
    out[O_MG2_SPEED_RPM] = w_r * RAD_PER_S_TO_RPM
    out[O_MG2_POWER] = p2
    out[O_MG2_LOSS] = p2 - 1e-3 * t2 * w_r
    out[O_BATTERY_POWER] = p_bat
    out[O_BATTERY_CURRENT] = current
    out[O_BATTERY_CHEMICAL_POWER] = 1e-3 * v * current
    out[O_BATTERY_LOSS] = 1e-3 * r0 * current * current
    out[O_WHEEL_POWER] = d[D_WHEEL_POWER]
    out[O_FRICTION_BRAKE_POWER] = 0.0 - 1e-3 * (f[F_FRICTION] + fmin(residual, 0.0)) * w_r  # 0.0 - : no -0.0
    out[O_UNMET_POWER] = 1e-3 * fmax(residual, 0.0) * w_r
    out[O_SOC] = soc
    out[O_SOC_NEXT] = soc_next
    return engine_on, code


# --------------------------------------------------------------------------------------------------
# Array entry points (one loop over states; columns of the packed matrices)
# --------------------------------------------------------------------------------------------------


@_jit
def feasible_array(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    opi: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    demand: FloatArray,
    p_lo: FloatArray,
    p_hi: FloatArray,
    b_lo_code: npt.NDArray[np.int8],
    b_hi_code: npt.NDArray[np.int8],
    out_f: FloatArray,
    out_i: npt.NDArray[np.int8],
) -> None:
    """:func:`feasible` of every state ``k`` (row ``k`` of ``demand``) into row ``k`` of the outputs."""
    for k in range(demand.shape[0]):
        feasible(
            sc,
            ool,
            oti,
            opi,
            m1,
            m1i,
            demand[k],
            p_lo[k],
            p_hi[k],
            b_lo_code[k],
            b_hi_code[k],
            out_f[k],
            out_i[k],
        )


@_jit
def battery_bounds_array(
    sc: FloatArray, soc: FloatArray, out_f: FloatArray, out_i: npt.NDArray[np.int8]
) -> None:
    """:func:`battery_bounds` of every SOC: (P_lo, P_hi) into ``out_f``, (lo_code, hi_code) into ``out_i``."""
    for k in range(soc.size):
        p_lo, p_hi, lo_code, hi_code = battery_bounds(sc, soc[k])
        out_f[k, 0] = p_lo
        out_f[k, 1] = p_hi
        out_i[k, 0] = lo_code
        out_i[k, 1] = hi_code


@_jit
def battery_current_array(v_oc: float, r0: float, power_kw: FloatArray, out: FloatArray) -> None:
    """:func:`battery_current_from_power_a` of every power."""
    for k in range(power_kw.size):
        out[k] = battery_current_from_power_a(v_oc, r0, power_kw[k])


@_jit
def soc_penalty_array(soc: FloatArray, soc_ref: float, weight: float, out: FloatArray) -> None:
    """:func:`soc_penalty` of every SOC."""
    for k in range(soc.size):
        out[k] = soc_penalty(soc[k], soc_ref, weight)


@_jit
def reward_array(
    fuel_rate_g_per_s: FloatArray, soc_next: FloatArray, soc_ref: float, weight: float, out: FloatArray
) -> None:
    """:func:`reward` of every state: columns REWARD_FIELDS of ``out``."""
    for k in range(soc_next.size):
        out[k, 0], out[k, 1], out[k, 2] = reward(fuel_rate_g_per_s[k], soc_next[k], soc_ref, weight)


@_jit
def cache_hit_array(
    p_lo: FloatArray, p_hi: FloatArray, cache_p_lo: FloatArray, cache_p_hi: FloatArray, out: IndexArray
) -> None:
    """:func:`cache_hit` of every state ``k`` against column ``k`` of the caches' bounds ``(n_cache, n)``."""
    for k in range(p_lo.size):
        out[k] = cache_hit(p_lo[k], p_hi[k], cache_p_lo[:, k], cache_p_hi[:, k])


@_jit
def project_array(
    t_top: float,
    feas_f: FloatArray,
    feas_i: npt.NDArray[np.int8],
    requested: FloatArray,
    out_torque: FloatArray,
    out_on: npt.NDArray[np.bool_],
    out_code: npt.NDArray[np.int8],
    out_infeasible: npt.NDArray[np.bool_],
) -> None:
    """:func:`project` of every state."""
    for k in range(requested.size):
        torque, on, code, infeasible = project(t_top, feas_f[k], feas_i[k], requested[k])
        out_torque[k] = torque
        out_on[k] = on
        out_code[k] = code
        out_infeasible[k] = infeasible


@_jit
def step_array(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    demand: FloatArray,
    feas_f: FloatArray,
    feas_i: npt.NDArray[np.int8],
    soc: FloatArray,
    requested: FloatArray,
    out: FloatArray,
    out_on: npt.NDArray[np.bool_],
    out_code: npt.NDArray[np.int8],
) -> None:
    """:func:`step_one` of every state, given each state's feasibility (``feasible_array``'s output)."""
    for k in range(soc.size):
        on, code = step_one(
            sc, ool, oti, m1, m1i, demand[k], feas_f[k], feas_i[k], soc[k], requested[k], out[k]
        )
        out_on[k] = on
        out_code[k] = code


@_jit
def advance_array(
    sc: FloatArray,
    ool: FloatArray,
    oti: IndexArray,
    opi: IndexArray,
    m1: FloatArray,
    m1i: IndexArray,
    demand: FloatArray,
    cache_f: FloatArray,
    cache_i: npt.NDArray[np.int8],
    index: IndexArray,
    soc: FloatArray,
    requested: FloatArray,
    soc_ref: float,
    weight: float,
    out: FloatArray,
    out_on: npt.NDArray[np.bool_],
    out_code: npt.NDArray[np.int8],
) -> None:
    """The env's step of every state ``k``: demand row ``index[k]``, battery bounds, feasibility,
    projection, step and eq. (7)'s reward terms (columns ``O_REWARD``...) into row ``k`` of ``out``.

    ``cache_f[c, g]`` / ``cache_i[c, g]`` is the feasibility of demand row ``g`` at the battery bounds
    ``cache_f[c, 0, F_P_LO], cache_f[c, 0, F_P_HI]`` (the same for every row of cache ``c``): a state
    whose bounds equal a cache's takes that row (the first that matches), the others are solved.
    The cached rows were computed by :func:`feasible` from the same inputs, so the values are identical.
    """
    f = np.empty(N_FEASIBLE_FLOATS)
    fi = np.empty(N_FEASIBLE_INTS, dtype=np.int8)
    cache_p_lo = cache_f[:, 0, F_P_LO]
    cache_p_hi = cache_f[:, 0, F_P_HI]
    for k in range(soc.size):
        g = index[k]
        d = demand[g]
        s = soc[k]
        o = out[k]
        p_lo, p_hi, b_lo, b_hi = battery_bounds(sc, s)
        hit = cache_hit(p_lo, p_hi, cache_p_lo, cache_p_hi)
        if hit >= 0:
            f[:] = cache_f[hit, g]
            fi[:] = cache_i[hit, g]
        else:
            feasible(sc, ool, oti, opi, m1, m1i, d, p_lo, p_hi, b_lo, b_hi, f, fi)
        on, code = step_one(sc, ool, oti, m1, m1i, d, f, fi, s, requested[k], o)
        o[O_REWARD], o[O_REWARD + 1], o[O_REWARD + 2] = reward(o[O_FUEL], o[O_SOC_NEXT], soc_ref, weight)
        out_on[k] = on
        out_code[k] = code


def pack_demand(fields: Mapping[str, npt.ArrayLike], n: int) -> FloatArray:
    """A demand matrix (``n`` rows, columns DEMAND_ROWS) from fields that broadcast to ``(n,)``."""
    mat = np.empty((n, len(DEMAND_ROWS)))
    for col, name in enumerate(DEMAND_ROWS):
        mat[:, col] = np.broadcast_to(np.asarray(fields[name], dtype=np.float64), (n,))
    return mat
