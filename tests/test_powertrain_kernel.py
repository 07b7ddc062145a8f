"""The compiled kernel's building blocks: against numpy (exact equality), closed forms, its named indices."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workbench.data.vehicles import load_powertrain
from workbench.powertrain import cycle_demand, feasible_engine_torque
from workbench.powertrain import kernel as kn
from workbench.powertrain import model as pm
from workbench.powertrain.model import pack_feasible

PAPER = load_powertrain("paper")
TABLES = kn.kernel_tables(PAPER)


def _interp_all(
    x: np.ndarray, xp: np.ndarray, fp: np.ndarray, starts: np.ndarray, scale: float
) -> np.ndarray:
    slopes = np.zeros(xp.size)
    slopes[:-1] = (fp[1:] - fp[:-1]) / (xp[1:] - xp[:-1])
    return np.array([kn.interp_at(kn.locate(v, xp, starts, scale), v, xp, fp, slopes) for v in x])


@pytest.mark.parametrize(
    ("x_row", "f_row", "scale_at"),
    [
        (kn.OOL_TORQUE, kn.OOL_SPEED, kn.S_OOL_T_SCALE),
        (kn.OOL_TORQUE, kn.OOL_FUEL, kn.S_OOL_T_SCALE),
        (kn.OOL_POWER, kn.OOL_TORQUE, kn.S_OOL_P_SCALE),
    ],
)
def test_interp_equals_numpy_on_the_ool_tables(x_row: int, f_row: int, scale_at: int) -> None:
    xp, fp = TABLES.ool[x_row], TABLES.ool[f_row]
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.uniform(xp[0] - 5.0, xp[-1] + 5.0, 3000),
            xp,  # every node exactly
            np.nextafter(xp, np.inf),
            np.nextafter(xp, -np.inf),
            [np.nan, -np.inf, np.inf],
        ]
    )
    starts = kn.bucket_index(xp)
    ours = _interp_all(x, xp, fp, starts, float(TABLES.scalars[scale_at]))
    np.testing.assert_array_equal(ours, np.interp(x, xp, fp))


def test_locate_is_exact_whatever_the_bucket_index() -> None:
    """The bucket index only sets where the walk starts: a wrong or useless index gives the same node."""
    xp = TABLES.mg1[kn.MG1_SPEED_ROW]
    x = np.random.default_rng(1).uniform(xp[0], xp[-1], 500)
    scale = float(TABLES.scalars[kn.S_MG1_SCALE])
    truth = np.searchsorted(xp, x, side="right") - 1
    for starts in (
        kn.bucket_index(xp),
        np.zeros(7, dtype=np.int64),
        np.full(400, xp.size - 1, dtype=np.int64),
    ):
        got = np.array([kn.locate(v, xp, starts, scale) for v in x])
        np.testing.assert_array_equal(got, truth)


def test_step_writes_every_output_column_through_its_named_index() -> None:
    named = {n: getattr(kn, n) for n in dir(kn) if n.startswith("O_") and n != "O_REWARD"}
    assert sorted(named.values()) == list(range(kn.N_STEP_FLOATS))  # one name per column, none shared
    d = cycle_demand(PAPER, np.array([0.0, 8.0, 15.0, 12.0]), np.array([1.0, 2.0, -1.0, -3.0]))
    soc = np.array([0.5, 0.5, 0.3, 0.9])
    requested = np.array([0.0, 40.0, 80.0, 20.0])
    feas_f, feas_i = pack_feasible(feasible_engine_torque(PAPER, d, soc))
    out = np.full((4, kn.N_STEP_FLOATS), np.nan)
    on = np.empty(4, dtype=np.bool_)
    code = np.empty(4, dtype=np.int8)
    t = TABLES
    kn.step_array(t.scalars, t.ool, t.ool_torque_index, t.mg1, t.mg1_speed_index,
                  kn.pack_demand(d._asdict(), 4), feas_f, feas_i, soc, requested, out, on, code)  # fmt: skip
    assert not np.isnan(out).any()
    np.testing.assert_array_equal(out[:, kn.O_SOC], soc)
    np.testing.assert_array_equal(out[:, kn.O_ENGINE_TORQUE_REQUESTED], requested)
    np.testing.assert_array_equal(out[:, kn.O_WHEEL_POWER], d.wheel_power_kw)


def test_constraint_names_match_their_codes() -> None:
    codes = {name: getattr(kn, name.upper()) for name in kn.CONSTRAINT_NAMES}
    assert codes == {name: code for code, name in enumerate(kn.CONSTRAINT_NAMES)}
    assert pm.CONSTRAINT_NAMES is kn.CONSTRAINT_NAMES


def test_battery_current_and_power_are_inverse_eq4_eq5() -> None:
    v, r0 = 150.0, 0.25
    for p_kw in (-21.0, -3.0, 0.0, 4.5, 21.0):
        i = kn.battery_current_from_power_a(v, r0, p_kw)
        assert i == pytest.approx(
            (v - math.sqrt(v * v - 4.0 * r0 * p_kw * 1e3)) / (2.0 * r0), rel=1e-12, abs=1e-12
        )
        assert kn.battery_power_from_current_kw(v, r0, i) == pytest.approx(p_kw, rel=1e-12, abs=1e-12)


def test_nominal_battery_bounds_are_the_bounds_away_from_the_soc_limits() -> None:
    sc = TABLES.scalars
    assert kn.nominal_battery_bounds(sc) == kn.battery_bounds(sc, 0.5)
    p_lo, p_hi, lo_code, hi_code = kn.nominal_battery_bounds(sc)
    assert (lo_code, hi_code) == (kn.BATTERY_POWER, kn.BATTERY_CURRENT)  # paper: -21 kW, 200 A at 150 V
    assert p_lo == -21.0 and p_hi == pytest.approx(1e-3 * (150.0 * 200.0 - 0.25 * 200.0**2))


def test_cache_hit_takes_the_first_cache_with_equal_bounds() -> None:
    lo, hi = np.array([-21.0, -10.0, -21.0]), np.array([20.0, 20.0, 20.0])
    assert kn.cache_hit(-21.0, 20.0, lo, hi) == 0
    assert kn.cache_hit(-10.0, 20.0, lo, hi) == 1
    assert kn.cache_hit(-10.0, 19.0, lo, hi) == -1


def test_soc_penalty_is_the_reward_soc_term_eq7() -> None:
    soc = np.array([0.2, 0.6, 0.65, 0.7, 1.0])
    penalty = pm.soc_penalty(soc, 0.65, 1000.0)
    np.testing.assert_allclose(penalty, 1000.0 * np.minimum(soc - 0.65, 0.0) ** 2, rtol=1e-15)
    np.testing.assert_array_equal(-penalty, pm.reward_terms(np.zeros(5), soc, 0.65, 1000.0).reward_soc)
