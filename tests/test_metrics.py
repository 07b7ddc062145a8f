"""Shared EMS metrics and the statistics over seeds."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest

from workbench.metrics import (
    GASOLINE_DENSITY_G_PER_L,
    GASOLINE_LHV_J_PER_G,
    SOC_TO_FUEL_EFFICIENCY,
    dp_gaps,
    fuel_equivalent_of_soc_change_g,
    gap_to_dp_pct,
    learning_efficiency,
    reward_gap_to_dp_pct,
    summarize,
)
from workbench.stats import greater, mean_ci95


def _trajectory(n: int, speed: float, fuel_g_per_s: float, soc0: float, soc1: float) -> pl.DataFrame:
    soc = np.linspace(soc0, soc1, n + 1)
    return pl.DataFrame(
        {
            "speed_m_per_s": np.full(n, speed),
            "soc": soc[:-1],
            "soc_next": soc[1:],
            "fuel_g": np.full(n, fuel_g_per_s),
            "reward": np.full(n, -fuel_g_per_s),
        }
    )


def test_summary_closed_form() -> None:
    # 1000 s at 10 m/s (999 trapezoids = 9.99 km), 0.5 g/s, charge-neutral.
    m = summarize(_trajectory(1000, 10.0, 0.5, 0.6, 0.6))
    assert m.distance_km == pytest.approx(9.99)
    assert m.fuel_g == pytest.approx(500.0)
    assert m.total_reward == pytest.approx(-500.0)
    assert m.fuel_l_per_100km == pytest.approx(500.0 / GASOLINE_DENSITY_G_PER_L / 9.99 * 100)
    assert m.soc_corrected_fuel_g == pytest.approx(m.fuel_g)
    assert (m.initial_soc, m.final_soc) == (pytest.approx(0.6), pytest.approx(0.6))


def test_soc_correction_charges_the_used_energy() -> None:
    m = summarize(_trajectory(100, 10.0, 0.5, 0.65, 0.55))
    energy_j = 0.10 * 8.1 * 3600 * 150.0
    expected = 50.0 + energy_j / (GASOLINE_LHV_J_PER_G * SOC_TO_FUEL_EFFICIENCY)
    assert m.soc_corrected_fuel_g == pytest.approx(expected)
    assert m.soc_corrected_fuel_g > m.fuel_g
    assert fuel_equivalent_of_soc_change_g(+0.1) == pytest.approx(-fuel_equivalent_of_soc_change_g(-0.1))


def test_summary_rejects_missing_columns() -> None:
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['fuel_g'\]"):
        summarize(_trajectory(3, 1.0, 0.1, 0.6, 0.6).drop("fuel_g"))


def test_standstill_has_nan_consumption() -> None:
    assert math.isnan(summarize(_trajectory(10, 0.0, 0.1, 0.6, 0.6)).fuel_l_per_100km)


def test_gap_to_dp() -> None:
    assert gap_to_dp_pct(105.0, 100.0) == pytest.approx(5.0)
    assert reward_gap_to_dp_pct(-110.0, -100.0) == pytest.approx(10.0)
    assert math.isnan(gap_to_dp_pct(1.0, 0.0))


def test_dp_gaps_use_soc_corrected_fuel() -> None:
    dp = {"fuel_g": 100.0, "soc_corrected_fuel_g": 100.0, "total_reward": -100.0}
    drained = {"fuel_g": 50.0, "soc_corrected_fuel_g": 120.0, "total_reward": -400.0}
    gaps = dp_gaps(drained, dp)
    assert gaps["gap_to_dp_pct"] == pytest.approx(20.0)  # not -50 %: the drained battery is charged
    assert gaps["fuel_gap_to_dp_pct"] == pytest.approx(-50.0)
    assert gaps["reward_gap_to_dp_pct"] == pytest.approx(300.0)
    assert gaps["dp_total_reward"] == -100.0


def test_learning_efficiency_on_a_known_curve() -> None:
    rewards = [-100.0, -60.0, -30.0, -12.0, -10.0, -10.0, -10.0, -10.0, -10.0]
    wall = [float(i + 1) for i in range(len(rewards))]
    le = learning_efficiency(rewards, wall)
    assert le.jumpstart_reward == -100.0
    assert le.final_reward == -10.0
    # 95 % of the way from -100 to -10 is -14.5: first reached by episode 4 (-12).
    assert le.episodes_to_95pct == 4
    assert le.seconds_to_95pct == 4.0
    assert 0.0 < le.normalized_auc < 1.0


def test_learning_efficiency_flat_and_errors() -> None:
    le = learning_efficiency([-5.0, -5.0])
    assert le.normalized_auc == 1.0 and le.episodes_to_95pct == 1
    with pytest.raises(ValueError, match="2 entries for 3"):
        learning_efficiency([1.0, 2.0, 3.0], [1.0, 2.0])


def test_mean_ci95_against_t_table() -> None:
    ci = mean_ci95([1.0, 2.0, 3.0, 4.0, 5.0])
    # t(0.975, 4) = 2.776; sd = 1.5811; half = 2.776 * 1.5811 / sqrt(5) = 1.963
    assert ci.mean == 3.0
    assert ci.high - ci.mean == pytest.approx(1.963, abs=1e-3)
    single = mean_ci95([2.0, float("nan")])
    assert single.n == 1 and math.isnan(single.low)


def test_greater_verdicts() -> None:
    sup = greater("a > b", [10.0, 11.0, 12.0], [1.0, 2.0, 3.0])
    assert sup.supported and "supported at 95 %" in sup.verdict
    not_sup = greater("a > b", [1.0, 2.0, 3.0], [1.5, 2.5, 3.5])
    assert not not_sup.supported and "not supported" in not_sup.verdict
    assert "undecidable" in greater("a > b", [1.0], [0.0]).verdict
