"""The vectorised PPO trainer: the same agent alone, in a group and in SB3; SB3 zips; divergence per agent.

Tolerances: an agent's parameters after two updates agree within ``atol=1e-6, rtol=1e-5`` between
training alone and in a group of 3, and between this trainer and SB3's PPO with the same seed. The
first pair can match bit for bit, also with the paper's full config,
because every batched op computes each agent's slice alike. The output heads are a multiply-and-sum
for that reason. The second pair differs by float rounding (~1e-7 here). SB3 runs ``addmm`` on one
agent and this trainer ``baddbmm`` on stacked ones, and reductions sum in another order. Adam
amplifies that rounding with every minibatch step: with the paper's config (lr 0.01, 64 minibatches
per epoch) the parameters differ by ~1e-6 after one epoch, ~1e-5 after three and ~0.3 after ten.
So these tests take short rollouts (the tiny networks of test_agents_train).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from test_agents_train import TINY, creep_cycle, urban_cycle

from workbench.agents.ppo import build_model, probe_observations
from workbench.agents.training import training_env
from workbench.agents.vectorised import VectorisedPPO, train_group
from workbench.bench.equivalence import paired_tost
from workbench.config import ConfigError, PPOConfig, WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.paths import project_root

TUNED = project_root() / "studies" / "configs" / "ppo_tuned.toml"
ATOL, RTOL = 1e-6, 1e-5


def _cfg(*overrides: str, path: Path | None = None) -> WorkbenchConfig:
    return load_config(path, [*TINY, *overrides])


def _assert_same_params(mine: dict[str, torch.Tensor], theirs: dict[str, torch.Tensor]) -> None:
    assert sorted(mine) == sorted(theirs)
    for name in theirs:
        torch.testing.assert_close(mine[name], theirs[name], atol=ATOL, rtol=RTOL, msg=name)


def _sb3(cfg: WorkbenchConfig, cycles: list[Cycle], seed: int, steps: int) -> PPO:
    model = build_model(cfg.ppo, training_env(cycles, cfg), seed)
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model.learn(steps)


@pytest.mark.parametrize("path", [None, TUNED], ids=["paper", "tuned"])
def test_agent_alone_in_a_group_and_in_sb3_is_the_same_agent(path: Path | None) -> None:
    cfg = _cfg(path=path)
    cycles = [creep_cycle(), urban_cycle()]
    steps = 2 * cfg.ppo.n_steps * cfg.ppo.n_envs  # two rollouts and two updates
    alone = VectorisedPPO(cfg, [cycles], [3])
    group = VectorisedPPO(cfg, [[urban_cycle("other")], cycles, cycles], [7, 3, 11])
    alone.learn(steps)
    group.learn(steps)
    _assert_same_params(group.policy.state_dict(1), alone.policy.state_dict(0))
    assert not torch.equal(group.policy.state_dict(0)["log_std"], alone.policy.state_dict(0)["log_std"])

    reference = _sb3(cfg, cycles, 3, steps)
    _assert_same_params(alone.policy.state_dict(0), reference.policy.state_dict())
    result = alone.results()[0]
    assert result.timesteps == reference.num_timesteps == steps
    assert result.status == "FINISHED" and result.failure_reason is None
    assert set(result.last_losses) >= {"value_loss", "policy_gradient_loss", "approx_kl", "std"}
    assert all(math.isfinite(v) for v in result.last_losses.values())


def test_saved_zip_is_a_standard_sb3_ppo_acting_as_the_trainer(tmp_path: Path) -> None:
    cfg = _cfg()
    trainer = VectorisedPPO(cfg, [[creep_cycle()], [urban_cycle()]], [0, 1])
    trainer.learn(cfg.ppo.n_steps * cfg.ppo.n_envs)
    results = trainer.results(tmp_path)
    probe = probe_observations()
    expected = trainer.predict(probe)
    for k, result in enumerate(results):
        assert result.model_path is not None and result.model_path.exists()
        loaded = PPO.load(result.model_path, device="cpu")
        actions, _ = loaded.predict(probe, deterministic=True)
        np.testing.assert_allclose(actions, expected[k], atol=1e-6, rtol=0)
        assert loaded.num_timesteps == result.timesteps
        # the agent's Adam moments travel with it
        moments = loaded.policy.optimizer.state_dict()["state"]
        assert len(moments) == len(list(loaded.policy.parameters()))


def test_nan_in_one_agent_fails_that_agent_only() -> None:
    cfg = _cfg()
    cycles = [creep_cycle()]
    steps = 3 * cfg.ppo.n_steps * cfg.ppo.n_envs
    reference = VectorisedPPO(cfg, [cycles] * 3, [0, 1, 2])
    broken = VectorisedPPO(cfg, [cycles] * 3, [0, 1, 2])
    reference.iterate()
    broken.iterate()
    weight = broken.policy.names.index("mlp_extractor.policy_net.0.weight")
    with torch.no_grad():
        broken.policy.params[weight][1, 0, 0] = math.nan
    reference.learn(steps)
    broken.learn(steps)
    results = broken.results()
    assert [r.status for r in results] == ["FINISHED", "FAILED", "FINISHED"]
    reason = results[1].failure_reason
    assert reason is not None and "actions or values" in reason and "NaN" in reason
    assert results[1].model is None and results[1].model_path is None
    for k in (0, 2):
        _assert_same_params(broken.policy.state_dict(k), reference.policy.state_dict(k))
        assert results[k].episode_rewards == reference.results()[k].episode_rewards


def test_episode_budget_stops_each_agent_and_freezes_it() -> None:
    cfg = _cfg()
    short = Cycle.from_speed("short", np.concatenate([np.linspace(0, 6, 20), np.linspace(6, 0, 20)]))
    results = train_group(cfg, [[creep_cycle()], [short]], [0, 1], total_timesteps=10_000, max_episodes=4)
    for result in results:
        assert len(result.episode_rewards) == len(result.episode_end_timesteps) == 4
        assert result.episode_end_timesteps == sorted(result.episode_end_timesteps)
        assert result.model is not None and result.model.num_timesteps == result.timesteps
    # 2 envs, 64 steps per rollout: the 4th episode of 40 s ends at step 80 (2nd rollout), that of
    # 120 s at step 240 (4th rollout); each agent stops at the start of the next rollout
    rollout = cfg.ppo.n_steps * cfg.ppo.n_envs
    assert (results[0].timesteps, results[1].timesteps) == (4 * rollout, 2 * rollout)
    assert results[1].episode_cycle_ids == ["short"] * 4


def test_stopped_agent_keeps_its_parameters_while_the_group_trains() -> None:
    cfg = _cfg()
    short = Cycle.from_speed("short", np.concatenate([np.linspace(0, 6, 20), np.linspace(6, 0, 20)]))
    trainer = VectorisedPPO(cfg, [[creep_cycle()], [short]], [0, 1])
    trainer.learn(10_000, max_episodes=4)
    stopped = trainer.results()[1].model
    assert stopped is not None
    _assert_same_params(trainer.policy.state_dict(1), dict(stopped.policy.state_dict()))


def test_expert_initialisation_copies_the_expert() -> None:
    cfg = _cfg()
    expert = build_model(cfg.ppo, training_env([creep_cycle()], cfg), seed=5)
    trainer = VectorisedPPO(cfg, [[urban_cycle()], [urban_cycle()]], [0, 1], experts=[expert, None])
    for name, tensor in expert.policy.state_dict().items():
        assert torch.equal(trainer.policy.state_dict(0)[name], tensor)
    assert not torch.equal(trainer.policy.state_dict(1)["action_net.weight"], expert.policy.action_net.weight)


def test_train_group_rejects_bad_input() -> None:
    cfg = _cfg()
    with pytest.raises(ValueError, match="one cycle list per seed"):
        train_group(cfg, [[creep_cycle()]], [0, 1], total_timesteps=100)
    with pytest.raises(ValueError, match=r"agent 1 \(seed 4\) has no cycles"):
        train_group(cfg, [[creep_cycle()], []], [3, 4], total_timesteps=100)
    with pytest.raises(ValueError, match="total_timesteps must be positive"):
        train_group(cfg, [[creep_cycle()]], [0], total_timesteps=0)


def test_trainer_config_field() -> None:
    assert PPOConfig().trainer == "sb3"
    assert load_config(None, ["ppo.trainer=vectorised"]).ppo.trainer == "vectorised"
    with pytest.raises(ConfigError, match=r"ppo\.trainer"):
        load_config(None, ["ppo.trainer=jax"])


def test_equivalence_benchmark_tost_on_known_ratios() -> None:
    sb3 = [-10.0, -20.0, -40.0, -80.0, -160.0]
    same = paired_tost("same", sb3, sb3, margin=1.25)
    assert same.equivalent and same.ratio == 1.0 and same.n == 5
    # log ratios 0.05 +- 0.01: the geometric mean ratio e^0.05 = 1.051, well inside [0.8, 1.25]
    close = paired_tost(
        "close",
        [y * math.exp(0.05 + e) for y, e in zip(sb3, [-0.01, 0.0, 0.01, 0.0, 0.0], strict=True)],
        sb3,
        1.25,
    )
    assert close.equivalent and close.ratio == pytest.approx(math.exp(0.05)) and close.p_tost < 1e-6
    # every agent 1.5x the cost: a sure difference, so no equivalence and a paired test that rejects
    worse = paired_tost("worse", [1.5 * y * (1 + 0.01 * i) for i, y in enumerate(sb3)], sb3, 1.25)
    assert not worse.equivalent and worse.p_paired < 1e-4
    # a failed agent (NaN) drops its pair
    assert paired_tost("nan", [math.nan, *sb3[1:]], sb3, 1.25).n == 4
