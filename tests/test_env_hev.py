"""HybridEnergyEnv: API checks, spec, determinism, energy balance over a real cycle, rollout."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import polars as pl
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import workbench.envs
from workbench.config import ConfigError, EnvConfig, load_config
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain, vehicles_dir
from workbench.envs import (
    INFO_KEYS,
    BatchedHybridEnv,
    HybridEnergyEnv,
    action_to_engine_torque_nm,
    engine_torque_to_action,
    rollout,
)
from workbench.envs._kernel import (
    action_to_engine_power_kw,
    engine_power_to_action,
    ool_power_at_torque_kw,
    ool_torque_at_power_nm,
    power_action_map,
)
from workbench.envs.hev import action_max_torque_nm
from workbench.paths import maps_dir

REQUIRED_INFO_KEYS = (
    "t_s",
    "speed_m_per_s",
    "accel_m_per_s2",
    "soc",
    "soc_next",
    "engine_torque_requested_nm",
    "engine_torque_nm",
    "engine_speed_rpm",
    "engine_power_kw",
    "battery_power_kw",
    "battery_current_a",
    "mg1_torque_nm",
    "mg1_speed_rpm",
    "mg2_torque_nm",
    "mg2_speed_rpm",
    "wheel_power_kw",
    "friction_brake_power_kw",
    "fuel_rate_g_per_s",
    "fuel_g",
    "reward",
    "reward_fuel",
    "reward_soc",
    "binding_constraint",
)


def _cycle(name: str = "syn", n: int = 120, seed: int = 0, top: float = 25.0) -> Cycle:
    rng = np.random.default_rng(seed)
    speed = np.clip(np.cumsum(rng.normal(0.0, 0.7, n)), 0.0, top)
    speed[0] = speed[-1] = 0.0
    return Cycle.from_speed(name, speed)


CYCLES = [_cycle("a", 80, 1), _cycle("b", 60, 2), _cycle("c", 100, 3)]


def test_gymnasium_check_env_warnings_as_errors() -> None:
    env = HybridEnergyEnv(CYCLES)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env, skip_render_check=True)


def test_sb3_check_env_warnings_as_errors() -> None:
    env = HybridEnergyEnv(CYCLES)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sb3_check_env(env, warn=True)


def test_registered_and_default_cycle_is_udds() -> None:
    assert workbench.envs.ENV_ID in gym.registry
    env = gym.make("workbench/HEV-v0")
    _, info = env.reset(seed=0)
    assert info["cycle_id"] == "udds"
    env.close()


def test_make_with_arguments() -> None:
    env = gym.make(
        "workbench/HEV-v0", cycles=CYCLES[0], config=EnvConfig(vehicle="prius-nhw20", initial_soc=0.6)
    )
    obs, info = env.reset(seed=1)
    assert info == {"cycle_id": "a", "soc": 0.6}
    assert obs[2] == pytest.approx(0.2)


def test_info_keys_and_episode_length() -> None:
    env = HybridEnergyEnv(CYCLES[0])
    env.reset(seed=0)
    assert set(REQUIRED_INFO_KEYS) <= set(INFO_KEYS)
    steps = 0
    terminated = False
    while not terminated:
        _, reward, terminated, truncated, info = env.step(np.array([0.2], dtype=np.float32))
        assert not truncated
        assert tuple(info) == INFO_KEYS
        assert info["t_s"] == steps
        assert reward == pytest.approx(info["reward_fuel"] + info["reward_soc"])
        steps += 1
    assert steps == CYCLES[0].duration_s
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.array([0.0], dtype=np.float32))


def test_observation_normalisation_and_action_mapping() -> None:
    env = HybridEnergyEnv(Cycle.from_speed("lin", [9.0, 11.5, 11.5]), config=EnvConfig(initial_soc=0.4))
    obs, _ = env.reset(seed=0)
    np.testing.assert_allclose(obs, [2 * 9.0 / 45 - 1, 2.5 / 5, 2 * 0.4 - 1], rtol=1e-6)
    _, _, _, _, info = env.step(np.array([-1.0], dtype=np.float32))
    assert info["engine_torque_requested_nm"] == 0.0
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    assert info["engine_torque_requested_nm"] == pytest.approx(115.0)
    assert float(engine_torque_to_action(57.5)) == pytest.approx(0.0)


def test_on_off_action_map_stops_the_engine_below_zero_and_runs_it_above_its_minimum_torque() -> None:
    cfg = EnvConfig(action_map="on-off", engine_on_min_torque_nm=40.0)
    actions = np.array([-1.0, -0.3, 0.0, 1e-6, 0.5, 1.0, 3.0])
    expected = [0.0, 0.0, 0.0, 40.0 + 1e-6 * 75.0, 77.5, 115.0, 115.0]
    np.testing.assert_allclose(action_to_engine_torque_nm(actions, cfg), expected, rtol=0, atol=1e-12)
    env = HybridEnergyEnv(CYCLES[0], config=cfg)
    for a, t in zip(actions, expected, strict=True):
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.array([a], dtype=np.float64))
        assert info["engine_torque_requested_nm"] == pytest.approx(t, abs=1e-12)
    # the inverse: 0 Nm is off (-1); a torque below the running minimum becomes the minimum
    torques = np.array([0.0, 20.0, 40.0, 77.5, 115.0])
    back = action_to_engine_torque_nm(engine_torque_to_action(torques, cfg), cfg)
    np.testing.assert_allclose(back, [0.0, 40.0, 40.0, 77.5, 115.0], atol=1e-9)
    assert float(engine_torque_to_action(0.0, cfg)) == -1.0
    with pytest.raises(ValueError, match="engine_on_min_torque_nm"):
        HybridEnergyEnv(CYCLES[0], config=EnvConfig(action_map="on-off", engine_on_min_torque_nm=115.0))


def test_power_action_map_is_engine_power_on_the_ool_and_its_inverse_is_exact() -> None:
    """``"power"``: P = (a + 1) / 2 * P_max along the OOL, off below 6 kW; the inverse round-trips."""
    cfg = EnvConfig(action_map="power")
    pt = load_powertrain("paper")
    pmap = power_action_map(cfg, pt)
    ool = pt.ool
    assert pmap.top_power_kw == pytest.approx(float(np.interp(115.0, ool.torque_nm, ool.power_kw)))
    assert pmap.threshold_action == pytest.approx(2 * 6.0 / pmap.top_power_kw - 1.0, abs=1e-15)
    # power -> action -> power on a grid: exact up to rounding
    powers = np.linspace(0.0, pmap.top_power_kw, 2001)
    back = action_to_engine_power_kw(engine_power_to_action(powers, pmap), pmap)
    np.testing.assert_allclose(back, powers, rtol=0, atol=1e-12)
    # action -> torque: monotone, 0 (off) below the threshold, the OOL's torque at the power above it
    actions = np.linspace(-1.0, 1.0, 4001)
    torque = action_to_engine_torque_nm(actions, cfg, pt)
    assert np.all(np.diff(torque) >= 0.0)
    off = actions < pmap.threshold_action
    assert np.all(torque[off] == 0.0) and np.all(torque[~off] > 0.0)
    on_power = ool_power_at_torque_kw(torque[~off], pmap)
    np.testing.assert_allclose(on_power, (actions[~off] + 1.0) / 2.0 * pmap.top_power_kw, atol=1e-12)
    assert float(torque[-1]) == pytest.approx(115.0, abs=1e-12)
    t_on = float(ool_torque_at_power_nm(6.0, pmap))
    assert t_on == pytest.approx(57.3, abs=0.05)  # 6 kW at 1000 rpm, the OOL's lowest speed
    # torque -> action -> torque: exact for running torques, 0 is off, (0, T_on) is the smallest running
    running = np.linspace(t_on, 115.0, 2001)
    round_trip = action_to_engine_torque_nm(engine_torque_to_action(running, cfg, pt), cfg, pt)
    np.testing.assert_allclose(round_trip, running, rtol=0, atol=1e-12)
    assert np.all(np.diff(engine_torque_to_action(running, cfg, pt)) > 0.0)
    assert float(engine_torque_to_action(0.0, cfg, pt)) == -1.0
    assert float(engine_torque_to_action(20.0, cfg, pt)) == pmap.threshold_action
    assert float(action_to_engine_torque_nm(pmap.threshold_action, cfg, pt)) == pytest.approx(t_on, abs=1e-12)
    assert float(action_to_engine_torque_nm(np.nextafter(pmap.threshold_action, -1.0), cfg, pt)) == 0.0
    # the conditioning argument of the docstring: 10-50 kW spans 0.43 of the action on "linear", 1.58 here
    t_10_50 = ool_torque_at_power_nm(np.array([10.0, 50.0]), pmap)
    linear = engine_torque_to_action(t_10_50, EnvConfig())
    power = engine_torque_to_action(t_10_50, cfg, pt)
    np.testing.assert_allclose(linear, [0.574, 1.000], atol=5e-4)
    np.testing.assert_allclose(power, [-0.605, 0.977], atol=5e-4)
    # the env applies the same map, single float path and array path alike
    env = HybridEnergyEnv(CYCLES[0], config=cfg)
    for a in (-1.0, float(pmap.threshold_action), -0.2, 0.6, 1.0):
        env.reset(seed=0)
        _, _, _, _, info = env.step(np.array([a]))
        assert info["engine_torque_requested_nm"] == float(action_to_engine_torque_nm(a, cfg, pt))


def test_band_soc_observation_spans_the_working_band_and_keeps_its_box() -> None:
    """``"band"``: SOC 0.55-0.75 onto [-1, 1], not clipped inside the vehicle's SOC bounds."""
    cycle = Cycle.from_speed("lin", [9.0, 11.5, 11.5])
    cfg = EnvConfig(soc_observation="band")
    env = HybridEnergyEnv(cycle, config=cfg)
    for soc, want in ((0.55, -1.0), (0.6, -0.5), (0.65, 0.0), (0.75, 1.0), (0.5, -1.5), (0.9, 2.5)):
        obs, _ = env.reset(seed=0, options={"initial_soc": soc})
        assert float(obs[2]) == pytest.approx(want, abs=1e-6)
        assert env.observation_space.contains(obs)
        if 0.55 <= soc <= 0.75:
            assert -1.0 <= float(obs[2]) <= 1.0
    np.testing.assert_allclose(env.observation_space.low, [-1.0, -1.0, -6.5], rtol=1e-6)
    np.testing.assert_allclose(env.observation_space.high, [1.0, 1.0, 3.5], rtol=1e-6)
    for soc in (0.0, 1.0):  # the vehicle's bounds are the box's SOC bounds
        obs, _ = env.reset(seed=0, options={"initial_soc": soc})
        assert env.observation_space.contains(obs)
    prius = HybridEnergyEnv(cycle, config=dataclasses.replace(cfg, vehicle="prius-nhw20"))
    np.testing.assert_allclose(prius.observation_space.low[2], -2.5, rtol=1e-6)
    np.testing.assert_allclose(prius.observation_space.high[2], 1.5, rtol=1e-6)
    # the default is the paper's [0, 1] scaling, unchanged
    unit = HybridEnergyEnv(cycle, config=EnvConfig())
    obs, _ = unit.reset(seed=0, options={"initial_soc": 0.55})
    assert float(obs[2]) == pytest.approx(0.1, abs=1e-6)
    assert unit.observation_space == gym.spaces.Box(-1.0, 1.0, shape=(3,), dtype=np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env, skip_render_check=True)


