"""The ``[guided]`` fine-tuning options (workbench.agents.guided, workbench.agents.residual): each changes
PPO as stated, on tiny networks and 120 s synthetic cycles; the defaults leave the paper's PPO as is."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from test_agents_train import creep_cycle, tiny_config, urban_cycle

from workbench import agents
from workbench.agents.guided import (
    GuidedPPO,
    actor_parameters,
    anchor_loss,
    critic_parameters,
    fine_tuner,
)
from workbench.agents.ppo import build_model, probe_observations
from workbench.agents.residual import ResidualPolicy
from workbench.agents.training import training_env
from workbench.config import ConfigError, WorkbenchConfig, to_dict

BC = ("ppo.pretrain=dp-bc", "clone.epochs=5", "clone.batch_size=64")


pytestmark = pytest.mark.usefixtures("dp_cache")


def _start(cfg: WorkbenchConfig, seed: int = 0) -> PPO:
    """A start policy (a random PPO stands in for the clone: the options do not look at how it was
    fitted)."""
    return build_model(cfg.ppo, training_env([creep_cycle(), urban_cycle()], cfg), seed)


def _named(model: PPO, names: list[torch.nn.Parameter]) -> list[torch.Tensor]:
    return [p.detach().clone() for p in names]


def test_defaults_train_the_paper_ppo_itself(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *BC)
    model = _start(cfg)
    assert fine_tuner(model, cfg, 0) is model


def test_critic_warmup_leaves_the_policy_bit_identical_and_trains_the_value(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *BC, "guided.critic_warmup_updates=2")
    tuned = fine_tuner(_start(cfg), cfg, 0)
    assert isinstance(tuned, GuidedPPO) and tuned.warmup_left == 2
    actor0 = _named(tuned, actor_parameters(tuned.policy))
    critic0 = _named(tuned, critic_parameters(tuned.policy))
    rollout = cfg.ppo.n_steps * cfg.ppo.n_envs
    tuned.learn(2 * rollout)  # two rollouts: both updates are the warm-up's
    assert tuned.warmup_left == 0
    assert all(torch.equal(a, b) for a, b in zip(actor0, actor_parameters(tuned.policy), strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(critic0, critic_parameters(tuned.policy), strict=True))
    tuned.learn(rollout, reset_num_timesteps=False)  # the first policy update after the warm-up
    assert not all(torch.equal(a, b) for a, b in zip(actor0, actor_parameters(tuned.policy), strict=True))


@pytest.mark.parametrize("kind", ["bc", "kl"])
def test_the_anchor_gradient_pulls_the_action_towards_the_clone(tmp_path: Path, kind: str) -> None:
    cfg = tiny_config(tmp_path, *BC)
    policy = _start(cfg).policy
    clone = copy.deepcopy(policy)
    with torch.no_grad():
        policy.action_net.bias += 0.5  # the policy has drifted above the clone's action
        policy.log_std += 0.3
    obs = torch.as_tensor(probe_observations())

    def distance() -> float:
        with torch.no_grad():
            mine = policy.get_distribution(obs).distribution.mean
            theirs = clone.get_distribution(obs).distribution.mean
        return float(torch.mean((mine - theirs) ** 2))

    before = distance()
    loss = anchor_loss(policy, clone, obs, kind)
    assert loss.item() > 0.0
    policy.zero_grad()
    loss.backward()  # type: ignore[no-untyped-call]
    bias_grad = policy.action_net.bias.grad
    assert bias_grad is not None and float(bias_grad[0]) > 0.0  # descending lowers the action
    assert all(p.grad is None for p in clone.parameters())  # the clone is not trained
    with torch.no_grad():
        for p in policy.parameters():
            if p.grad is not None:
                p -= 0.1 * p.grad
    assert distance() < before
    assert float(anchor_loss(clone, clone, obs, kind)) == 0.0


@pytest.mark.parametrize(("schedule", "last_weight"), [("fixed", 2.0), ("linear", 0.0)])
def test_the_anchor_enters_the_ppo_update_with_its_weight(
    tmp_path: Path, schedule: str, last_weight: float
) -> None:
    over = ("guided.anchor=bc", "guided.anchor_weight=2", f"guided.anchor_schedule={schedule}")
    tuned = fine_tuner(_start(cfg := tiny_config(tmp_path, *BC, *over)), cfg, 0)
    assert isinstance(tuned, GuidedPPO) and tuned.anchor_policy is not None
    clone_state = {k: v.clone() for k, v in tuned.anchor_policy.state_dict().items()}
    tuned._current_progress_remaining = 0.25
    assert tuned.anchor_weight() == pytest.approx(0.5 if schedule == "linear" else 2.0)
    tuned.learn(cfg.ppo.n_steps * cfg.ppo.n_envs)  # one update, at progress remaining 0 (its end)
    logged = tuned.logger.name_to_value
    assert logged["train/anchor_weight"] == pytest.approx(last_weight)
    assert logged["train/anchor_loss"] > 0.0  # the update moved the policy off its start
    assert all(torch.equal(v, tuned.anchor_policy.state_dict()[k]) for k, v in clone_state.items())


def test_separate_rates_give_two_param_groups_with_the_two_rates(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *BC, "guided.actor_learning_rate=0.0003", "guided.critic_learning_rate=0.002")
    tuned = fine_tuner(_start(cfg), cfg, 0)
    groups = tuned.policy.optimizer.param_groups
    assert [g["lr"] for g in groups] == [0.0003, 0.002]
    trainable = {id(p) for p in tuned.policy.parameters()}
    grouped = [id(p) for g in groups for p in g["params"]]
    assert sorted(grouped) == sorted(trainable)  # every tensor in exactly one group
    assert {id(p) for p in groups[1]["params"]} == {id(p) for p in critic_parameters(tuned.policy)}
    tuned.learn(cfg.ppo.n_steps * cfg.ppo.n_envs)  # SB3's learning-rate update keeps the two rates
    assert [g["lr"] for g in tuned.policy.optimizer.param_groups] == [0.0003, 0.002]


def test_the_residual_policy_at_zero_correction_acts_as_the_clone(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *BC, "guided.residual=true", "guided.residual_bound=0.1")
    start = _start(cfg)
    tuned = fine_tuner(start, cfg, 0)
    assert isinstance(tuned.policy, ResidualPolicy)
    obs = probe_observations()
    clone_action, _ = start.predict(obs, deterministic=True)
    action, _ = tuned.predict(obs, deterministic=True)
    np.testing.assert_allclose(action, clone_action, rtol=0.0, atol=1e-7)  # same process, same ops
    frozen = {k: v.clone() for k, v in tuned.policy.state_dict().items() if "policy_net" in k}
    tuned.learn(2 * cfg.ppo.n_steps * cfg.ppo.n_envs)
    state = tuned.policy.state_dict()
    assert all(torch.equal(v, state[k]) for k, v in frozen.items())  # the clone's actor stays frozen
    assert torch.equal(state["action_net.weight"], start.policy.state_dict()["action_net.weight"])
    assert not torch.equal(
        state["action_net.correction.weight"], torch.zeros_like(state["action_net.correction.weight"])
    )
    with torch.no_grad():  # however large the correction, the mean stays within the bound
        tuned.policy.action_net.correction.bias += 100.0
    moved, _ = tuned.predict(obs, deterministic=True)
    clipped = np.clip(clone_action + 0.1, -1.0, 1.0)
    np.testing.assert_allclose(moved, clipped, atol=1e-5)


def test_guided_options_refuse_the_vectorised_trainer_and_a_random_start(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"guided\.anchor = 'bc'.*ppo\.trainer = 'vectorised'"):
        tiny_config(tmp_path, *BC, "guided.anchor=bc", "ppo.trainer=vectorised")
    with pytest.raises(ConfigError, match=r"guided\.residual = True.*ppo\.pretrain = 'none'"):
        tiny_config(tmp_path, "guided.residual=true")
    with pytest.raises(ConfigError, match=r"guided\.critic_warmup_updates.*clone\.fine_tune = 'none'"):
        tiny_config(tmp_path, "agent.algo=dp-clone", "guided.critic_warmup_updates=1")
    cfg = tiny_config(tmp_path, *BC, "guided.anchor=kl")
    with pytest.raises(ConfigError, match=r"guided\.\* options .* vectorised trainer"):
        agents.train_many(cfg, [agents.train_run([creep_cycle()], seed=0)], steps=64)
    with pytest.raises(ConfigError, match="anchor_weight"):
        tiny_config(tmp_path, *BC, "guided.anchor_weight=0.5")  # no anchor to weigh


def test_guided_fine_tuning_trains_end_to_end_and_loads_back(tmp_path: Path) -> None:
    over = (
        "guided.critic_warmup_updates=1",
        "guided.anchor=kl",
        "guided.residual=true",
        "guided.critic_learning_rate=0.001",
    )
    cfg = tiny_config(tmp_path, *BC, *over)
    res = agents.train(cfg, [creep_cycle(), urban_cycle()], seed=0, steps=256)
    assert res.status == "FINISHED" and res.metrics["timesteps"] == 256
    spec = agents.load_spec(res.run_id, cfg)
    assert spec["algorithm"] == "GuidedPPO"
    assert spec["guided"] == to_dict(cfg.guided) and spec["guided"]["anchor"] == "kl"
    loaded = agents.load_model(res.run_id, cfg)
    assert isinstance(loaded, GuidedPPO) and isinstance(loaded.policy, ResidualPolicy)
    obs = probe_observations()
    with pytest.raises(ValueError, match="residual expert"):
        agents.transfer(cfg, res.run_id, urban_cycle(), episodes=1, seed=1)
    trained = GuidedPPO.load(res.model_path, device="cpu")
    np.testing.assert_allclose(
        loaded.predict(obs, deterministic=True)[0], trained.predict(obs, deterministic=True)[0], atol=1e-6
    )
