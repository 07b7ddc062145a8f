"""DP baseline: exhaustive-search oracle, fast path = general path, env replay, grid convergence, cache."""

from __future__ import annotations

import dataclasses
import itertools
import math
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from workbench.baselines import dp as dp_module
from workbench.baselines._actions import build_action_table, torque_grid_nm
from workbench.baselines.dp import (
    GRID_TOLERANCE_PCT,
    REPLAY_TOLERANCE_PCT,
    DpGrid,
    dp_reference,
    dp_trajectory,
    run_dp,
    solve,
)
from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.powertrain import reward_terms, step

pytestmark = pytest.mark.realdata

# Accelerate, cruise, brake: engine-off, charging, boosting and regenerative steps all occur.
SHORT_SPEED_M_PER_S = np.array([0.0, 5.0, 11.0, 16.0, 17.0, 12.0, 6.0, 1.0])


_ENUMERATED: dict[tuple[str, EnvConfig, tuple[float, ...]], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}


def _enumerate(
    cycle: Cycle, env: EnvConfig, torques: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fuel, eq. (7) cost, final SOC) of every request sequence, each evaluated with the model."""
    key = (cycle.content_hash(), env, tuple(torques.tolist()))
    if key not in _ENUMERATED:
        pt = load_powertrain(env.vehicle)
        from workbench.powertrain import cycle_demand

        demand = cycle_demand(pt, cycle.speed_m_per_s, cycle.accel_m_per_s2)
        n = cycle.duration_s
        seqs = np.array(list(itertools.product(range(torques.size), repeat=n)))
        soc = np.full(seqs.shape[0], env.initial_soc)
        fuel = np.zeros(seqs.shape[0])
        reward_cost = np.zeros(seqs.shape[0])
        for k in range(n):
            r = step(pt, demand.take(np.full(seqs.shape[0], k)), soc, torques[seqs[:, k]])
            terms = reward_terms(r.fuel_rate_g_per_s, r.soc_next, env.soc_ref, env.soc_penalty_weight)
            reward_cost += -terms.reward
            fuel += r.fuel_rate_g_per_s
            soc = r.soc_next
        _ENUMERATED[key] = (fuel, reward_cost, soc)
    return _ENUMERATED[key]


def _exhaustive(
    cycle: Cycle, env: EnvConfig, torques: np.ndarray, objective: str, min_final_soc: float | None = None
) -> float:
    """Minimum cost over every request sequence (the oracle); ``min_final_soc`` as in ``solve``."""
    fuel, reward_cost, soc = _enumerate(cycle, env, torques)
    cost = reward_cost if objective == "reward" else fuel
    if objective == "fuel" and min_final_soc is None:
        min_final_soc = env.initial_soc
    if min_final_soc is not None:
        cost = np.where(soc >= min_final_soc - 1e-12, cost, np.inf)
    return float(cost.min())


@pytest.mark.parametrize("objective", ["reward", "fuel"])
def test_dp_equals_exhaustive_search_on_a_short_cycle(objective: str) -> None:
    cycle = Cycle.from_speed("short", SHORT_SPEED_M_PER_S)
    env = EnvConfig(initial_soc=0.64)  # below SOC_ref: the eq. (7) penalty is active
    grid = DpGrid(soc_step=0.0001, torque_step_nm=40.0)
    pt = load_powertrain(env.vehicle)
    torques = torque_grid_nm(pt, grid.torque_step_nm)
    assert torques.tolist() == [0.0, 40.0, 80.0, 115.0]
    best = _exhaustive(cycle, env, torques, objective)
    result = run_dp(cycle, env, grid, objective)
    # The replayed DP policy is one of the enumerated sequences, so it cannot beat the oracle ...
    assert result.replayed_cost >= best - 1e-9
    # ... and it finds the optimum; the DP's own (interpolated) cost agrees to the SOC-grid error.
    assert result.replayed_cost == pytest.approx(best, rel=1e-9, abs=1e-9)
    assert result.dp_cost == pytest.approx(best, rel=1e-3)


@pytest.mark.parametrize(
    ("objective", "min_final_soc"), [("fuel", 0.643), ("fuel", 0.64285), ("reward", 0.645)]
)
def test_a_terminal_bound_equals_exhaustive_search_on_a_short_cycle(
    objective: str, min_final_soc: float
) -> None:
    """``min_final_soc`` on a node, between nodes (acts as the node above) and with the eq. (7) cost."""
    cycle = Cycle.from_speed("short", SHORT_SPEED_M_PER_S)
    env = EnvConfig(initial_soc=0.64)
    grid = DpGrid(soc_step=0.0001, torque_step_nm=40.0)
    torques = torque_grid_nm(load_powertrain(env.vehicle), grid.torque_step_nm)
    node_above = math.ceil(round(min_final_soc / grid.soc_step, 6)) * grid.soc_step
    best = _exhaustive(cycle, env, torques, objective, node_above)
    assert best > _exhaustive(cycle, env, torques, objective)  # the bound binds
    result = run_dp(cycle, env, grid, objective, min_final_soc=min_final_soc)
    assert result.metrics.final_soc >= node_above - 1e-9
    assert result.replayed_cost == pytest.approx(best, rel=1e-9, abs=1e-9)


@pytest.mark.parametrize("soc_ref", [0.65, 0.6513])  # on a node (exact correction) and off the grid
def test_fast_path_equals_general_path(soc_ref: float) -> None:
    from workbench.data import load_cycle

    udds = load_cycle("udds")
    cycle = Cycle.from_speed("udds-150", udds.speed_m_per_s[:150])
    env = EnvConfig(soc_ref=soc_ref, initial_soc=0.649)
    grid = DpGrid(soc_step=0.002, torque_step_nm=5.0)
    fast = solve(cycle, env, grid)
    general = solve(cycle, env, grid, force_general=True)
    assert fast.fast_path and not general.fast_path
    finite = general.cost_to_go < dp_module.INFEASIBLE_COST
    np.testing.assert_array_equal(finite, fast.cost_to_go < dp_module.INFEASIBLE_COST)
    np.testing.assert_allclose(fast.cost_to_go[finite], general.cost_to_go[finite], rtol=1e-5, atol=1e-3)


def test_non_nominal_soc_nodes_are_exact_near_the_soc_bounds() -> None:
    """prius-nhw20 has SOC bounds [0.4, 0.8]; starting at 0.402, the DP lives on non-nominal nodes."""
    from workbench.data import load_cycle

    udds = load_cycle("udds")
    cycle = Cycle.from_speed("udds-120", udds.speed_m_per_s[:120])
    env = EnvConfig(vehicle="prius-nhw20", initial_soc=0.402)
    grid = DpGrid(soc_step=0.002, torque_step_nm=5.0)
    table = build_action_table(load_powertrain(env.vehicle), cycle, grid.torque_step_nm)
    nodes = dp_module.soc_nodes(table.pt, grid.soc_step)
    assert np.count_nonzero(~table.is_nominal(nodes)) >= 4
    for objective in ("reward", "fuel"):
        fast = solve(cycle, env, grid, objective)
        general = solve(cycle, env, grid, objective, force_general=True)
        assert fast.cost == pytest.approx(general.cost, rel=1e-5)
        result = run_dp(cycle, env, grid, objective)
        assert result.replayed_cost == pytest.approx(result.dp_cost, rel=0.01)  # coarse grid: 1 %


@pytest.fixture(scope="module")
def udds() -> Cycle:
    from workbench.data import load_cycle

    return load_cycle("udds")


@pytest.mark.parametrize("objective", ["reward", "fuel"])
def test_env_replay_gives_the_dp_cost_at_the_default_grid(udds: Cycle, objective: str) -> None:
    result = run_dp(udds, EnvConfig(), DpGrid(), objective)
    assert result.solution.fast_path
    assert abs(result.replayed_cost / result.dp_cost - 1.0) * 100 <= REPLAY_TOLERANCE_PCT
    traj = result.trajectory
    assert traj.height == udds.duration_s
    assert {"soc", "soc_next", "engine_torque_nm", "fuel_g", "reward", "binding_constraint"} <= set(
        traj.columns
    )
    assert (traj["binding_constraint"] != "infeasible").all()
    if objective == "fuel":  # charge-sustaining: ends at the initial SOC, within a fraction of a grid step
        assert 0.65 - 1e-9 <= result.metrics.final_soc <= 0.65 + DpGrid().soc_step


@pytest.mark.parametrize("action_map", ["linear", "power"])
def test_the_dp_policy_through_an_action_map_reaches_the_dp_optimum_and_both_envs_agree(
    udds: Cycle, action_map: str
) -> None:
    """The DP optimum needs no torque that a map cannot request: its policy, each torque turned into an
    action by the map's inverse and stepped through the single env as an action, costs what the DP's own
    torque replay costs (within the grid's tolerance), and the batched env stepped with those actions is
    the single env bit for bit. Under ``"power"`` every running torque the DP applies at or above the
    OOL's torque at ``engine_on_min_power_kw`` round-trips within 1e-12 Nm; those below it (too little
    power to be worth running) become that minimum, and the cost shows they do not matter."""
    from workbench.envs import BatchedHybridEnv, HybridEnergyEnv, engine_torque_to_action
    from workbench.envs._kernel import action_to_engine_torque_nm, ool_torque_at_power_nm, power_action_map

    cycle = Cycle.from_speed("udds-400s", udds.speed_m_per_s[:400])
    env = EnvConfig(action_map=action_map)  # type: ignore[arg-type]
    pt = load_powertrain(env.vehicle)
    result = run_dp(cycle, env)
    controller = result.solution.controller()
    single = HybridEnergyEnv(cycle, config=env, powertrain=pt)
    single.reset(seed=0)
    actions, torques, rewards, socs = [], [], [], []
    for k in range(cycle.duration_s):
        torque = controller(k, single.soc)
        action = float(engine_torque_to_action(torque, env, pt))
        _, reward, _, _, info = single.step(np.array([action]))
        actions.append(action)
        torques.append(torque)
        rewards.append(reward)
        socs.append(info["soc_next"])
    cost = -float(np.sum(rewards))
    assert abs(cost / result.dp_cost - 1.0) * 100 <= GRID_TOLERANCE_PCT
    assert abs(cost / result.replayed_cost - 1.0) * 100 <= GRID_TOLERANCE_PCT
    requested = action_to_engine_torque_nm(np.array(actions), env, pt)
    torques_nm = np.array(torques)
    if action_map == "power":
        t_on = float(ool_torque_at_power_nm(env.engine_on_min_power_kw, power_action_map(env, pt)))
        exact = (torques_nm == 0.0) | (torques_nm >= t_on)
        assert exact.mean() > 0.9
        bumped = ~exact
        np.testing.assert_allclose(requested[bumped], t_on, atol=1e-12)
    else:
        exact = np.ones(torques_nm.size, dtype=bool)
    np.testing.assert_allclose(requested[exact], torques_nm[exact], rtol=0, atol=1e-12)
    batched = BatchedHybridEnv([cycle, cycle], config=env, powertrain=pt)
    batched.reset()
    for k, action in enumerate(actions):
        _, reward_b, _, _ = batched.step(np.full((2, 1), action, dtype=np.float64))
        assert reward_b[0] == reward_b[1] == np.float32(rewards[k])
        if k < len(actions) - 1:
            assert float(batched.soc[0]) == socs[k]


def test_grid_convergence_halving_the_soc_step(udds: Cycle) -> None:
    coarse = solve(udds, EnvConfig(), DpGrid(soc_step=0.001))
    fine = solve(udds, EnvConfig(), DpGrid(soc_step=0.0005))
    assert abs(coarse.cost / fine.cost - 1.0) < 0.01
    assert abs(coarse.cost / fine.cost - 1.0) * 100 < GRID_TOLERANCE_PCT


def test_fuel_dp_equals_tuned_ecms_as_pontryagin_predicts(
    udds: Cycle, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With SOC-independent dynamics (eq. (5) with constant V_oc, r0) and fuel-only cost, the costate is
    constant, so ECMS with the right constant factor is optimal: DP and tuned ECMS must agree to the grid,
    each at its own final SOC (the yardstick), and the factor prices charge as the DP's cost-to-go does."""
    from workbench.baselines._actions import run_controller
    from workbench.baselines.ecms import battery_fuel_equivalent_g_per_soc, ecms_controller, tune_ecms
    from workbench.baselines.yardstick import evaluation_metrics

    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path)
    env = EnvConfig()
    pt = load_powertrain(env.vehicle)
    table = build_action_table(pt, udds, DpGrid().torque_step_nm)
    tuning = tune_ecms(table, "fuel", env)
    ecms = run_controller(udds, ecms_controller(table, tuning.factor, "fuel", env), env, pt)
    metrics = evaluation_metrics(ecms, udds, env)
    assert abs(metrics["gap_to_dp_pct"]) < GRID_TOLERANCE_PCT
    ecms_value_g_per_soc = tuning.factor * battery_fuel_equivalent_g_per_soc(table)
    assert ecms_value_g_per_soc == pytest.approx(metrics["charge_value_g_per_soc"], rel=0.02)