def test_power_history_is_the_trailing_mean_of_the_wheel_power_over_the_past_only() -> None:
    """``power_history_s = W``: column 3 is 2 P / P_top - 1 of the mean P_req over the cycle's last W
    steps (the current one included), against the env's own per-step ``wheel_power_kw``; the first
    three columns are those of the env without the option."""
    cycle, window = CYCLES[0], 7
    cfg = EnvConfig(action_map="power", power_history_s=window)
    env, plain = (
        HybridEnergyEnv(cycle, config=cfg),
        HybridEnergyEnv(cycle, config=EnvConfig(action_map="power")),
    )
    top_kw = power_action_map(cfg, env.powertrain).top_power_kw
    assert top_kw == pytest.approx(50.58, abs=5e-3)
    obs, _ = env.reset(seed=0)
    plain_obs, _ = plain.reset(seed=0)
    assert env.observation_space.shape == (4,)
    seen, demand_kw = [], []
    rng = np.random.default_rng(3)
    for _ in range(cycle.duration_s):
        assert env.observation_space.contains(obs)
        np.testing.assert_array_equal(obs[:3], plain_obs)
        seen.append(float(obs[3]))
        action = rng.uniform(-1.0, 1.0, 1).astype(np.float32)
        obs, _, _, _, info = env.step(action)
        plain_obs, *_ = plain.step(action)
        demand_kw.append(info["wheel_power_kw"])  # fixed by the cycle: the step's P_req of eq. (1)
    assert any(p > 0 for p in demand_kw) and any(p < 0 for p in demand_kw)
    for t, got in enumerate(seen):
        past = demand_kw[max(0, t - window + 1) : t + 1]
        want = min(max(2.0 * (sum(past) / len(past)) / top_kw - 1.0, -1.0), 1.0)
        assert got == pytest.approx(want, abs=1e-6), t
    assert len(set(seen)) > 10
    # a cycle's history starts afresh in a pool: it never reaches into the cycle packed before it
    pool = HybridEnergyEnv([CYCLES[1], cycle], config=cfg).pool
    np.testing.assert_array_equal(pool.observation_va[pool.offsets[1] :], env.pool.observation_va)
    # the default is the paper's three columns
    assert HybridEnergyEnv(cycle).observation_space.shape == (3,)
    with pytest.raises(ValueError, match=r"power_history_s must be >= 0 steps .*got -5"):
        HybridEnergyEnv(cycle, config=EnvConfig(power_history_s=-5))


