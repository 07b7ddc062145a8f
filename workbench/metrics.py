"""EMS metrics shared by the baselines, the PPO agents and the studies.

The same names are used everywhere (tables, ``--json``, MLflow). From a trajectory alone
(:func:`summarize`): ``total_reward`` (eq. (7) summed over the cycle), ``fuel_g``, ``fuel_l_per_100km``,
``distance_km``, ``duration_s``, ``initial_soc``, ``final_soc`` and ``battery_energy_change_kwh`` (the
stored energy ``(soc_N - soc_0) Q_cap V_oc`` of the vehicle's battery). Against the model's optimum on the
same cycle (:func:`dp_gaps`, with the numbers of :mod:`workbench.baselines.yardstick`):

``gap_to_dp_pct``
    Fuel above the yardstick, in % of it. The yardstick ``Y(soc_N)`` is the minimum fuel the same model
    can reach on the same cycle from the same initial SOC while ending at the rollout's own final SOC
    ``soc_N``: the DP with the terminal bound ``soc_N`` rounded down to the DP SOC grid, replayed
    through the env, carried to ``soc_N`` along the frontier's slope (at most one grid step,
    :mod:`workbench.baselines.yardstick`). Both sides end with the same charge, so raw fuel is compared
    and no conversion of charge into fuel enters. It is >= 0 up to the DP grid's error: a feasible
    rollout lies at most :data:`~workbench.baselines.dp.GRID_TOLERANCE_PCT` below it.
``reward_gap_to_dp_pct``
    The eq. (7) total reward short of the eq. (7) DP optimum's (objective ``reward``, no terminal
    condition), in % of the DP's cost: the paper's objective, not a fuel comparison (the penalty is
    one-sided, so that optimum ends wherever charge above ``soc_ref`` is cheapest, e.g. SOC 0.68 on
    HWFET).

SOC-corrected fuel (``soc_corrected_fuel_g``, ``soc_corrected_fuel_l_per_100km``): the fuel the rollout
would have needed to end at its initial SOC, ``fuel_g + v (soc_0 - soc_N)``, where the fuel value of
charge ``v = charge_value_g_per_soc`` is the slope ``dY/dsoc_f`` of the yardstick at the final SOC: what
this model needs on this cycle per unit of final SOC (about 250-258 g on UDDS and HWFET for the paper
vehicle), not a fixed conversion efficiency.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import polars as pl

GASOLINE_DENSITY_G_PER_L = 745.0  # typical E0 gasoline, 0.745 kg/L

REQUIRED_COLUMNS = ("speed_m_per_s", "soc", "soc_next", "fuel_g", "reward")


@dataclasses.dataclass(frozen=True)
class EmsMetrics:
    """The physical and reward metrics of one rollout over one cycle (no reference needed)."""

    total_reward: float
    fuel_g: float
    distance_km: float
    duration_s: int
    fuel_l_per_100km: float
    initial_soc: float
    final_soc: float
    battery_energy_change_kwh: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def litres_per_100km(fuel_g: float, distance_km: float) -> float:
    """Fuel consumption in L/100 km; NaN for a cycle that does not move."""
    if distance_km <= 0.0:
        return math.nan
    return fuel_g / GASOLINE_DENSITY_G_PER_L / distance_km * 100.0


def summarize(trajectory: pl.DataFrame, capacity_ah: float, open_circuit_voltage_v: float) -> EmsMetrics:
    """Metrics of a per-second trajectory (the env's ``info`` columns, one row per 1 s step).

    ``capacity_ah`` and ``open_circuit_voltage_v`` are the battery of the vehicle that produced the
    trajectory (``pt.params.battery``); there is no default, so no caller reports another battery's.
    """
    missing = [c for c in REQUIRED_COLUMNS if c not in trajectory.columns]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; it has {trajectory.columns}")
    if trajectory.height == 0:
        raise ValueError("trajectory is empty")
    if not (capacity_ah > 0.0 and open_circuit_voltage_v > 0.0):
        raise ValueError(
            f"battery capacity_ah {capacity_ah} and open_circuit_voltage_v {open_circuit_voltage_v} must "
            "be > 0: pass the vehicle's pt.params.battery.capacity_ah and .open_circuit_voltage_v"
        )
    speed = trajectory["speed_m_per_s"].to_numpy()
    # Distance by the trapezoid rule on the speed trace, as workbench.cycles.Cycle.distance_m.
    distance_km = float(np.sum(0.5 * (speed[1:] + speed[:-1]))) / 1000.0
    fuel_g = float(trajectory["fuel_g"].sum())
    initial_soc = float(trajectory["soc"][0])
    final_soc = float(trajectory["soc_next"][-1])
    return EmsMetrics(
        total_reward=float(trajectory["reward"].sum()),
        fuel_g=fuel_g,
        distance_km=distance_km,
        duration_s=int(trajectory.height),
        fuel_l_per_100km=litres_per_100km(fuel_g, distance_km),
        initial_soc=initial_soc,
        final_soc=final_soc,
        battery_energy_change_kwh=(final_soc - initial_soc) * capacity_ah * open_circuit_voltage_v / 1000.0,
    )


def soc_corrected_fuel_g(
    fuel_g: float, initial_soc: float, final_soc: float, charge_value_g_per_soc: float
) -> float:
    """``fuel_g + charge_value_g_per_soc (initial_soc - final_soc)``: the fuel at the initial SOC."""
    return fuel_g + charge_value_g_per_soc * (initial_soc - final_soc)


def gap_to_dp_pct(value: float, dp_value: float) -> float:
    """Percent by which a cost-like value (fuel) exceeds a reference's (the yardstick, a DP optimum)."""
    if dp_value == 0.0 or not math.isfinite(dp_value):
        return math.nan
    return (value - dp_value) / abs(dp_value) * 100.0


def reward_gap_to_dp_pct(total_reward: float, dp_total_reward: float) -> float:
    """Percent by which a total reward (negative cost) falls short of the DP optimum's."""
    return gap_to_dp_pct(-total_reward, -dp_total_reward)


def dp_gaps(
    metrics: Mapping[str, float],
    *,
    yardstick_fuel_g: float,
    yardstick_final_soc: float,
    charge_value_g_per_soc: float,
    dp_total_reward: float,
) -> dict[str, float]:
    """The gaps and SOC-corrected fuel of a rollout (module docstring), one definition for every caller.

    ``yardstick_fuel_g`` is the minimum fuel at the rollout's final SOC, from the DP solved with the
    bound ``yardstick_final_soc`` (that SOC rounded down to the DP grid), ``charge_value_g_per_soc`` the
    yardstick's slope there, and ``dp_total_reward`` the eq. (7) DP optimum's total reward on the same
    cycle. The returned dict also
    carries those numbers, so a logged evaluation states its reference.
    """
    final_soc = metrics["final_soc"]
    if yardstick_final_soc > final_soc + 1e-9:
        raise ValueError(
            f"yardstick_final_soc {yardstick_final_soc} is above the rollout's final SOC {final_soc}: the"
            " yardstick must bound the rollout's own final SOC from below (round it down to the grid)"
        )
    corrected_g = soc_corrected_fuel_g(
        metrics["fuel_g"], metrics["initial_soc"], final_soc, charge_value_g_per_soc
    )
    return {
        "gap_to_dp_pct": gap_to_dp_pct(metrics["fuel_g"], yardstick_fuel_g),
        "reward_gap_to_dp_pct": reward_gap_to_dp_pct(metrics["total_reward"], dp_total_reward),
        "soc_corrected_fuel_g": corrected_g,
        "soc_corrected_fuel_l_per_100km": litres_per_100km(corrected_g, metrics["distance_km"]),
        "yardstick_fuel_g": float(yardstick_fuel_g),
        "yardstick_final_soc": float(yardstick_final_soc),
        "charge_value_g_per_soc": float(charge_value_g_per_soc),
        "dp_total_reward": float(dp_total_reward),
    }


@dataclasses.dataclass(frozen=True)
class LearningEfficiency:
    """How fast a learning curve gets somewhere: tests the paper's 'reduces time consumption' claim.

    ``final_reward`` is the mean of the last ``tail`` episodes; the 95 % threshold is measured on the
    way from the first episode's reward to the final one, so it works for negative rewards too.
    """

    jumpstart_reward: float
    final_reward: float
    episodes_to_95pct: int | None
    seconds_to_95pct: float | None
    normalized_auc: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def learning_efficiency(
    episode_rewards: Sequence[float], episode_end_wall_s: Sequence[float] | None = None, tail: int = 5
) -> LearningEfficiency:
    """Jumpstart, episodes and seconds to 95 % of the final reward, and the normalised area under the curve.

    ``episode_end_wall_s[i]`` is the wall-clock time (s since training started) at which episode ``i``
    ended. The AUC is the mean reward over episodes, normalised to [0, 1] between the worst and best
    episode (1 = the curve is at its best from the start).
    """
    rewards = np.asarray(episode_rewards, dtype=np.float64)
    if rewards.size == 0:
        raise ValueError("learning_efficiency needs at least one episode reward")
    if episode_end_wall_s is not None and len(episode_end_wall_s) != rewards.size:
        raise ValueError(
            f"episode_end_wall_s has {len(episode_end_wall_s)} entries for {rewards.size} episode rewards"
        )
    first = float(rewards[0])
    final = float(np.mean(rewards[-min(tail, rewards.size) :]))
    threshold = first + 0.95 * (final - first)
    reached = np.flatnonzero(rewards >= threshold) if final >= first else np.flatnonzero(rewards <= threshold)
    episodes = int(reached[0]) + 1 if reached.size else None
    seconds = None
    if episodes is not None and episode_end_wall_s is not None:
        seconds = float(episode_end_wall_s[episodes - 1])
    lo, hi = float(np.min(rewards)), float(np.max(rewards))
    auc = 1.0 if hi == lo else float(np.mean((rewards - lo) / (hi - lo)))
    return LearningEfficiency(first, final, episodes, seconds, auc)