def test_dp_reference_is_cached_by_content(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path)
    cycle = Cycle.from_speed("short", SHORT_SPEED_M_PER_S)
    env = EnvConfig()
    grid = DpGrid(soc_step=0.002, torque_step_nm=5.0)
    first = dp_reference(cycle, env, "reward", grid)
    assert {"total_reward", "fuel_g", "battery_energy_change_kwh", "final_soc"} <= set(first)
    assert len(list(tmp_path.glob("*.json"))) == 1

    def no_solve(*args: object, **kwargs: object) -> None:
        raise AssertionError("dp_reference solved again instead of reading the cache")

    monkeypatch.setattr(dp_module, "run_dp", no_solve)
    assert dp_reference(cycle, env, "reward", grid) == first
    assert dp_trajectory(cycle, env, "reward", grid)["reward"].sum() == pytest.approx(first["total_reward"])
    # Another cycle content, env, grid or objective is another entry.
    keys = {
        dp_module.cache_key(cycle, env, grid, "reward"),
        dp_module.cache_key(Cycle.from_speed("short", SHORT_SPEED_M_PER_S * 0.9), env, grid, "reward"),
        dp_module.cache_key(cycle, dataclasses.replace(env, soc_penalty_weight=10.0), grid, "reward"),
        dp_module.cache_key(cycle, env, DpGrid(soc_step=0.001, torque_step_nm=5.0), "reward"),
        dp_module.cache_key(cycle, env, grid, "fuel"),
        dp_module.cache_key(cycle, env, grid, "fuel", min_final_soc=0.66),
    }
    assert len(keys) == 6
    # How a policy's action becomes torque is no part of the DP problem: the same entry.
    on_off = dataclasses.replace(env, action_map="on-off", engine_on_min_torque_nm=30.0)
    assert dp_module.cache_key(cycle, on_off, grid, "reward") in keys
    # Nor is the power map or what the policy observes (DP sees the exact SOC).
    power = dataclasses.replace(env, action_map="power", engine_on_min_power_kw=5.0)
    band = dataclasses.replace(env, soc_observation="band", soc_observation_low=0.5)
    assert dp_module.cache_key(cycle, power, grid, "reward") in keys
    assert dp_module.cache_key(cycle, band, grid, "reward") in keys
    history = dataclasses.replace(env, power_history_s=60)
    assert dp_module.cache_key(cycle, history, grid, "reward") in keys
    assert not list(tmp_path.glob("*.tmp"))


