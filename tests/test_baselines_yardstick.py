"""The yardstick: no feasible policy beats it beyond the grid, DP lies on it, its charge value, its cache."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from workbench.baselines import dp as dp_module
from workbench.baselines._actions import build_action_table, run_controller
from workbench.baselines.dp import GRID_TOLERANCE_PCT, DpGrid, dp_trajectory, run_dp
from workbench.baselines.ecms import aecms_controller, ecms_controller, tune_ecms
from workbench.baselines.rule import rule_controller
from workbench.baselines.yardstick import evaluation_metrics, final_soc_bin, yardstick
from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.envs import rollout

pytestmark = pytest.mark.realdata

# On the 300 s slice the charge-sustaining DP replayed is its own yardstick (the same problem solved
# twice in one process): its gap is 0 up to float rounding of the sums, far below any grid effect.
SAME_PROBLEM_TOLERANCE_PCT = 1e-6


@pytest.fixture(autouse=True)
def _dp_cache_in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path / "dp-cache")


@pytest.fixture(scope="module")
def udds_300() -> Cycle:
    """The first 300 s of UDDS: stops, urban accelerations, a 25 m/s peak."""
    from workbench.data import load_cycle

    return Cycle.from_speed("udds-300", load_cycle("udds").speed_m_per_s[:300])


def test_the_final_soc_is_rounded_down_to_a_grid_node() -> None:
    pt, grid = load_powertrain("paper"), DpGrid()
    assert final_soc_bin(0.65, pt, grid) == pytest.approx(0.65, abs=1e-12)  # on a node
    assert final_soc_bin(0.65 - 1e-12, pt, grid) == pytest.approx(0.65, abs=1e-12)  # float rounding
    assert final_soc_bin(0.6499, pt, grid) == pytest.approx(0.649, abs=1e-12)
    assert final_soc_bin(0.65099, pt, grid) == pytest.approx(0.650, abs=1e-12)
    b = pt.params.battery
    assert final_soc_bin(b.soc_min - 0.01, pt, grid) == pytest.approx(b.soc_min)
    assert final_soc_bin(b.soc_max + 0.01, pt, grid) == pytest.approx(b.soc_max)


def _policies(cycle: Cycle, env: EnvConfig) -> dict[str, pl.DataFrame]:
    """Trajectories through the env of every kind of policy the workbench evaluates."""
    pt = load_powertrain(env.vehicle)
    table = build_action_table(pt, cycle, DpGrid().torque_step_nm)
    out: dict[str, pl.DataFrame] = {}
    for seed in (0, 1):
        rng = np.random.default_rng(seed)
        out[f"random-{seed}"] = rollout(cycle, lambda obs, t, rng=rng: rng.uniform(-1.0, 1.0, 1), config=env)
    for torque_nm in (0.0, 30.0, 60.0):
        out[f"constant-{torque_nm:.0f}"] = rollout(
            cycle, lambda obs, t, torque_nm=torque_nm: torque_nm, config=env, action_in_nm=True
        )
    out["rule"] = run_controller(cycle, rule_controller(table, env.initial_soc), env, pt)
    tuning = tune_ecms(table, "fuel", env)
    out["ecms"] = run_controller(cycle, ecms_controller(table, tuning.factor, "fuel", env), env, pt)
    out["aecms"] = run_controller(cycle, aecms_controller(table, "fuel", env), env, pt)
    out["dp-eq7"] = run_dp(cycle, env, DpGrid(), "reward", pt).trajectory
    out["dp-fuel"] = run_dp(cycle, env, DpGrid(), "fuel", pt).trajectory
    return out


def test_no_feasible_policy_beats_the_yardstick_beyond_the_grid(udds_300: Cycle) -> None:
    env = EnvConfig()
    gaps: dict[str, float] = {}
    final: dict[str, float] = {}
    for name, trajectory in _policies(udds_300, env).items():
        m = evaluation_metrics(trajectory, udds_300, env)
        assert m["yardstick_final_soc"] <= m["final_soc"] + 1e-9, name
        assert m["yardstick_final_soc"] > m["final_soc"] - DpGrid().soc_step, name
        gaps[name], final[name] = m["gap_to_dp_pct"], m["final_soc"]
    assert min(gaps.values()) >= -GRID_TOLERANCE_PCT, gaps
    assert abs(gaps["dp-fuel"]) <= SAME_PROBLEM_TOLERANCE_PCT, gaps
    # The eq. (7) optimum is no fuel optimum at its own final SOC in general (here it ends at 0.63 and
    # its penalty below soc_ref costs about 0.7 % fuel); it only may not beat the yardstick either.
    # The final SOCs spread, so the property is checked at many bins, not only at soc_0.
    assert max(final.values()) - min(final.values()) > 0.02, final
    assert max(gaps.values()) > 5.0, gaps  # and the yardstick does rank: poor policies are far above


def test_the_charge_value_is_the_slope_of_the_equal_soc_frontier(udds_300: Cycle) -> None:
    """``-dV_0/dsoc_0`` of one solve equals ``dY/dsoc_f`` from two neighbouring bins (shift invariance)."""
    env = EnvConfig()
    at = yardstick(udds_300, env, 0.65, 0.66)
    lo, hi = yardstick(udds_300, env, 0.65, 0.655), yardstick(udds_300, env, 0.65, 0.665)
    frontier_slope = (hi.dp_cost_g - lo.dp_cost_g) / (hi.final_soc_bin - lo.final_soc_bin)
    assert at.charge_value_g_per_soc == pytest.approx(frontier_slope, rel=0.01)
    assert 150.0 < at.charge_value_g_per_soc < 400.0  # grams per unit SOC: about 250 on the paper preset
    assert lo.fuel_g < at.fuel_g < hi.fuel_g  # more final charge costs fuel
    # Just below a node, the bin is the node below, and the slope carries it up to the final SOC: the
    # carried value meets the node's own solve far closer than the bin's value does.
    below = yardstick(udds_300, env, 0.65, 0.66 - 1e-6)
    assert below.final_soc_bin == pytest.approx(0.659)
    assert abs(below.fuel_g - at.fuel_g) < 0.2 * (at.fuel_g - below.bin_fuel_g)


def test_hwfet_eq7_and_charge_sustaining_dp_both_lie_on_the_yardstick() -> None:
    """The eq. (7) DP (ends at SOC 0.68) looks 0.6 % better than the charge-sustaining DP when charge is
    priced at a fixed 342 g/SOC. Each at its own final SOC, both are optima (default grid)."""
    from workbench.data import load_cycle

    hwfet, env = load_cycle("hwfet"), EnvConfig()
    m_eq7 = evaluation_metrics(dp_trajectory(hwfet, env, "reward"), hwfet, env)
    m_cs = evaluation_metrics(dp_trajectory(hwfet, env, "fuel"), hwfet, env)
    assert m_eq7["final_soc"] > 0.67  # the one-sided penalty leaves surplus charge
    assert abs(m_eq7["gap_to_dp_pct"]) <= GRID_TOLERANCE_PCT
    assert m_cs["yardstick_final_soc"] == pytest.approx(0.65)  # the same cache entry: the gap is 0
    assert abs(m_cs["gap_to_dp_pct"]) <= SAME_PROBLEM_TOLERANCE_PCT
    # Corrected at the model's own value of charge, the two do not rank: within 0.1 %, not 0.6 %.
    ratio = m_eq7["soc_corrected_fuel_l_per_100km"] / m_cs["soc_corrected_fuel_l_per_100km"]
    assert abs(ratio - 1.0) < 0.001


def test_prius_evaluation_uses_the_prius_battery(udds_300: Cycle) -> None:
    env = EnvConfig(vehicle="prius-nhw20")
    pt = load_powertrain(env.vehicle)
    trajectory = rollout(udds_300, lambda obs, t: 0.0, config=env, action_in_nm=True)  # electric drive
    m = evaluation_metrics(trajectory, udds_300, env, DpGrid(soc_step=0.002, torque_step_nm=5.0))
    delta_soc = m["final_soc"] - m["initial_soc"]
    assert delta_soc < -0.01
    b = pt.params.battery
    assert (b.capacity_ah, b.open_circuit_voltage_v) == (6.5, 201.6)
    assert m["battery_energy_change_kwh"] == pytest.approx(delta_soc * 6.5 * 201.6 / 1000.0)
    # The charge is priced by the prius's own frontier, not the paper battery's.
    paper = evaluation_metrics(
        rollout(udds_300, lambda obs, t: 0.0, action_in_nm=True), udds_300, EnvConfig(), DpGrid(0.002, 5.0)
    )
    assert m["charge_value_g_per_soc"] != pytest.approx(paper["charge_value_g_per_soc"], rel=0.02)
    assert m["soc_corrected_fuel_g"] == pytest.approx(m["fuel_g"] - m["charge_value_g_per_soc"] * delta_soc)


def test_the_yardstick_is_cached_per_bin(
    udds_300: Cycle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    env, grid = EnvConfig(), DpGrid(soc_step=0.002, torque_step_nm=5.0)
    first = yardstick(udds_300, env, 0.65, 0.6531, grid)
    assert first.final_soc_bin == pytest.approx(0.652)
    assert first.reached_final_soc >= first.final_soc_bin - 1e-9
    assert len(list((tmp_path / "dp-cache").glob("*.json"))) == 1

    def no_solve(*args: object, **kwargs: object) -> None:
        raise AssertionError("the yardstick solved again instead of reading the cache")

    monkeypatch.setattr(dp_module, "run_dp", no_solve)
    again = yardstick(udds_300, env, 0.65, 0.6539, grid)  # another final SOC in the same bin
    assert dataclasses.replace(again, final_soc=first.final_soc, fuel_g=first.fuel_g) == first
    assert again.fuel_g - first.fuel_g == pytest.approx(first.charge_value_g_per_soc * 0.0008)
    with pytest.raises(AssertionError, match="solved again"):
        yardstick(udds_300, env, 0.65, 0.6541, grid)  # the next bin is another entry
    with pytest.raises(AssertionError, match="solved again"):
        yardstick(udds_300, env, 0.64, 0.6531, grid)  # so is another initial SOC