def test_unknown_or_bad_action_map_and_soc_observation_values_are_rejected() -> None:
    with pytest.raises(
        ConfigError, match=r"env\.action_map: 'powr' is not one of 'linear', 'on-off', 'power'"
    ):
        load_config(overrides=["env.action_map=powr"])
    with pytest.raises(ConfigError, match=r"env\.soc_observation: 'bnd' is not one of 'unit', 'band'"):
        load_config(overrides=["env.soc_observation=bnd"])
    assert load_config(overrides=["env.action_map=power", "env.soc_observation=band"]).env == EnvConfig(
        action_map="power", soc_observation="band"
    )
    cycle = CYCLES[0]
    with pytest.raises(ValueError, match="action_map must be one of linear, on-off, power, got 'torque'"):
        HybridEnergyEnv(cycle, config=EnvConfig(action_map="torque"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="soc_observation must be one of unit, band, got 'window'"):
        BatchedHybridEnv([cycle], config=EnvConfig(soc_observation="window"))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"engine_on_min_power_kw must be in \[0, 50\.580\) kW.*got 60\.0"):
        HybridEnergyEnv(cycle, config=EnvConfig(action_map="power", engine_on_min_power_kw=60.0))
    with pytest.raises(ValueError, match=r"engine_on_min_power_kw must be in .*got -1\.0"):
        BatchedHybridEnv([cycle], config=EnvConfig(action_map="power", engine_on_min_power_kw=-1.0))
    with pytest.raises(ValueError, match=r"soc_observation_low and soc_observation_high .* got 0\.7, 0\.6"):
        HybridEnergyEnv(cycle, config=EnvConfig(soc_observation_low=0.7, soc_observation_high=0.6))


