"""Shared EMS metrics and the statistics over seeds."""

from __future__ import annotations

import math

import numpy as np
import polars as pl
import pytest

from workbench.data.vehicles import load_powertrain
from workbench.metrics import (
    GASOLINE_DENSITY_G_PER_L,
    dp_gaps,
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


PAPER_BATTERY = (8.1, 150.0)  # Ah, V: paper section 2.1 and Table 1


def test_summary_closed_form() -> None:
    # 1000 s at 10 m/s (999 trapezoids = 9.99 km), 0.5 g/s, charge-neutral.
    m = summarize(_trajectory(1000, 10.0, 0.5, 0.6, 0.6), *PAPER_BATTERY)
    assert m.distance_km == pytest.approx(9.99)
    assert m.fuel_g == pytest.approx(500.0)
    assert m.total_reward == pytest.approx(-500.0)
    assert m.fuel_l_per_100km == pytest.approx(500.0 / GASOLINE_DENSITY_G_PER_L / 9.99 * 100)
    assert m.battery_energy_change_kwh == pytest.approx(0.0, abs=1e-12)
    assert (m.initial_soc, m.final_soc) == (pytest.approx(0.6), pytest.approx(0.6))


@pytest.mark.parametrize("preset", ["paper", "prius-nhw20"])
def test_summary_reports_the_stored_energy_of_the_given_battery(preset: str) -> None:
    b = load_powertrain(preset).params.battery
    m = summarize(_trajectory(100, 10.0, 0.5, 0.65, 0.55), b.capacity_ah, b.open_circuit_voltage_v)
    assert m.battery_energy_change_kwh == pytest.approx(
        -0.10 * b.capacity_ah * b.open_circuit_voltage_v / 1000
    )
    if preset == "prius-nhw20":  # 6.5 Ah at 201.6 V: 7.9 % more energy per unit SOC than the paper's
        assert (b.capacity_ah, b.open_circuit_voltage_v) == (6.5, 201.6)
        paper = summarize(_trajectory(100, 10.0, 0.5, 0.65, 0.55), *PAPER_BATTERY)
        assert m.battery_energy_change_kwh / paper.battery_energy_change_kwh == pytest.approx(
            1.0785, rel=1e-3
        )


def test_summary_needs_a_battery() -> None:
    with pytest.raises(ValueError, match=r"pt\.params\.battery"):
        summarize(_trajectory(3, 1.0, 0.1, 0.6, 0.6), 0.0, 150.0)


def test_summary_rejects_missing_columns() -> None:
    with pytest.raises(ValueError, match=r"lacks column\(s\) \['fuel_g'\]"):
        summarize(_trajectory(3, 1.0, 0.1, 0.6, 0.6).drop("fuel_g"), *PAPER_BATTERY)


def test_standstill_has_nan_consumption() -> None:
    assert math.isnan(summarize(_trajectory(10, 0.0, 0.1, 0.6, 0.6), *PAPER_BATTERY).fuel_l_per_100km)


def test_gap_to_dp() -> None:
    assert gap_to_dp_pct(105.0, 100.0) == pytest.approx(5.0)
    assert reward_gap_to_dp_pct(-110.0, -100.0) == pytest.approx(10.0)
    assert math.isnan(gap_to_dp_pct(1.0, 0.0))


def test_dp_gaps_compare_fuel_at_equal_final_soc() -> None:
    # A rollout that drained 0.10 SOC: 50 g against a yardstick of 40 g at its own final SOC (bin 0.549).
    drained = summarize(_trajectory(100, 10.0, 0.5, 0.65, 0.55), *PAPER_BATTERY).to_dict()
    gaps = dp_gaps(
        drained,
        yardstick_fuel_g=40.0,
        yardstick_final_soc=0.549,
        charge_value_g_per_soc=250.0,
        dp_total_reward=-100.0,
    )
    assert gaps["gap_to_dp_pct"] == pytest.approx(25.0)
    assert gaps["reward_gap_to_dp_pct"] == pytest.approx(-50.0)  # the eq. (7) total reward -50 vs -100
    # SOC-corrected at the model's own value of charge: 50 g + 250 g/SOC x 0.10.
    assert gaps["soc_corrected_fuel_g"] == pytest.approx(75.0)
    assert gaps["soc_corrected_fuel_l_per_100km"] == pytest.approx(
        75.0 / GASOLINE_DENSITY_G_PER_L / 0.99 * 100
    )
    assert (gaps["yardstick_fuel_g"], gaps["charge_value_g_per_soc"], gaps["dp_total_reward"]) == (
        40.0,
        250.0,
        -100.0,
    )


def test_dp_gaps_refuse_a_yardstick_above_the_final_soc() -> None:
    drained = summarize(_trajectory(100, 10.0, 0.5, 0.65, 0.55), *PAPER_BATTERY).to_dict()
    with pytest.raises(ValueError, match="round it down"):
        dp_gaps(
            drained,
            yardstick_fuel_g=40.0,
            yardstick_final_soc=0.551,
            charge_value_g_per_soc=250.0,
            dp_total_reward=-100.0,
        )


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
