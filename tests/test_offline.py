"""TD3+BC from the DP demonstrations (``offline.method = "td3bc"``, workbench.agents.offline): the BC term's
gradient in closed form, the offline phase at alpha 0 as behaviour cloning, the DP transitions in the
replay buffer, a run end to end on a real temporary MLflow store, and the configs that are refused."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import TD3
from test_agents_train import creep_cycle, tiny_config, urban_cycle

from workbench import agents
from workbench.agents.algorithms import build_agent
from workbench.agents.export import export_run
from workbench.agents.offline import TD3BC, Transitions, dp_transitions, offline_start, td3bc_actor_loss
from workbench.agents.training import training_env
from workbench.config import ConfigError, WorkbenchConfig, to_dict

TD3BC_CFG = (
    "agent.algo=td3",
    "offline.method=td3bc",
    "offpolicy.buffer_size=5000",
    "offpolicy.batch_size=32",
    "offpolicy.learning_starts=0",
    "clone.initial_socs=0.6,0.7",
)


pytestmark = pytest.mark.usefixtures("dp_cache")


def _model(cfg: WorkbenchConfig, seed: int = 0) -> TD3BC:
    model = build_agent(cfg, training_env([creep_cycle(), urban_cycle()], cfg), seed)
    assert isinstance(model, TD3BC)
    return model


def _toy_demonstrations(n: int = 16, seed: int = 0) -> Transitions:
    """``n`` rows of observations in the box with a smooth target action (not DP's: any labels do)."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.0, 1.0, size=(n, 3)).astype(np.float32)
    actions = (0.6 * obs[:, :1] - 0.3 * obs[:, 2:3] + 0.1).astype(np.float32)
    rewards = rng.normal(size=n).astype(np.float32)
    dones = np.zeros(n, dtype=np.float32)
    return Transitions(obs, actions, rewards, np.roll(obs, -1, axis=0), dones)


def test_the_bc_term_pulls_the_action_to_the_dp_action_in_closed_form() -> None:
    pi = torch.tensor([[0.5], [-0.2], [0.9], [0.0]], requires_grad=True)
    a_dp = torch.tensor([[0.1], [0.3], [0.9], [-0.4]])
    slope = torch.tensor([[2.0], [-1.0], [0.5], [3.0]])
    q = slope * pi + 1.0  # a critic linear in the action: dQ/dpi = slope
    alpha, n = 2.5, 4
    loss, lam, bc = td3bc_actor_loss(q, pi, a_dp, alpha)
    loss.backward()  # type: ignore[no-untyped-call]
    q0 = (slope * pi.detach() + 1.0).abs().mean().item()
    assert lam == pytest.approx(alpha / q0, rel=1e-6)
    assert bc == pytest.approx(float(((pi.detach() - a_dp) ** 2).mean()), rel=1e-6)
    # lambda is a constant: the Q term's gradient is -lambda slope / n, the BC term's 2 (pi - a_dp) / n
    expected = -lam * slope / n + 2.0 * (pi.detach() - a_dp) / n
    assert pi.grad is not None
    torch.testing.assert_close(pi.grad, expected, rtol=1e-6, atol=1e-7)
    # alpha 0: only the BC term, whose descent step moves every action towards its DP action
    pi.grad = None
    loss0, _, _ = td3bc_actor_loss(slope * pi + 1.0, pi, a_dp, 0.0)
    loss0.backward()  # type: ignore[no-untyped-call]
    assert pi.grad is not None
    torch.testing.assert_close(pi.grad, 2.0 * (pi.detach() - a_dp) / n)
    stepped = pi.detach() - 0.5 * pi.grad
    assert torch.all((stepped - a_dp).abs() <= (pi.detach() - a_dp).abs())


def test_the_offline_phase_at_alpha_zero_is_behaviour_cloning(tmp_path: Path) -> None:
    cfg = tiny_config(
        tmp_path, *TD3BC_CFG, "offline.alpha=0", "offpolicy.policy_delay=1", "offpolicy.batch_size=16"
    )
    model = _model(cfg)
    demos = _toy_demonstrations()
    model.set_demonstrations(demos, cfg.offline)
    # the same Adam steps on the same minibatches of the BC loss alone, on a copy of the actor
    actor = copy.deepcopy(model.actor)
    data = model.demonstrations
    assert data is not None
    steps = 600
    rng = torch.Generator().manual_seed(7)
    for _ in range(steps):
        idx = torch.randint(0, demos.n_samples, (16,), generator=rng)
        loss = torch.mean((actor(data["observations"][idx]) - data["actions"][idx]) ** 2)
        actor.optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        actor.optimizer.step()
    stats = model.learn_offline(steps, seed=7)
    for mine, cloned in zip(model.actor.parameters(), actor.parameters(), strict=True):
        torch.testing.assert_close(mine, cloned, rtol=1e-5, atol=1e-6)
    # and it converges to the demonstrations
    assert stats.action_rmse < 0.05, stats
    with torch.no_grad():
        fit = model.actor(data["observations"]) - data["actions"]
    assert float(fit.abs().max()) < 0.15


def test_dp_transitions_are_the_training_env_and_fill_the_replay_buffer(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *TD3BC_CFG)
    cycles = [creep_cycle(), urban_cycle()]
    demos = dp_transitions(cycles, cfg)
    assert demos.n_samples == 2 * (120 + 120)  # two initial SOCs x two 120 s cycles
    assert float(demos.dones.sum()) == 4.0 and np.all(np.abs(demos.actions) <= 1.0)
    # within a demonstration the next observation is the following row's observation
    np.testing.assert_array_equal(demos.next_observations[:119], demos.observations[1:120])
    model = _model(cfg)
    model.set_demonstrations(demos, cfg.offline)
    buffer = model.replay_buffer
    assert buffer is not None and buffer.pos == demos.n_samples // buffer.n_envs
    np.testing.assert_array_equal(buffer.actions[: buffer.pos].reshape(-1, 1), demos.actions)
    np.testing.assert_array_equal(buffer.rewards[: buffer.pos].reshape(-1), demos.rewards)


def test_td3bc_trains_and_evaluates_end_to_end_on_a_temporary_store(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *TD3BC_CFG, "offline.offline_steps=200", "offline.online_bc_weight=0.5")
    result = agents.train(cfg, [creep_cycle(), urban_cycle()], seed=0, steps=300)
    assert result.status == "FINISHED", result.failure_reason
    assert result.metrics["timesteps"] == 300  # the offline steps are gradient steps, not env steps
    run = MlflowClient(cfg.tracking.mlflow_uri).get_run(result.run_id)
    assert run.data.params["cfg.offline.method"] == "td3bc" and run.data.params["pretrain"] == "td3bc"
    assert run.data.metrics["offline/steps"] == 200.0 and run.data.metrics["offline/samples"] == 480.0
    assert np.isfinite(run.data.metrics["offline/critic_loss"])
    assert "train/bc_loss" in run.data.metrics  # the annealed BC term online
    spec = agents.load_spec(result.run_id, cfg)
    assert spec["algorithm"] == "TD3BC"
    assert spec["offline"] == to_dict(cfg.offline) and spec["offline"]["method"] == "td3bc"
    loaded = agents.load_model(result.run_id, cfg)
    assert isinstance(loaded, TD3BC) and loaded.demonstrations is None
    plain = TD3.load(result.model_path, device="cpu")  # an SB3 TD3 zip
    obs = np.zeros((1, 3), dtype=np.float32)
    np.testing.assert_allclose(loaded.predict(obs)[0], plain.predict(obs)[0], atol=1e-6)
    ev = agents.evaluate(result.run_id, urban_cycle(), cfg=cfg)
    assert np.isfinite(ev.metrics["gap_to_dp_pct"])
    exported = export_run(result.run_id, cfg, out=tmp_path / "export", log=False)
    assert exported.max_abs_diff < 1e-4 and (exported.folder / "controller.json").exists()
    # a student starts from the expert and trains TD3 online (no demonstrations)
    student = agents.transfer(cfg, result.run_id, urban_cycle(), episodes=1, seed=1)
    assert student.status == "FINISHED", student.failure_reason


def test_the_offline_phase_is_reproducible_by_seed(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *TD3BC_CFG, "offline.offline_steps=50")
    stats = []
    for _ in range(2):
        torch.manual_seed(0)
        model = _model(cfg)
        stats.append(offline_start(model, [creep_cycle()], cfg, seed=3))
    assert stats[0].action_rmse == pytest.approx(stats[1].action_rmse, rel=1e-6)


def test_bad_offline_values_are_refused_naming_the_key(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"offline\.alpha.*finite number >= 0, got -1"):
        tiny_config(tmp_path, *TD3BC_CFG, "offline.alpha=-1")
    with pytest.raises(ConfigError, match=r"offline\.offline_steps"):
        tiny_config(tmp_path, *TD3BC_CFG, "offline.offline_steps=-5")
    with pytest.raises(ConfigError, match=r"unknown key 'lambda'"):
        tiny_config(tmp_path, *TD3BC_CFG, "offline.lambda=1")
    with pytest.raises(ConfigError, match=r"offline\.method: 'iql' is not one of"):
        tiny_config(tmp_path, "offline.method=iql")
    with pytest.raises(ConfigError, match=r"offline\.method = 'td3bc'.*agent\.algo = 'ppo'"):
        tiny_config(tmp_path, "offline.method=td3bc")
    with pytest.raises(ConfigError, match=r"offline\.method = 'td3bc'.*ppo\.trainer = 'vectorised'"):
        tiny_config(tmp_path, "offline.method=td3bc", "ppo.trainer=vectorised")
    with pytest.raises(ConfigError, match=r"offline\.alpha = 1\.0 applies only to offline\.method = 'td3bc'"):
        tiny_config(tmp_path, "agent.algo=td3", "offline.alpha=1")
    cfg = tiny_config(tmp_path, *TD3BC_CFG, "clone.epochs=3")
    with pytest.raises(ConfigError, match=r"clone\.epochs = 3 fits the clone"):
        agents.train(cfg, [creep_cycle()], seed=0, steps=64)
    cfg = tiny_config(tmp_path, *TD3BC_CFG)
    with pytest.raises(ConfigError, match=r"offline\.method = 'td3bc'.*vectorised trainer"):
        agents.train_many(cfg, [agents.train_run([creep_cycle()], seed=0)], steps=64)
