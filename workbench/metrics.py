"""EMS metrics shared by the baselines, the PPO agents and the studies.

The same names are used everywhere (tables, ``--json``, MLflow): ``total_reward`` (eq. 7, summed over
the cycle), ``fuel_g``, ``fuel_l_per_100km``, ``soc_corrected_fuel_l_per_100km``, ``final_soc`` and
``gap_to_dp_pct`` (SOC-corrected fuel above the DP optimum, see :func:`dp_gaps`).

SOC correction: a cycle that ends with less charge than it started with has borrowed energy from the
battery, which the engine must later put back. The SOC change is converted to fuel with
``delta_E = delta_SOC * Q_cap * V_oc`` (the battery's stored-energy change at the open-circuit voltage)
and ``fuel = -delta_E / (LHV * eta)``, where ``eta`` = :data:`SOC_TO_FUEL_EFFICIENCY` is the efficiency
of turning fuel into stored battery energy: engine near its best point (~0.36) times the
generator-inverter-battery charging path (~0.85), i.e. 0.30. A charge gain is credited the same way.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import polars as pl

GASOLINE_DENSITY_G_PER_L = 745.0  # typical E0 gasoline, 0.745 kg/L
GASOLINE_LHV_J_PER_G = 42_600.0  # lower heating value 42.6 MJ/kg (issue spec, 1NZ-FXE calibration)
SOC_TO_FUEL_EFFICIENCY = 0.30  # fuel -> stored battery energy, see the module docstring
PAPER_BATTERY_CAPACITY_AH = 8.1  # paper section 2.1
PAPER_OPEN_CIRCUIT_VOLTAGE_V = 150.0  # Table 1

REQUIRED_COLUMNS = ("speed_m_per_s", "soc", "soc_next", "fuel_g", "reward")


@dataclasses.dataclass(frozen=True)
class EmsMetrics:
    """The physical and reward metrics of one rollout over one cycle."""

    total_reward: float
    fuel_g: float
    distance_km: float
    duration_s: int
    fuel_l_per_100km: float
    initial_soc: float
    final_soc: float
    soc_corrected_fuel_g: float
    soc_corrected_fuel_l_per_100km: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def fuel_equivalent_of_soc_change_g(
    delta_soc: float,
    capacity_ah: float = PAPER_BATTERY_CAPACITY_AH,
    open_circuit_voltage_v: float = PAPER_OPEN_CIRCUIT_VOLTAGE_V,
    efficiency: float = SOC_TO_FUEL_EFFICIENCY,
) -> float:
    """Fuel in g that a SOC change is worth: positive when charge was used (delta_soc < 0)."""
    delta_energy_j = delta_soc * capacity_ah * 3600.0 * open_circuit_voltage_v
    return -delta_energy_j / (GASOLINE_LHV_J_PER_G * efficiency)


def litres_per_100km(fuel_g: float, distance_km: float) -> float:
    """Fuel consumption in L/100 km; NaN for a cycle that does not move."""
    if distance_km <= 0.0:
        return math.nan
    return fuel_g / GASOLINE_DENSITY_G_PER_L / distance_km * 100.0


def summarize(
    trajectory: pl.DataFrame,
    capacity_ah: float = PAPER_BATTERY_CAPACITY_AH,
    open_circuit_voltage_v: float = PAPER_OPEN_CIRCUIT_VOLTAGE_V,
) -> EmsMetrics:
    """Metrics of a per-second trajectory (the env's ``info`` columns, one row per 1 s step)."""
    missing = [c for c in REQUIRED_COLUMNS if c not in trajectory.columns]
    if missing:
        raise ValueError(f"trajectory lacks column(s) {missing}; it has {trajectory.columns}")
    if trajectory.height == 0:
        raise ValueError("trajectory is empty")
    speed = trajectory["speed_m_per_s"].to_numpy()
    # Distance by the trapezoid rule on the speed trace, as workbench.cycles.Cycle.distance_m.
    distance_km = float(np.sum(0.5 * (speed[1:] + speed[:-1]))) / 1000.0
    fuel_g = float(trajectory["fuel_g"].sum())
    initial_soc = float(trajectory["soc"][0])
    final_soc = float(trajectory["soc_next"][-1])
    corrected_g = fuel_g + fuel_equivalent_of_soc_change_g(
        final_soc - initial_soc, capacity_ah, open_circuit_voltage_v
    )
    return EmsMetrics(
        total_reward=float(trajectory["reward"].sum()),
        fuel_g=fuel_g,
        distance_km=distance_km,
        duration_s=int(trajectory.height),
        fuel_l_per_100km=litres_per_100km(fuel_g, distance_km),
        initial_soc=initial_soc,
        final_soc=final_soc,
        soc_corrected_fuel_g=corrected_g,
        soc_corrected_fuel_l_per_100km=litres_per_100km(corrected_g, distance_km),
    )


def gap_to_dp_pct(value: float, dp_value: float) -> float:
    """Percent by which a cost-like value (fuel, SOC-corrected fuel) exceeds the DP optimum's."""
    if dp_value == 0.0 or not math.isfinite(dp_value):
        return math.nan
    return (value - dp_value) / abs(dp_value) * 100.0


def reward_gap_to_dp_pct(total_reward: float, dp_total_reward: float) -> float:
    """Percent by which a total reward (negative cost) falls short of the DP optimum's."""
    return gap_to_dp_pct(-total_reward, -dp_total_reward)


def dp_gaps(metrics: Mapping[str, float], dp_metrics: Mapping[str, float]) -> dict[str, float]:
    """The gaps of a rollout to the DP optimum on the same cycle, one definition for every caller.

    ``gap_to_dp_pct`` is on SOC-corrected fuel, the honest HEV comparison (a policy that drains the
    battery does not look better than DP); ``fuel_gap_to_dp_pct`` is on raw fuel and
    ``reward_gap_to_dp_pct`` on the eq. (7) total reward.
    """
    return {
        "gap_to_dp_pct": gap_to_dp_pct(metrics["soc_corrected_fuel_g"], dp_metrics["soc_corrected_fuel_g"]),
        "fuel_gap_to_dp_pct": gap_to_dp_pct(metrics["fuel_g"], dp_metrics["fuel_g"]),
        "reward_gap_to_dp_pct": reward_gap_to_dp_pct(metrics["total_reward"], dp_metrics["total_reward"]),
        "dp_total_reward": float(dp_metrics["total_reward"]),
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