def test_action_range_is_the_vehicles_action_max_torque(tmp_path: Path) -> None:
    """Eq. (8)'s T_max is the vehicle's ``engine.action_max_torque_nm``: at 100 Nm, a = 1 requests 100 Nm."""
    text = (
        (vehicles_dir() / "paper.toml")
        .read_text()
        .replace("action_max_torque_nm = 115.0", "action_max_torque_nm = 100.0")
    )
    path = tmp_path / "low.toml"
    path.write_text(text.replace('folder = "../maps"', f'folder = "{maps_dir()}"'))
    cfg = EnvConfig(vehicle=str(path))
    pt = load_powertrain(cfg.vehicle)
    assert action_max_torque_nm(cfg) == 100.0 and action_max_torque_nm() == 115.0
    assert float(action_to_engine_torque_nm(1.0, cfg)) == 100.0
    assert float(engine_torque_to_action(50.0, cfg)) == 0.0
    on_off = EnvConfig(vehicle=str(path), action_map="on-off", engine_on_min_torque_nm=40.0)
    assert float(action_to_engine_torque_nm(0.5, on_off)) == 70.0
    env = HybridEnergyEnv(CYCLES[0], config=cfg, powertrain=pt)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([1.0], dtype=np.float32))
    assert info["engine_torque_requested_nm"] == 100.0
    with pytest.raises(ValueError, match=r"engine_on_min_torque_nm must be in \[0, 100.0\)"):
        HybridEnergyEnv(CYCLES[0], config=dataclasses.replace(on_off, engine_on_min_torque_nm=100.0))


