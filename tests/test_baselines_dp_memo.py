"""The DP's per-cycle tables memoised across solves (workbench.baselines._memo): a memoised solve equals a
fresh one bit for bit, the memo is read-only, and its byte budget drops the least recently used."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.baselines import dp as dp_module
from workbench.baselines._memo import ByteLru, freeze
from workbench.baselines.dp import DpGrid, run_dp, solve
from workbench.config import EnvConfig
from workbench.cycles import Cycle


@pytest.fixture
def cycle() -> Cycle:
    from workbench.data import load_cycle

    return Cycle.from_speed("udds-400", load_cycle("udds").speed_m_per_s[:400])


@pytest.mark.realdata
def test_a_solve_from_the_memo_equals_a_fresh_one_at_every_bound(cycle: Cycle) -> None:
    env = EnvConfig(initial_soc=0.6)  # low enough that nodes near soc_min are non-nominal and used
    grid = DpGrid(soc_step=0.002, torque_step_nm=5.0)
    dp_module._TABLES.clear()
    dp_module._SPECIAL.clear()
    solve(cycle, env, grid, min_final_soc=0.58)
    for bound in (0.58, 0.61, None):
        hits = dp_module._TABLES.hits
        memoised = run_dp(cycle, env, grid, min_final_soc=bound)
        assert dp_module._TABLES.hits == hits + 1
        dp_module._TABLES.clear()
        dp_module._SPECIAL.clear()
        fresh = run_dp(cycle, env, grid, min_final_soc=bound)
        np.testing.assert_array_equal(memoised.solution.cost_to_go, fresh.solution.cost_to_go)
        assert memoised.trajectory.equals(fresh.trajectory)
    assert dp_module._SPECIAL.n_bytes > 0  # the special nodes were exercised
    other = dataclasses_replace_weight(env)
    solve(cycle, other, grid)
    assert dp_module._SPECIAL.misses >= 2  # another penalty weight is another entry


def dataclasses_replace_weight(env: EnvConfig) -> EnvConfig:
    import dataclasses

    return dataclasses.replace(env, soc_penalty_weight=env.soc_penalty_weight * 3.0)


@pytest.mark.realdata
def test_the_memoised_tables_are_read_only(cycle: Cycle) -> None:
    sol = solve(cycle, EnvConfig(initial_soc=0.6), DpGrid(soc_step=0.002, torque_step_nm=5.0))
    with pytest.raises(ValueError, match="read-only"):
        sol.table.fuel_g[0, 0] = 0.0
    for tables, _ in dp_module._SPECIAL._entries.values():
        assert not any(a.flags.writeable for a in tables[0])


def test_the_byte_budget_drops_the_least_recently_used() -> None:
    memo: ByteLru[np.ndarray] = ByteLru(max_bytes=100)

    def value(n: int) -> tuple[np.ndarray, int]:
        return freeze(np.zeros(n, dtype=np.uint8))

    memo.get("a", lambda: value(40))
    memo.get("b", lambda: value(40))
    memo.get("a", lambda: value(40))  # a hit makes a the most recent
    memo.get("c", lambda: value(40))
    assert list(memo._entries) == ["a", "c"]
    assert memo.n_bytes == 80 and memo.hits == 1 and memo.misses == 3
    big = memo.get("d", lambda: value(101))  # larger than the budget: returned, not kept
    assert big.size == 101 and "d" not in memo._entries and memo.n_bytes == 80