def test_processes_missing_the_dp_cache_together_each_write_their_own_temporary_file(
    tmp_path: Path,
) -> None:
    """Two processes solving the same missing entry at once both succeed and leave one entry.

    Their writes overlap for sure: after writing its trajectory each process names itself in a barrier
    folder and renames only once both have written, so with one shared temporary name one rename would
    fail (and a process that found the entry already cached would leave the other waiting: an error).
    """
    cache, barrier = tmp_path / "cache", tmp_path / "barrier"
    barrier.mkdir()
    code = textwrap.dedent(
        f"""
        import os
        import time
        from pathlib import Path
        import numpy as np
        import polars as pl
        from workbench.baselines import dp as dp_module
        from workbench.config import EnvConfig
        from workbench.cycles import Cycle
        dp_module.cache_dir = lambda: Path({str(cache)!r})
        write = pl.DataFrame.write_parquet
        def write_then_wait(self, *args, **kwargs):
            write(self, *args, **kwargs)
            Path({str(barrier)!r}, str(os.getpid())).touch()
            deadline = time.monotonic() + 300
            while len(list(Path({str(barrier)!r}).iterdir())) < 2:
                assert time.monotonic() < deadline, "the other process never wrote its trajectory"
                time.sleep(0.01)
        pl.DataFrame.write_parquet = write_then_wait
        cycle = Cycle.from_speed("short", np.array({SHORT_SPEED_M_PER_S.tolist()!r}))
        grid = dp_module.DpGrid(soc_step=0.002, torque_step_nm=5.0)
        print(dp_module.dp_reference(cycle, EnvConfig(), "reward", grid)["total_reward"])
        """
    )
    procs = [
        subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [err.decode()[-2000:] for _, err in outs]
    assert outs[0][0] == outs[1][0]
    assert len(list(cache.glob("*.json"))) == 1 and len(list(cache.glob("*.parquet"))) == 1
    assert not list(cache.glob("*.tmp"))
    assert len(list(barrier.iterdir())) == 2  # both solved and wrote


def test_bad_arguments_are_named() -> None:
    with pytest.raises(ValueError, match="soc_step"):
        DpGrid(soc_step=0.0)
    cycle = Cycle.from_speed("short", SHORT_SPEED_M_PER_S)
    with pytest.raises(ValueError, match="objective 'cost'"):
        solve(cycle, objective="cost")
    with pytest.raises(ValueError, match=r"min_final_soc 1\.2"):
        solve(cycle, objective="fuel", min_final_soc=1.2)