def test_soc_penalty_uses_soc_after_the_step() -> None:
    env = HybridEnergyEnv(CYCLES[0], config=EnvConfig(initial_soc=0.6))
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([-1.0], dtype=np.float32))
    assert info["reward_soc"] == pytest.approx(-1000.0 * (info["soc_next"] - 0.65) ** 2)


def _episode(env: HybridEnergyEnv, seed: int, actions: np.ndarray) -> tuple[str, np.ndarray]:
    _, info = env.reset(seed=seed)
    rewards = []
    for a in actions:
        _, r, terminated, _, _ = env.step(a)
        rewards.append(r)
        if terminated:
            break
    return info["cycle_id"], np.asarray(rewards)


def test_same_seed_same_rollout() -> None:
    actions = np.random.default_rng(9).uniform(-1, 1, (120, 1)).astype(np.float32)
    runs = [_episode(HybridEnergyEnv(CYCLES), 42, actions) for _ in range(2)]
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    ids = {_episode(HybridEnergyEnv(CYCLES), s, actions[:1])[0] for s in range(12)}
    assert len(ids) > 1  # sampled cycles depend on the seed


def test_sequential_cycle_order_and_options() -> None:
    env = HybridEnergyEnv(CYCLES, config=EnvConfig(cycle_order="sequential"))
    assert [env.reset()[1]["cycle_id"] for _ in range(4)] == ["a", "b", "c", "a"]
    assert env.reset(options={"cycle_id": "c"})[1]["cycle_id"] == "c"
    assert env.reset(options={"cycle_index": 1, "initial_soc": 0.5})[1] == {"cycle_id": "b", "soc": 0.5}
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"soc": 0.5})
    with pytest.raises(ValueError, match="outside the 'paper' vehicle's SOC bounds"):
        env.reset(options={"initial_soc": 1.5})


def _energy_balance(df: pl.DataFrame) -> tuple[float, float]:
    src = (df["fuel_power_kw"] - df["engine_loss_kw"] + df["battery_chemical_power_kw"]).sum()
    sink = (
        df["wheel_power_kw"]
        - df["unmet_power_kw"]
        + df["mg1_loss_kw"]
        + df["mg2_loss_kw"]
        + df["battery_loss_kw"]
        + df["friction_brake_power_kw"]
    ).sum()
    return float(src), float(sink)


@pytest.mark.realdata
def test_energy_balance_over_udds() -> None:
    """Fuel minus engine losses plus battery energy = wheel energy + losses + friction, within 0.1 %."""
    from workbench.data import load_cycle

    udds = load_cycle("udds")
    rng = np.random.default_rng(0)
    df = rollout(udds, lambda obs, t: rng.uniform(-1.0, 1.0, 1), seed=0)
    assert df.height == udds.duration_s
    src, sink = _energy_balance(df)
    assert src == pytest.approx(sink, rel=1e-3)
    assert df["unmet_power_kw"].sum() == 0.0  # UDDS is within the powertrain's reach
    # Wheel energy is the cycle's road load: kinetic energy returns to zero over UDDS.
    assert float(df["distance_m"][-1]) == pytest.approx(udds.distance_m, rel=1e-3)
    chem_kj = float(df["battery_chemical_power_kw"].sum())
    soc0, soc1 = float(df["soc"][0]), float(df["soc_next"][-1])
    assert chem_kj == pytest.approx(150.0 * 8.1 * 3.6 * (soc0 - soc1), rel=1e-9)


def test_rollout_with_torque_policy_and_metrics() -> None:
    df = rollout(CYCLES[2], lambda obs, t: 0.0, action_in_nm=True)
    assert df.columns == list(INFO_KEYS)
    assert (df["engine_torque_requested_nm"] == 0.0).all()
    assert df["fuel_g"].sum() == 0.0 or (df["binding_constraint"] != "none").any()
    from workbench.data.vehicles import load_powertrain
    from workbench.metrics import summarize

    b = load_powertrain("paper").params.battery
    m = summarize(df, b.capacity_ah, b.open_circuit_voltage_v)
    assert m.duration_s == CYCLES[2].duration_s
    assert m.final_soc == float(df["soc_next"][-1])
