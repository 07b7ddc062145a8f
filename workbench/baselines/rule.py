"""A charge-sustaining rule-based controller (thermostat with power split), the simplest sensible EMS.

Rules, per step, with hysteresis (the engine state is remembered between steps):

* The engine **starts** when the wheel power demand exceeds :data:`ENGINE_ON_POWER_KW` or the SOC is
  below ``soc_target`` (eq. (7) charges every step below SOC_ref); it **stops** when the demand is below
  :data:`ENGINE_OFF_POWER_KW` and the SOC is at or above ``soc_target``, and always when braking.
* When running, it delivers the demand plus a charging power proportional to the SOC deficit below
  ``soc_target + CHARGE_MARGIN``: ``P_e = P_req + clip(K_CHARGE_KW_PER_SOC (soc_target + CHARGE_MARGIN -
  soc), 0, MAX_CHARGE_POWER_KW)``, at least :data:`ENGINE_MIN_POWER_KW`, on the optimal operating line
  (OOL): the torque is the OOL's torque at power ``P_e``. The env projects the request onto the feasible
  set like any other action.

Thresholds, from the OOL of the generated 1NZ-FXE map (BSFC 225 g/kWh at best, 20-25 kW): 12 kW start
(229 g/kWh, within 2 % of the best), 6 kW stop (250 g/kWh, +11 %: below it the engine is worse than
electric drive), 8 kW minimum engine power (237 g/kWh, +5 %); the charging gain gives 10 kW at a 0.05
SOC deficit, capped at 10 kW (about half the battery's 21 kW rating).
"""

from __future__ import annotations

import numpy as np

from workbench.baselines._actions import ActionTable, Controller

ENGINE_ON_POWER_KW = 12.0
ENGINE_OFF_POWER_KW = 6.0
CHARGE_MARGIN = 0.02  # the running engine charges towards soc_target + this
ENGINE_MIN_POWER_KW = 8.0
K_CHARGE_KW_PER_SOC = 200.0
MAX_CHARGE_POWER_KW = 10.0


def rule_controller(table: ActionTable, soc_target: float) -> Controller:
    """The rule-based controller (module docstring) for the cycle of ``table``; keeps the engine state."""
    ool = table.pt.ool
    wheel_power_kw = np.asarray(table.demand.wheel_power_kw)
    state = {"on": False, "last_k": -1}

    def act(k: int, soc: float) -> float:
        if k <= state["last_k"]:  # a new episode: start with the engine off
            state["on"] = False
        state["last_k"] = k
        p_req = float(wheel_power_kw[k])
        on = bool(state["on"])
        if p_req <= 0.0:
            on = False
        elif not on and (p_req > ENGINE_ON_POWER_KW or soc < soc_target):
            on = True
        elif on and p_req < ENGINE_OFF_POWER_KW and soc >= soc_target:
            on = False
        state["on"] = on
        if not on:
            return 0.0
        charge_kw = min(
            max(K_CHARGE_KW_PER_SOC * (soc_target + CHARGE_MARGIN - soc), 0.0), MAX_CHARGE_POWER_KW
        )
        p_e = max(p_req + charge_kw, ENGINE_MIN_POWER_KW)
        return float(np.interp(p_e, ool.power_kw, ool.torque_nm))

    return act
