"""ECMS and adaptive ECMS: minimise the stage cost plus the equivalent fuel of battery energy, step by step.

At every step both pick, from the same candidate set as the DP (the torque grid as projected onto the
model's feasible set, :mod:`workbench.baselines._actions`), the action minimising

    J = stage_cost + s * E_bat / LHV,   E_bat = -(soc_next - soc) * Q_cap * V_oc   (J, chemical, eqs. (3)-(5))

where ``stage_cost`` is the DP objective's per-step cost (``fuel``: fuel in g; ``reward``: eq. (7),
fuel plus ``lambda min(soc_next - soc_ref, 0)^2``) and ``s`` the dimensionless equivalence factor.

* **ECMS** (offline, needs the whole cycle): one constant ``s`` per cycle, found by bisection so that the
  final SOC equals the target (the initial SOC, i.e. charge-sustaining).
* **A-ECMS** (online, no future knowledge): ``s = s0 + kp (soc_target - soc)`` from the current SOC only
  (the SOC-feedback form of Onori et al.), with the fixed constants :data:`AECMS_S0` and :data:`AECMS_KP`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import numpy.typing as npt

from workbench.baselines._actions import ActionTable, Controller
from workbench.baselines.dp import stage_penalty
from workbench.config import EnvConfig
from workbench.powertrain.maps import LHV_J_PER_G

FloatArray = npt.NDArray[np.float64]

ECMS_FACTOR_BRACKET = (2.0, 2.5)  # first interval of s (the factors found on the pool lie in 1.5-2.6)
ECMS_FACTOR_LIMITS = (0.0, 12.0)  # the interval is widened (by 0.25, 0.5, 1, ...) up to these when needed
ECMS_SOC_TOLERANCE = 1e-4  # bisection target: |final SOC - target| below this
ECMS_FACTOR_RESOLUTION = 1e-6  # or the bracket narrower than this (the final SOC jumps: discrete argmin)

# A-ECMS constants, fixed for every cycle (no tuning on the cycle driven):
# s0 = 2.45, the offline ECMS factor of the certification cycles udds, hwfet, us06, wltc3b with the fuel
# objective (2.40-2.50 on the paper vehicle; calibrated on standard cycles, not on the pool's real-world
# trips); kp = 30 per unit SOC (a 0.05 SOC deficit raises s by 1.5), within the usual A-ECMS range.
AECMS_S0 = 2.45
AECMS_KP = 30.0
AECMS_S_RANGE = (0.0, 12.0)


def battery_fuel_equivalent_g_per_soc(table: ActionTable) -> float:
    """Grams of fuel whose heating value equals one unit of SOC of chemical battery energy (Q V_oc)."""
    b = table.pt.params.battery
    return b.capacity_as * b.open_circuit_voltage_v / LHV_J_PER_G


def _choose(
    table: ActionTable, k: int, soc: float, factor: float, objective: str, env: EnvConfig, e_g: float
) -> tuple[float, float]:
    """(request Nm, soc_next) minimising the equivalent cost at step ``k`` from ``soc``."""
    requests, fuel, soc_next = table.evaluate(k, soc)
    cost = fuel + stage_penalty(objective, env, soc_next) - factor * e_g * (soc_next - soc)
    j = int(np.argmin(cost))
    return float(requests[j]), float(soc_next[j])


def ecms_controller(table: ActionTable, factor: float, objective: str, env: EnvConfig) -> Controller:
    """ECMS with the constant equivalence factor ``factor``."""
    e_g = battery_fuel_equivalent_g_per_soc(table)

    def act(k: int, soc: float) -> float:
        return _choose(table, k, soc, factor, objective, env, e_g)[0]

    return act


def aecms_factor(soc: float, soc_target: float, s0: float = AECMS_S0, kp: float = AECMS_KP) -> float:
    """The A-ECMS equivalence factor ``clip(s0 + kp (soc_target - soc), *AECMS_S_RANGE)``."""
    s_lo, s_hi = AECMS_S_RANGE
    return min(max(s0 + kp * (soc_target - soc), s_lo), s_hi)


def aecms_controller(
    table: ActionTable, objective: str, env: EnvConfig, s0: float = AECMS_S0, kp: float = AECMS_KP
) -> Controller:
    """A-ECMS towards ``env.initial_soc``: the factor from the current SOC only (online)."""
    e_g = battery_fuel_equivalent_g_per_soc(table)
    target = env.initial_soc

    def act(k: int, soc: float) -> float:
        return _choose(table, k, soc, aecms_factor(soc, target, s0, kp), objective, env, e_g)[0]

    return act


def ecms_final_soc(table: ActionTable, factor: float, objective: str, env: EnvConfig) -> float:
    """Final SOC of ECMS with ``factor`` by the model (the action table, exact off-nominal), no env."""
    e_g = battery_fuel_equivalent_g_per_soc(table)
    if objective == "fuel":  # SOC-independent cost: vectorised over the cycle while the SOC stays nominal
        j = np.argmin(table.fuel_g - factor * e_g * table.delta_soc, axis=1)
        path = env.initial_soc + np.cumsum(table.delta_soc[np.arange(table.n_steps), j])
        if np.all((path >= table.soc_nominal_lo) & (path <= table.soc_nominal_hi)):
            return float(path[-1])
    soc = env.initial_soc
    for k in range(table.n_steps):
        soc = _choose(table, k, soc, factor, objective, env, e_g)[1]
    return soc


@dataclasses.dataclass(frozen=True)
class EcmsTuning:
    """The bisection's factor, the final SOC it gives, iterations and whether the SOC tolerance was met."""

    factor: float
    final_soc: float
    iterations: int
    converged: bool


