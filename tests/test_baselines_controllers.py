"""ECMS, A-ECMS and the rule: the action set, the bisection's target, online causality, charge sustaining."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.baselines._actions import build_action_table, run_controller, torque_grid_nm
from workbench.baselines.ecms import aecms_controller, ecms_controller, ecms_final_soc, tune_ecms
from workbench.baselines.rule import rule_controller
from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.powertrain import feasible_engine_torque

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def udds() -> Cycle:
    from workbench.data import load_cycle

    return load_cycle("udds")


def test_torque_grid_includes_the_engine_maximum() -> None:
    pt = load_powertrain("paper")
    grid = torque_grid_nm(pt, 7.0)
    assert grid[0] == 0.0 and grid[-1] == pt.engine_max_torque_nm
    assert np.all(np.diff(grid) > 0) and np.all(np.diff(grid) <= 7.0 + 1e-12)
    with pytest.raises(ValueError, match="torque_step_nm"):
        torque_grid_nm(pt, 0.0)


def test_action_table_holds_only_feasible_outcomes(udds: Cycle) -> None:
    pt = load_powertrain("paper")
    table = build_action_table(pt, udds, 5.0)
    f = feasible_engine_torque(pt, table.demand, 0.5)
    on = table.engine_on
    lo, hi = f.engine_on_lo_nm[:, None], f.engine_on_hi_nm[:, None]
    inside = (table.applied_nm >= lo - 1e-9) & (table.applied_nm <= hi + 1e-9)
    off_ok = np.broadcast_to(f.engine_off_ok[:, None], on.shape)
    nothing = np.broadcast_to((~f.engine_on_ok & ~f.engine_off_ok)[:, None], on.shape)
    assert np.all(np.where(on, inside | nothing, off_ok & (table.applied_nm == 0.0)))
    # Off the nominal SOC range the model is evaluated exactly: the SOC never leaves its bounds.
    requests, _, soc_next = table.evaluate(200, pt.params.battery.soc_min + 1e-4)
    assert requests.size >= table.requested_nm.size
    assert np.all(soc_next >= pt.params.battery.soc_min - 1e-12)


@pytest.mark.parametrize("objective", ["reward", "fuel"])
def test_ecms_bisection_meets_the_final_soc(udds: Cycle, objective: str) -> None:
    env = EnvConfig()
    pt = load_powertrain(env.vehicle)
    table = build_action_table(pt, udds, 1.0)
    tuning = tune_ecms(table, objective, env)
    # The final SOC jumps with the factor (discrete argmin): met within 1e-4, or the jump is below 1e-3.
    miss = abs(tuning.final_soc - env.initial_soc)
    assert miss < 1e-3 and tuning.converged == (miss < 1e-4)
    # The final SOC rises with the factor: below the tuned one the battery ends lower.
    assert ecms_final_soc(table, tuning.factor - 0.2, objective, env) < tuning.final_soc
    traj = run_controller(udds, ecms_controller(table, tuning.factor, objective, env), env, pt)
    assert traj["soc_next"][-1] == pytest.approx(tuning.final_soc, abs=1e-9)  # env replay = model


def test_aecms_is_online_it_does_not_look_ahead(udds: Cycle) -> None:
    """A-ECMS decisions on the first 300 s do not change when the rest of the cycle is cut off."""
    env = EnvConfig()
    pt = load_powertrain(env.vehicle)
    head = Cycle.from_speed("udds-head", udds.speed_m_per_s[:301])
    full = run_controller(udds, aecms_controller(build_action_table(pt, udds, 1.0), "reward", env), env, pt)
    part = run_controller(head, aecms_controller(build_action_table(pt, head, 1.0), "reward", env), env, pt)
    np.testing.assert_array_equal(
        full["engine_torque_requested_nm"].to_numpy()[:300],
        part["engine_torque_requested_nm"].to_numpy()[:300],
    )
    assert abs(full["soc_next"][-1] - env.initial_soc) < 0.02  # and it sustains the charge


def test_rule_sustains_the_charge_and_runs_the_engine_on_its_ool(udds: Cycle) -> None:
    env = EnvConfig()
    pt = load_powertrain(env.vehicle)
    table = build_action_table(pt, udds, 1.0)
    traj = run_controller(udds, rule_controller(table, env.initial_soc), env, pt)
    assert abs(traj["soc_next"][-1] - env.initial_soc) < 0.02
    assert traj["soc"].min() > env.initial_soc - 0.05
    on = traj.filter(traj["engine_on"])
    assert on.height > 0.1 * traj.height
    speed = np.interp(on["engine_torque_nm"].to_numpy(), pt.ool.torque_nm, pt.ool.speed_rad_per_s)
    np.testing.assert_allclose(on["engine_speed_rpm"].to_numpy(), speed * 30.0 / np.pi, rtol=1e-9)
    # A second episode with the same controller starts from the engine-off state again.
    again = run_controller(udds, rule_controller(table, env.initial_soc), env, pt)
    np.testing.assert_array_equal(traj["engine_torque_nm"].to_numpy(), again["engine_torque_nm"].to_numpy())
