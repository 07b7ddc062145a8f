"""The power-split HEV model of the paper (section 2): pure, vectorised, one model for env and baselines.

Usage::

    pt = load_powertrain("paper")                      # workbench.data.vehicles: a vehicle file's powertrain
    demand = cycle_demand(pt, cycle.speed_m_per_s, cycle.accel_m_per_s2)   # once per cycle
    cache = feasible_cache(pt, demand)                 # optional per-cycle cache (3 Feasible)
    d_k = demand.take(k)                               # step k (or an index array for a batch)
    f = feasible_engine_torque(pt, d_k, soc, [c.take(k) for c in cache])  # interval [lo, hi], engine-off
    r = step(pt, d_k, soc, engine_torque_nm, feasible=f)                 # StepResult (projects first)
    terms = reward_terms(r.fuel_rate_g_per_s, r.soc_next, soc_ref=0.65, weight=1000.0)  # eq. (7)

The powertrain is built from frozen parameters and maps by :func:`build_powertrain`; vehicle files
(``data/vehicles/*.toml``) are read and validated by :mod:`workbench.data.vehicles`. See
:mod:`workbench.powertrain.model` for the conventions, the OOL rule, braking and the projection.
"""

from __future__ import annotations

from workbench.powertrain.kernel import BATTERY_TOLERANCE_KW, CONSTRAINT_NAMES, DT_S
from workbench.powertrain.maps import MapError, scale_engine_map, scale_motor_map, write_maps
from workbench.powertrain.model import (
    Demand,
    Feasible,
    Projection,
    RewardTerms,
    StepResult,
    battery_current_a,
    battery_power_bounds,
    cycle_demand,
    engine_fuel_rate_g_per_s,
    engine_ool,
    feasible_cache,
    feasible_engine_torque,
    nominal_feasible,
    project_engine_torque,
    reward_terms,
    road_load_force_n,
    soc_penalty,
    soc_rate_per_s,
    step,
    willis_mg1_speed_rad_per_s,
)
from workbench.powertrain.params import Powertrain, PowertrainParams, build_powertrain

__all__ = [
    "BATTERY_TOLERANCE_KW",
    "CONSTRAINT_NAMES",
    "DT_S",
    "Demand",
    "Feasible",
    "MapError",
    "Powertrain",
    "PowertrainParams",
    "Projection",
    "RewardTerms",
    "StepResult",
    "battery_current_a",
    "battery_power_bounds",
    "build_powertrain",
    "cycle_demand",
    "engine_fuel_rate_g_per_s",
    "engine_ool",
    "feasible_cache",
    "feasible_engine_torque",
    "nominal_feasible",
    "project_engine_torque",
    "reward_terms",
    "road_load_force_n",
    "scale_engine_map",
    "scale_motor_map",
    "soc_penalty",
    "soc_rate_per_s",
    "step",
    "willis_mg1_speed_rad_per_s",
    "write_maps",
]
