"""BatchedHybridEnv: SB3 VecEnv semantics and bit-identical results to N single envs."""

from __future__ import annotations

import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.envs import BatchedHybridEnv, HybridEnergyEnv


def _cycle(name: str, n: int, seed: int) -> Cycle:
    rng = np.random.default_rng(seed)
    speed = np.clip(np.cumsum(rng.normal(0.0, 0.9, n)), 0.0, 30.0)
    return Cycle.from_speed(name, speed)


POOL = [_cycle("a", 40, 1), _cycle("b", 25, 2), _cycle("c", 33, 3)]


@pytest.mark.parametrize(
    ("order", "preset", "action_map", "soc_observation", "power_history_s"),
    [
        ("sampled", "paper", "linear", "unit", 0),
        ("sequential", "paper", "linear", "unit", 0),
        ("sampled", "prius-nhw20", "linear", "unit", 0),
        ("sequential", "prius-nhw20", "linear", "unit", 0),
        ("sampled", "paper", "on-off", "unit", 0),
        ("sampled", "paper", "power", "unit", 0),
        ("sequential", "prius-nhw20", "power", "band", 0),
        ("sampled", "paper", "linear", "band", 0),
        ("sampled", "paper", "power", "band", 10),
    ],
)
def test_batched_equals_single_envs_exactly(
    order: str, preset: str, action_map: str, soc_observation: str, power_history_s: int
) -> None:
    n_envs, n_steps, seed = 5, 150, 11
    cfg = EnvConfig(
        vehicle=preset,
        cycle_order=order,  # type: ignore[arg-type]
        initial_soc=0.6,
        action_map=action_map,  # type: ignore[arg-type]
        soc_observation=soc_observation,  # type: ignore[arg-type]
        power_history_s=power_history_s,
    )
    sets = [POOL, POOL[:2], [POOL[2]], POOL, POOL[::-1]]
    batched = BatchedHybridEnv(sets, config=cfg, full_info=True)
    singles = DummyVecEnv([lambda s=s: HybridEnergyEnv(s, config=cfg) for s in sets])  # type: ignore[misc]
    assert isinstance(batched, VecEnv)
    batched.seed(seed)
    singles.seed(seed)
    np.testing.assert_array_equal(batched.reset(), singles.reset())
    rng = np.random.default_rng(0)
    episodes = 0
    for _ in range(n_steps):
        actions = rng.uniform(-1.0, 1.0, (n_envs, 1)).astype(np.float32)
        ob, rb, db, ib = batched.step(actions)
        os_, rs, ds, is_ = singles.step(actions)
        np.testing.assert_array_equal(ob, os_)
        np.testing.assert_array_equal(rb, rs)
        np.testing.assert_array_equal(db, ds)
        for i in range(n_envs):
            if ds[i]:
                episodes += 1
                np.testing.assert_array_equal(ib[i]["terminal_observation"], is_[i]["terminal_observation"])
                assert ib[i]["TimeLimit.truncated"] == is_[i]["TimeLimit.truncated"]
            for key, value in is_[i].items():
                if key in ("terminal_observation", "episode"):
                    continue
                assert ib[i][key] == value, (i, key)
    assert episodes >= 10  # auto-resets were exercised
    assert batched.observation_space.shape == (3 + (power_history_s > 0),)


def test_lightweight_infos_and_episode_stats() -> None:
    env = BatchedHybridEnv.from_pool(POOL, 3, config=EnvConfig(cycle_order="sequential"))
    env.seed(0)
    obs = env.reset()
    assert obs.shape == (3, 3) and obs.dtype == np.float32
    total = np.zeros(3)
    for t in range(POOL[0].duration_s):
        obs, rewards, dones, infos = env.step(np.zeros((3, 1), dtype=np.float32))
        total += rewards
        assert rewards.dtype == np.float32
        if t < POOL[0].duration_s - 1:
            assert not dones.any() and infos == [{}, {}, {}]
    assert dones.all()
    for i in range(3):
        ep = infos[i]["episode"]
        assert ep["l"] == POOL[0].duration_s
        assert ep["r"] == pytest.approx(total[i], rel=1e-5)
        assert infos[i]["episode_cycle_id"] == "a"
        assert infos[i]["episode_fuel_g"] >= 0.0
        assert infos[i]["terminal_observation"].shape == (3,)
    assert env.cycle_ids == ["b", "b", "b"]  # sequential: next episode started on the next cycle
    np.testing.assert_allclose(env.soc, 0.65)


def test_get_attr_and_set_attr_honour_indices() -> None:
    env = BatchedHybridEnv([POOL[0], POOL[1], POOL[2]])
    env.reset()
    env.step_torque(np.array([0.0, 115.0, 60.0]))
    soc = env.soc
    assert len(set(soc.tolist())) == 3  # the envs' SOCs differ
    assert env.get_attr("soc", [2, 0]) == [soc[2], soc[0]]
    assert env.get_attr("cycle_ids", 1) == ["b"]
    assert env.get_attr("config", [0, 2]) == [env.config, env.config]  # shared by all envs
    with pytest.raises(IndexError, match="out of range"):
        env.get_attr("soc", [3])
    with pytest.raises(ValueError, match="for envs \\[1\\] only"):
        env.set_attr("full_info", True, indices=[1])
    assert env.full_info is False
    env.set_attr("full_info", True, indices=[2, 0, 1])  # all envs
    assert env.get_attr("full_info") == [True, True, True]
    with pytest.raises(AttributeError, match="per-env state"):
        env.set_attr("last_soc_change", np.zeros(3))


def test_step_torque_and_bad_options() -> None:
    env = BatchedHybridEnv([POOL[0], POOL[1]])
    env.reset()
    _, rewards, _, _ = env.step_torque(np.array([0.0, 115.0]))
    assert rewards[0] >= rewards[1]  # engine off burns nothing; 115 Nm burns fuel
    env.set_options({"cycle_id": "a"})
    with pytest.raises(ValueError, match="does not take reset options"):
        env.reset()
    with pytest.raises(ValueError, match="at least one env"):
        BatchedHybridEnv([])


@pytest.mark.parametrize("action_map", ["linear", "on-off", "power"])
def test_a_step_reads_no_vehicle_file(action_map: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Envs look their vehicle up once: a step under any action map reads no vehicle file (reading the
    TOML on every step cost the batched env most of its speed)."""
    import workbench.envs._kernel as kernel_module

    config = EnvConfig(action_map=action_map)  # type: ignore[arg-type]
    batched = BatchedHybridEnv([POOL, POOL, POOL], config=config)
    single = HybridEnergyEnv(POOL, config=config)
    batched.reset()
    single.reset(seed=0)

    def no_file(*_args: object, **_kwargs: object) -> None:
        raise AssertionError("a step read the vehicle file")

    monkeypatch.setattr(kernel_module, "load_powertrain", no_file)
    for action in (-0.5, 0.2, 0.9):
        batched.step(np.full((3, 1), action, dtype=np.float32))
        single.step(np.array([action], dtype=np.float32))
