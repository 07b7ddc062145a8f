"""The powertrain model against closed forms, conservation laws and its own feasibility contract."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.powertrain import (
    BATTERY_TOLERANCE_KW,
    Powertrain,
    battery_power_bounds,
    cycle_demand,
    feasible_cache,
    feasible_engine_torque,
    nominal_feasible,
    reward_terms,
    soc_rate_per_s,
    step,
)
from workbench.powertrain import model as pm

PAPER = load_powertrain("paper")
PRIUS = load_powertrain("prius-nhw20")


def _demand(pt: Powertrain, v: float, a: float) -> pm.Demand:
    return cycle_demand(pt, np.array([v]), np.array([a])).take(0)


def test_road_load_at_constant_speed_closed_form() -> None:
    v = 20.0
    d = _demand(PAPER, v, 0.0)
    force = 1325 * 9.8 * 0.012 + 0.5 * 1.225 * 2.16 * 0.26 * v**2  # Table 1 values, eq. (2)
    assert float(d.wheel_force_n) == pytest.approx(force, rel=1e-12)
    assert float(d.wheel_power_kw) == pytest.approx(force * v / 1e3, rel=1e-12)
    assert float(d.wheel_speed_rad_per_s) == pytest.approx(v / 0.287)
    assert float(d.ring_speed_rad_per_s) == pytest.approx(v / 0.287 * 3.93)
    assert float(d.wheel_torque_nm) == pytest.approx(force * 0.287)


def test_standstill_has_no_demand() -> None:
    d = _demand(PAPER, 0.0, 0.0)
    assert float(d.wheel_force_n) == 0.0
    r = step(PAPER, d, 0.6, 0.0)
    assert float(r.battery_power_kw) == 0.0
    assert float(r.soc_next) == 0.6


def test_inertial_energy_equals_kinetic_energy_change() -> None:
    """With a[k] = v[k+1] - v[k] and the mean speed, sum of m a v_mean dt is exactly delta(m v^2 / 2)."""
    speed = np.array([0.0, 3.0, 7.5, 12.0, 12.0, 9.0, 4.0, 0.0])
    cycle = Cycle.from_speed("ke", speed)
    d = cycle_demand(PAPER, cycle.speed_m_per_s, cycle.accel_m_per_s2)
    inertial_j = np.sum(1325.0 * d.accel_m_per_s2 * d.speed_m_per_s)
    assert inertial_j == pytest.approx(0.5 * 1325.0 * (speed[-1] ** 2 - speed[0] ** 2), abs=1e-9)
    d2 = cycle_demand(PAPER, np.array([3.0, 12.0]), np.array([4.5, -3.0]))
    np.testing.assert_allclose(d2.speed_m_per_s, [5.25, 10.5])  # the step's mean speed v + a/2


@pytest.mark.parametrize("power_kw", [-21.0, -5.0, 0.0, 3.0, 15.0, 20.0])
def test_soc_rate_matches_eq5(power_kw: float) -> None:
    v, r0, q_as = 150.0, 0.25, 8.1 * 3600.0
    expected = -(v - math.sqrt(v * v - 4 * r0 * power_kw * 1e3)) / (2 * q_as * r0)  # eq. (5)
    assert float(soc_rate_per_s(PAPER, power_kw)) == pytest.approx(expected, rel=1e-12, abs=1e-18)


def test_step_soc_follows_eq5_and_eq4() -> None:
    d = _demand(PAPER, 15.0, 0.5)
    r = step(PAPER, d, 0.6, 40.0)
    p_w = float(r.battery_power_kw) * 1e3
    i = float(r.battery_current_a)
    assert p_w == pytest.approx((150.0 - i * 0.25) * i, rel=1e-12)  # eq. (4): P = U I, U = V - I r0
    assert float(r.soc_next) == pytest.approx(0.6 + float(soc_rate_per_s(PAPER, p_w / 1e3)), rel=1e-14)


def test_willis_speeds() -> None:
    d = _demand(PAPER, 12.0, 0.3)
    r = step(PAPER, d, 0.6, 80.0)
    assert bool(r.engine_on)
    w_e, w_s, w_r = (
        float(r.engine_speed_rad_per_s),
        float(r.mg1_speed_rad_per_s),
        float(r.mg2_speed_rad_per_s),
    )
    assert 30 * w_s + 78 * w_r == pytest.approx(
        (30 + 78) * w_e, rel=1e-12
    )  # Z_s w_s + Z_r w_r = (Z_s+Z_r) w_c
    assert w_r == pytest.approx((12.0 + 0.15) / 0.287 * 3.93)
    # MG1 carries the reaction torque -Z_s/(Z_s+Z_r) T_e.
    assert float(r.mg1_torque_nm) == pytest.approx(-30 / 108 * float(r.engine_torque_nm))


def test_engine_off_uses_no_fuel() -> None:
    d = _demand(PAPER, 8.0, 0.2)
    r = step(PAPER, d, 0.6, 0.0)
    assert not bool(r.engine_on)
    assert float(r.engine_torque_nm) == 0.0
    assert float(r.fuel_rate_g_per_s) == 0.0
    assert float(r.engine_speed_rad_per_s) == 0.0
    assert int(r.binding_constraint) == pm.NONE


def test_engine_on_follows_the_ool() -> None:
    d = _demand(PAPER, 10.0, 0.0)
    r = step(PAPER, d, 0.6, 100.0)
    assert float(r.engine_torque_nm) == 100.0
    w, fuel = pm.engine_ool(PAPER, 100.0)
    assert float(r.engine_speed_rad_per_s) == float(w)
    assert float(r.fuel_rate_g_per_s) == float(fuel)
    assert float(r.fuel_rate_g_per_s) == pytest.approx(
        float(pm.engine_fuel_rate_g_per_s(PAPER, 100.0, w)), rel=1e-3
    )


def test_regenerative_braking_then_friction() -> None:
    gentle = step(PAPER, _demand(PAPER, 10.0, -0.5), 0.6, 0.0)
    assert float(gentle.battery_power_kw) < 0.0
    assert float(gentle.friction_brake_power_kw) == 0.0
    hard = step(PAPER, _demand(PAPER, 25.0, -4.0), 0.6, 0.0)
    assert float(hard.friction_brake_power_kw) > 0.0
    # The battery (or MG2) is at a limit: the battery takes as much as the limits allow.
    assert float(hard.battery_power_kw) >= -21.0 - BATTERY_TOLERANCE_KW
    full = step(PAPER, _demand(PAPER, 10.0, -0.5), 1.0, 0.0)  # SOC at soc_max: no charge accepted
    assert float(full.soc_next) <= 1.0 + 1e-15
    assert float(full.friction_brake_power_kw) > 0.0


def _energy_terms(results: list[pm.StepResult]) -> tuple[float, float]:
    """(sources, sinks) in kJ over 1 s steps: fuel - engine loss + battery chemical = wheel + losses."""
    src = sink = 0.0
    for r in results:
        src += float(np.sum(r.fuel_power_kw - r.engine_loss_kw + r.battery_chemical_power_kw))
        sink += float(
            np.sum(
                r.wheel_power_kw
                - r.unmet_power_kw
                + r.mg1_loss_kw
                + r.mg2_loss_kw
                + r.battery_loss_kw
                + r.friction_brake_power_kw
            )
        )
    return src, sink


def test_energy_balance_over_a_synthetic_cycle() -> None:
    rng = np.random.default_rng(3)
    speed = np.clip(np.cumsum(rng.normal(0, 0.8, 600)), 0, 30)
    cycle = Cycle.from_speed("synthetic", speed)
    d = cycle_demand(PAPER, cycle.speed_m_per_s, cycle.accel_m_per_s2)
    soc = 0.65
    results = []
    for k in range(cycle.duration_s):
        r = step(PAPER, d.take(k), soc, rng.uniform(0, 115))
        results.append(r)
        soc = float(r.soc_next)
    src, sink = _energy_terms(results)
    assert src == pytest.approx(sink, rel=1e-3)
    # The battery's chemical energy is V_oc Q delta-SOC (eq. (3)).
    chem_kj = sum(float(r.battery_chemical_power_kw) for r in results)
    assert chem_kj == pytest.approx(150.0 * 8.1 * 3600.0 * (0.65 - soc) / 1e3, rel=1e-9)


def test_battery_bounds_from_soc() -> None:
    b = PAPER.params.battery
    p_lo, p_hi, lo_code, hi_code = battery_power_bounds(PAPER, np.array([0.5, 1e-4, 1.0 - 1e-5]))
    i_max = 200.0
    assert p_hi[0] == pytest.approx(1e-3 * (150.0 * i_max - 0.25 * i_max**2))  # current limit binds at 150 V
    assert hi_code[0] == pm.BATTERY_CURRENT
    assert p_lo[0] == pytest.approx(b.power_min_kw)
    assert lo_code[0] == pm.BATTERY_POWER
    assert hi_code[1] == pm.SOC_BOUND and p_hi[1] < p_hi[0]
    assert lo_code[2] == pm.SOC_BOUND and p_lo[2] > p_lo[0]


def test_reward_terms_eq7() -> None:
    t = reward_terms(np.array([0.5, 0.5]), np.array([0.70, 0.60]), 0.65, 1000.0)
    np.testing.assert_allclose(t.reward_fuel, [-0.5, -0.5])
    np.testing.assert_allclose(t.reward_soc, [0.0, -1000.0 * 0.05**2])
    np.testing.assert_allclose(t.reward, t.reward_fuel + t.reward_soc)


def _violation(pt: Powertrain, d: pm.Demand, soc: float, torque: float, f: pm.Feasible) -> str | None:
    """Which constraint the engine-on torque breaks, evaluated from the components (no projection)."""
    k_s, k_r = 30 / 108, 78 / 108
    if torque > pt.engine_max_torque_nm or torque < 0:
        return "engine_torque"
    w_e, _ = pm.engine_ool(pt, torque)
    w1 = pm.willis_mg1_speed_rad_per_s(pt, w_e, d.ring_speed_rad_per_s)
    if abs(float(w1)) > pt.mg1.max_speed_rad_per_s * (1 + 1e-9):
        return "mg1_speed"
    if k_s * torque > pt.mg1.min_envelope_torque_nm:
        return "mg1_torque"
    t2 = float(f.ring_torque_net_nm) - k_r * torque
    if abs(t2) > float(d.mg2_max_torque_nm) + 1e-9:
        return "mg2_torque"
    # Battery power from the component maps: MG1 and MG2 electrical power = mechanical + loss.
    a0, a1, a2 = (float(c) for c in pm.mg_loss_coefficients(pt.mg1, w1))
    t1 = -k_s * torque
    p1 = 1e-3 * t1 * float(w1) + a0 + a1 * t1 + a2 * t1 * t1
    c0, c1, c2 = float(d.mg2_loss_c0_kw), float(d.mg2_loss_c1_kw_per_nm), float(d.mg2_loss_c2_kw_per_nm2)
    p2 = 1e-3 * t2 * float(d.ring_speed_rad_per_s) + c0 + c1 * t2 + c2 * t2 * t2
    p = p1 + p2
    p_lo, p_hi, _, _ = battery_power_bounds(pt, soc)
    if p > float(p_hi) + BATTERY_TOLERANCE_KW or p < float(p_lo) - BATTERY_TOLERANCE_KW:
        return "battery"
    return None


speeds = st.floats(0.0, 40.0)
accels = st.floats(-3.0, 3.0)


@settings(max_examples=150, deadline=None)
@given(v=speeds, a=accels, soc=st.floats(0.0, 1.0), request=st.floats(0.0, 115.0), paper=st.booleans())
def test_projection_never_applies_an_infeasible_torque(
    v: float, a: float, soc: float, request: float, paper: bool
) -> None:
    pt = PAPER if paper else PRIUS
    b = pt.params.battery
    soc = b.soc_min + soc * (b.soc_max - b.soc_min)
    a = max(a, -v)
    d = _demand(pt, v, a)
    f = feasible_engine_torque(pt, d, soc)
    r = step(pt, d, soc, request, feasible=f)
    applied = float(r.engine_torque_nm)
    code = int(r.binding_constraint)
    if code == pm.INFEASIBLE:
        assert not bool(f.engine_on_ok) and not bool(f.engine_off_ok)
        return
    assert b.soc_min - 1e-12 <= float(r.soc_next) <= b.soc_max + 1e-12
    assert float(r.unmet_power_kw) == 0.0
    if bool(r.engine_on):
        assert bool(f.engine_on_ok)
        assert float(f.engine_on_lo_nm) <= applied <= float(f.engine_on_hi_nm)
        assert _violation(pt, d, soc, applied, f) is None
    else:
        assert applied == 0.0 and bool(f.engine_off_ok)
        assert float(r.battery_power_kw) <= float(f.battery_power_hi_kw) + BATTERY_TOLERANCE_KW
        assert float(r.battery_power_kw) >= float(f.battery_power_lo_kw) - BATTERY_TOLERANCE_KW
    if code == pm.NONE:
        assert applied == pytest.approx(request, abs=0.0) or (request == 0.0 and applied == 0.0)
    # The interval is tight: just outside it the engine-on torque breaks a constraint.
    if bool(f.engine_on_ok):
        lo, hi = float(f.engine_on_lo_nm), float(f.engine_on_hi_nm)
        if lo > 1e-3:
            assert _violation(pt, d, soc, lo - 1e-3, f) is not None
        if hi < pt.engine_max_torque_nm - 1e-3:
            assert _violation(pt, d, soc, hi + 1e-3, f) is not None


def test_infeasible_demand_is_reported_not_hidden() -> None:
    d = _demand(PAPER, 30.0, 3.0)  # about 130 kW at the wheels: beyond engine + battery
    r = step(PAPER, d, 0.6, 50.0)
    assert int(r.binding_constraint) == pm.INFEASIBLE
    assert float(r.unmet_power_kw) > 0.0
    assert float(r.battery_power_kw) <= 20.0 + 1e-9  # the battery stays within its limit
    assert float(r.engine_torque_nm) == pytest.approx(PAPER.engine_max_torque_nm)


def test_nominal_cache_and_broadcasting_are_identical() -> None:
    """The DP's shapes and the per-cycle cache give bit-identical results to scalar calls."""
    rng = np.random.default_rng(5)
    speed = np.clip(np.cumsum(rng.normal(0, 1.0, 50)), 0, 35)
    cycle = Cycle.from_speed("b", speed)
    d = cycle_demand(PAPER, cycle.speed_m_per_s, cycle.accel_m_per_s2)
    nominal = nominal_feasible(PAPER, d)
    cache = feasible_cache(PAPER, d)
    soc_grid = np.array([0.0, 1e-5, 0.3, 0.65, 0.99999, 1.0])[:, None]
    torque_grid = np.linspace(0.0, 115.0, 7)[None, :]
    for k in (0, 7, 23, 49):
        dk = d.take(k)
        plain = feasible_engine_torque(PAPER, dk, soc_grid)
        for cached in (
            feasible_engine_torque(PAPER, dk, soc_grid, nominal=nominal.take(k)),
            feasible_engine_torque(PAPER, dk, soc_grid, nominal=[c.take(k) for c in cache]),
        ):
            for name, x, y in zip(pm.Feasible._fields, cached, plain, strict=True):
                np.testing.assert_array_equal(np.broadcast_to(x, np.shape(y)), y, err_msg=name)
        f_grid = feasible_engine_torque(PAPER, dk, soc_grid, nominal=[c.take(k) for c in cache])
        grid = step(PAPER, dk, soc_grid, torque_grid, feasible=f_grid)
        for i in range(soc_grid.shape[0]):
            for j in range(torque_grid.shape[1]):
                one = step(PAPER, dk, float(soc_grid[i, 0]), float(torque_grid[0, j]))
                for name, x, y in zip(pm.StepResult._fields, grid, one, strict=True):
                    np.testing.assert_array_equal(np.asarray(x)[i, j], y, err_msg=name)
    # 3-D: (n_steps, n_soc, n_torque).
    cube = step(PAPER, d.reshape(-1, 1, 1), soc_grid[None], torque_grid[None])
    one = step(PAPER, d.take(7), 0.3, torque_grid[0, 3])
    np.testing.assert_array_equal(cube.soc_next[7, 2, 3], one.soc_next)
    d3 = d.reshape(-1, 1, 1)
    f3 = feasible_engine_torque(PAPER, d3, soc_grid[None], nominal=[c.reshape(-1, 1, 1) for c in cache])
    cube_cached = step(PAPER, d3, soc_grid[None], torque_grid[None], feasible=f3)
    for name, x, y in zip(pm.StepResult._fields, cube_cached, cube, strict=True):
        np.testing.assert_array_equal(x, y, err_msg=name)


def test_feasible_does_not_depend_on_the_batch() -> None:
    """The solver's iterations of a state depend on that state only: batch = one by one, bit for bit."""
    rng = np.random.default_rng(8)
    n = 150
    v = rng.uniform(0.0, 40.0, n)
    a = np.maximum(rng.uniform(-3.0, 3.0, n), -v)
    soc = np.where(rng.random(n) < 0.5, rng.uniform(0.0, 1.0, n), 1.0 - rng.uniform(0.0, 0.004, n))
    d = cycle_demand(PRIUS, v, a)
    soc = 0.4 + 0.4 * soc
    batch = feasible_engine_torque(PRIUS, d, soc)
    for k in range(0, n, 7):
        one = feasible_engine_torque(PRIUS, d.take(k), soc[k])
        for name, x, y in zip(pm.Feasible._fields, batch, one, strict=True):
            np.testing.assert_array_equal(np.asarray(x)[k], y, err_msg=name)
