"""The vectorised TD3 and SAC trainer: the same agent alone, in a group and in SB3; SB3's gradient
steps; SB3 zips; divergence and episode budgets per agent.

Tolerances: an agent's parameters after 400 env steps (168 gradient steps; TD3: 84 actor and target
updates) agree within ``atol=1e-6`` between training alone and in a group of 3 (they match bit for bit
here: every batched op computes each agent's slice alike, the output heads are a multiply-and-sum for
that reason), and within ``atol=1e-5`` between this trainer and SB3's TD3 or SAC with the same seed
(~4e-7 here: SB3 runs ``addmm`` on one agent, this trainer ``baddbmm`` on stacked ones, reductions sum
in another order, and Adam carries that rounding on). SB3's ``train`` from the same parameters, replay
buffer and random state agrees within ``atol=1e-5`` after four gradient steps: ~1e-7 for TD3; for SAC
one weight of a critic differs by 6e-6 from the first step on and no more after (its gradient is near
Adam's eps, where the first step ``lr * g / (|g| + eps)`` magnifies rounding), the others by ~1e-7.
A wrong term would move whole layers by about the learning rate, 1e-2 here.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.logger import Logger
from test_agents_train import TINY, creep_cycle, tiny_config, urban_cycle

from workbench import agents
from workbench.agents.offpolicy import build_offpolicy_model
from workbench.agents.ppo import probe_observations
from workbench.agents.training import training_env
from workbench.agents.vectorised_offpolicy import VectorisedOffPolicy, train_group
from workbench.config import WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.tags import GROUP_SIZE, TRAINER

SMALL = ("offpolicy.buffer_size=5000", "offpolicy.batch_size=32", "offpolicy.learning_starts=64")
GROUP_ATOL, SB3_ATOL, STEP_ATOL = 1e-6, 1e-5, 1e-5
CLASSES: dict[str, type[TD3 | SAC]] = {"td3": TD3, "sac": SAC}
LOSSES = {
    "td3": {"critic_loss", "actor_loss"},
    "sac": {"critic_loss", "actor_loss", "ent_coef", "ent_coef_loss"},
}


def _cfg(*overrides: str, algo: str = "td3") -> WorkbenchConfig:
    return load_config(None, [*TINY, f"agent.algo={algo}", *SMALL, *overrides])


def _max_diff(mine: dict[str, torch.Tensor], theirs: dict[str, torch.Tensor]) -> float:
    assert sorted(mine) == sorted(theirs)
    return max(float((mine[name] - theirs[name]).abs().max()) for name in theirs)


def _sb3(cfg: WorkbenchConfig, cycles: list[Cycle], seed: int) -> TD3 | SAC:
    model = build_offpolicy_model(cfg, training_env(cycles, cfg), seed)
    assert isinstance(model, CLASSES[cfg.agent.algo])
    model.set_logger(Logger(folder=None, output_formats=[]))
    return model


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_agent_alone_in_a_group_and_in_sb3_is_the_same_agent(algo: str) -> None:
    cfg = _cfg(algo=algo)
    cycles = [creep_cycle(), urban_cycle()]
    steps = 400  # 32 warm-up steps of 2 envs, then 168 gradient steps
    alone = VectorisedOffPolicy(cfg, [cycles], [3])
    group = VectorisedOffPolicy(cfg, [[urban_cycle("other")], cycles, cycles], [7, 3, 11])
    alone.learn(steps)
    group.learn(steps)
    start = dict(_sb3(cfg, cycles, 3).policy.state_dict())
    assert _max_diff(alone.nets.state_dict(0), start) > 1e-3  # it learned
    assert _max_diff(group.nets.state_dict(1), alone.nets.state_dict(0)) <= GROUP_ATOL
    assert _max_diff(group.nets.state_dict(2), alone.nets.state_dict(0)) > 1e-3  # seeds matter

    reference = _sb3(cfg, cycles, 3).learn(steps)
    assert _max_diff(alone.nets.state_dict(0), dict(reference.policy.state_dict())) <= SB3_ATOL
    replay, buffer = alone.replay(0), reference.replay_buffer
    assert buffer is not None and len(replay["obs"]) == buffer.pos == steps // cfg.ppo.n_envs
    columns = (("obs", buffer.observations), ("actions", buffer.actions), ("rewards", buffer.rewards))
    for name, theirs in columns:
        np.testing.assert_allclose(replay[name], theirs[: buffer.pos], atol=SB3_ATOL, rtol=0, err_msg=name)
    result = alone.results()[0]
    assert result.timesteps == reference.num_timesteps == steps
    assert result.model is not None and result.model._n_updates == reference._n_updates == 168
    assert result.status == "FINISHED" and result.failure_reason is None
    assert set(result.last_losses) == LOSSES[algo]
    assert all(math.isfinite(v) for v in result.last_losses.values())


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_batched_gradient_steps_are_sb3s_train(algo: str) -> None:
    """Four gradient steps (TD3: two critic-only, two with the actor and Polyak) on one replay buffer."""
    cfg = _cfg(algo=algo)
    cycles = [creep_cycle()]
    mine = VectorisedOffPolicy(cfg, [cycles], [3])
    for _ in range(40):  # warm-up transitions into the buffer
        mine.step()
    sb3 = _sb3(cfg, cycles, 3)
    buffer, replay = sb3.replay_buffer, mine.replay(0)
    assert buffer is not None
    n = len(replay["obs"])
    assert n == 40
    buffer.observations[:n] = replay["obs"]
    buffer.next_observations[:n] = replay["next_obs"]
    buffer.actions[:n] = replay["actions"]
    buffer.rewards[:n] = replay["rewards"]
    buffer.dones[:n] = replay["dones"]
    buffer.pos = n
    np.random.set_state(mine._agents[0].rng.get_state())  # SB3 samples from the global generators
    torch.set_rng_state(mine._agents[0].generator.get_state())
    assert _max_diff(mine.nets.state_dict(0), dict(sb3.policy.state_dict())) == 0.0
    for _ in range(4):
        sb3.train(gradient_steps=1, batch_size=cfg.offpolicy.batch_size)
        stats = mine.train(1)
    assert _max_diff(mine.nets.state_dict(0), dict(sb3.policy.state_dict())) <= STEP_ATOL
    assert set(stats) == LOSSES[algo]
    for name, values in stats.items():
        assert values[0] == pytest.approx(sb3.logger.name_to_value[f"train/{name}"], rel=1e-5), name


@pytest.mark.parametrize("algo", ["td3", "sac"])
def test_saved_zip_is_a_standard_sb3_model_acting_as_the_trainer(algo: str, tmp_path: Path) -> None:
    cfg = _cfg(algo=algo)
    trainer = VectorisedOffPolicy(cfg, [[creep_cycle()], [urban_cycle()]], [0, 1])
    trainer.learn(200)
    results = trainer.results(tmp_path)
    probe = probe_observations()
    obs = torch.from_numpy(probe).unsqueeze(0).expand(2, -1, -1).contiguous()
    with torch.no_grad():  # the deterministic action: TD3's actor, SAC's squashed mean
        expected = (
            torch.tanh(trainer.nets.gaussian(obs)[0]) if algo == "sac" else trainer.nets.act(obs)
        ).numpy()
    for k, result in enumerate(results):
        assert result.model_path is not None and result.model_path.exists()
        loaded = CLASSES[algo].load(result.model_path, device="cpu")
        actions, _ = loaded.predict(probe, deterministic=True)
        np.testing.assert_allclose(actions, expected[k], atol=1e-6, rtol=0)
        assert loaded.num_timesteps == result.timesteps
        for optimizer, params in (
            (loaded.actor.optimizer, loaded.actor),
            (loaded.critic.optimizer, loaded.critic),
        ):
            assert len(optimizer.state_dict()["state"]) == len(list(params.parameters()))  # Adam travels
        if isinstance(loaded, SAC):
            assert loaded.log_ent_coef is not None and trainer.log_ent_coef is not None
            assert float(loaded.log_ent_coef) == float(trainer.log_ent_coef[k]) != 0.0


def test_nan_in_one_agent_fails_that_agent_only() -> None:
    cfg = _cfg()
    cycles = [creep_cycle()]
    reference = VectorisedOffPolicy(cfg, [cycles] * 3, [0, 1, 2])
    broken = VectorisedOffPolicy(cfg, [cycles] * 3, [0, 1, 2])
    with torch.no_grad():
        broken.nets.tensors["actor.mu.0.weight"][1, 0, 0] = math.nan
    reference.learn(200)
    broken.learn(200)
    results = broken.results()
    assert [r.status for r in results] == ["FINISHED", "FAILED", "FINISHED"]
    reason = results[1].failure_reason
    assert reason is not None and "actions" in reason and "NaN" in reason
    assert results[1].model is None
    for k in (0, 2):
        assert _max_diff(broken.nets.state_dict(k), reference.nets.state_dict(k)) == 0.0
        assert results[k].episode_rewards == reference.results()[k].episode_rewards


def test_episode_budget_stops_each_agent_and_freezes_it() -> None:
    cfg = _cfg()
    short = Cycle.from_speed("short", np.concatenate([np.linspace(0, 6, 20), np.linspace(6, 0, 20)]))
    trainer = VectorisedOffPolicy(cfg, [[creep_cycle()], [short]], [0, 1])
    trainer.learn(10_000, max_episodes=4)
    results = trainer.results()
    for result in results:
        assert len(result.episode_rewards) == len(result.episode_end_timesteps) == 4
        assert result.model is not None and result.model.num_timesteps == result.timesteps
    # 2 envs: the 4th episode of 40 s ends at step 80, that of 120 s at step 240
    assert (results[0].timesteps, results[1].timesteps) == (480, 160)
    assert results[1].episode_cycle_ids == ["short"] * 4
    alone = VectorisedOffPolicy(cfg, [[short]], [1])  # the stopped agent is the agent stopped alone
    alone.learn(10_000, max_episodes=4)
    stopped, reference = results[1].model, alone.results()[0].model
    assert stopped is not None and reference is not None
    assert _max_diff(dict(stopped.policy.state_dict()), dict(reference.policy.state_dict())) <= GROUP_ATOL
    with pytest.raises(ValueError, match="one cycle list per seed"):
        train_group(cfg, [[creep_cycle()]], [0, 1], total_timesteps=100)


def test_td3_runs_train_as_a_group_in_mlflow_and_transfer(tmp_path: Path) -> None:
    """``ppo.trainer = "vectorised"`` with TD3 through the agents API: two experts as one group, then a
    student from one of them; each run is a normal TD3 run of the store (SAC takes the same path)."""
    cfg = tiny_config(tmp_path, "agent.algo=td3", "ppo.trainer=vectorised", *SMALL)
    runs = [agents.train_run([creep_cycle()], seed=s) for s in (0, 1)]
    experts = agents.train_many(cfg, runs, steps=200)
    assert [r.status for r in experts] == ["FINISHED", "FINISHED"]
    client = MlflowClient(cfg.tracking.mlflow_uri)
    tags = client.get_run(experts[0].run_id).data.tags
    assert tags[TRAINER] == "vectorised" and tags[GROUP_SIZE] == "2"
    expert = agents.load_model(experts[0].run_id, cfg)
    assert isinstance(expert, TD3) and expert.num_timesteps == 200
    student = agents.transfer(cfg, experts[0].run_id, urban_cycle(), episodes=2, seed=0)
    assert student.status == "FINISHED", student.failure_reason
    assert isinstance(agents.load_model(student.run_id, cfg), TD3)