def tune_ecms(table: ActionTable, objective: str, env: EnvConfig) -> EcmsTuning:
    """Equivalence factor by bisection so that the final SOC meets the initial SOC.

    The final SOC rises with ``s`` but in steps (the argmin is discrete), so when no factor meets the
    target within :data:`ECMS_SOC_TOLERANCE`, the bisection ends at the jump and returns the bracket end
    whose final SOC is nearer the target (``converged`` False).
    """
    target = env.initial_soc
    (lo, hi), (lo_min, hi_max) = ECMS_FACTOR_BRACKET, ECMS_FACTOR_LIMITS
    f_lo = ecms_final_soc(table, lo, objective, env)
    f_hi = ecms_final_soc(table, hi, objective, env)
    # Widen step by step: a far end drives the SOC onto a bound, where every step is solved exactly (slow).
    widen = 0.25
    while f_lo >= target and lo > lo_min:
        hi, f_hi = lo, f_lo
        lo = max(lo - widen, lo_min)
        widen *= 2.0
        f_lo = ecms_final_soc(table, lo, objective, env)
    widen = 0.25
    while f_hi <= target and hi < hi_max:
        lo, f_lo = hi, f_hi
        hi = min(hi + widen, hi_max)
        widen *= 2.0
        f_hi = ecms_final_soc(table, hi, objective, env)
    if f_lo >= target:
        return EcmsTuning(lo, f_lo, 0, abs(f_lo - target) < ECMS_SOC_TOLERANCE)
    if f_hi <= target:
        return EcmsTuning(hi, f_hi, 0, abs(f_hi - target) < ECMS_SOC_TOLERANCE)
    it = 0
    while hi - lo > ECMS_FACTOR_RESOLUTION:
        it += 1
        mid = 0.5 * (lo + hi)
        f_mid = ecms_final_soc(table, mid, objective, env)
        if abs(f_mid - target) < ECMS_SOC_TOLERANCE:
            return EcmsTuning(mid, f_mid, it, True)
        if f_mid < target:
            lo, f_lo = mid, f_mid
        else:
            hi, f_hi = mid, f_mid
    if abs(f_lo - target) <= abs(f_hi - target):
        return EcmsTuning(lo, f_lo, it, abs(f_lo - target) < ECMS_SOC_TOLERANCE)
    return EcmsTuning(hi, f_hi, it, abs(f_hi - target) < ECMS_SOC_TOLERANCE)
