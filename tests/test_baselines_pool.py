"""On every pool cycle: DP <= ECMS, A-ECMS, rule and any other policy through the env (eq. (7) cost).

Grid: SOC step 0.002 and 5 Nm torque steps (coarser than the default 0.001 / 1 Nm, to keep the 22 cycles
within the test budget); every controller picks from the same 5 Nm grid. At this grid the DP's own
cost lies within 0.7 % above the env replay of its policy (measured on the pool), hence the tolerances.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from workbench.baselines._actions import build_action_table, evaluate_controllers
from workbench.baselines.dp import DpGrid, solve
from workbench.baselines.ecms import aecms_controller, ecms_controller, tune_ecms
from workbench.baselines.rule import rule_controller
from workbench.config import EnvConfig
from workbench.data.vehicles import load_powertrain

pytestmark = pytest.mark.realdata

POOL_GRID = DpGrid(soc_step=0.002, torque_step_nm=5.0)
BEAT_TOLERANCE_PCT = 0.5  # no policy's cost may be lower than the DP replay's by more than this
OWN_COST_TOLERANCE_PCT = 1.0  # the DP's own (interpolated) cost may exceed a policy's by at most this


def _pool_ids() -> list[str]:
    """The committed pool manifest's cycles (``data/pool.json``): a missing or broken manifest is an error
    at collection; the cycles themselves need the ingest (the ``realdata`` mark)."""
    from workbench.data import load_pool

    return list(load_pool().cycle_ids)


def _random_controller(seed: int) -> Callable[[int, float], float]:
    rng = np.random.default_rng(seed)
    return lambda k, soc: float(rng.uniform(0.0, 115.0))


@pytest.mark.parametrize("cycle_id", _pool_ids())
def test_dp_is_not_beaten_on_pool_cycle(cycle_id: str) -> None:
    from workbench.data import load_cycle

    cycle = load_cycle(cycle_id)
    env = EnvConfig()
    pt = load_powertrain(env.vehicle)
    sol = solve(cycle, env, POOL_GRID, "reward", pt)
    table = build_action_table(pt, cycle, POOL_GRID.torque_step_nm)
    tuning = tune_ecms(table, "reward", env)
    controllers = {
        "dp": sol.controller(),
        "ecms": ecms_controller(table, tuning.factor, "reward", env),
        "aecms": aecms_controller(table, "reward", env),
        "rule": rule_controller(table, env.initial_soc),
        **{f"constant:{t:g}": (lambda k, soc, t=t: t) for t in (0.0, 40.0, 80.0, 115.0)},
        **{f"random:{s}": _random_controller(s) for s in (1, 2)},
    }
    episodes = evaluate_controllers(cycle, list(controllers.values()), env, pt)
    cost = {name: -e.total_reward for name, e in zip(controllers, episodes, strict=True)}
    dp_cost = cost.pop("dp")
    assert abs(sol.cost / dp_cost - 1.0) * 100 <= OWN_COST_TOLERANCE_PCT
    for name, c in cost.items():
        assert c >= dp_cost * (1.0 - BEAT_TOLERANCE_PCT / 100), f"{name} beats DP: {c:.3f} < {dp_cost:.3f}"
        assert sol.cost <= c * (1.0 + OWN_COST_TOLERANCE_PCT / 100), f"DP's own cost above {name}"
    for name in ("ecms", "aecms", "rule"):
        assert dp_cost <= cost[name], f"{name} ({cost[name]:.3f}) below DP ({dp_cost:.3f})"
