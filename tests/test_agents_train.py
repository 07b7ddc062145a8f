"""PPO training through the batched env, tracked in a real temporary MLflow store (tiny networks).

Also the helpers the other ``test_agents_*`` modules import: the tiny config and short synthetic cycles.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import mlflow
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3.common.logger import Logger

from workbench import agents
from workbench.agents.callbacks import DivergenceGuard, TrainingDivergedError
from workbench.agents.ppo import build_model, probe_observations
from workbench.config import EnvConfig, PPOConfig, WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.data import Split
from workbench.data.vehicles import vehicle_hash
from workbench.envs import BatchedHybridEnv, rollout
from workbench.paths import project_root
from workbench.tags import VEHICLE_HASH

TINY = (
    "ppo.net_arch=16,16",
    "ppo.n_envs=2",
    "ppo.n_steps=64",
    "ppo.batch_size=32",
    "ppo.n_epochs=4",
)


def tiny_config(store: Path, *overrides: str, path: Path | None = None) -> WorkbenchConfig:
    """The paper's hyperparameters (or config file ``path``) on tiny networks, tracked in ``store``."""
    uri = f"sqlite:///{store / 'mlflow.db'}"
    return load_config(
        path, [f"tracking.mlflow_uri={uri}", "tracking.experiment=agents-test", *TINY, *overrides]
    )


def creep_cycle(cycle_id: str = "synthetic-creep", duration_s: int = 120, peak_m_per_s: float = 3.0) -> Cycle:
    """A short stop-and-creep trace: little traction power, so burning fuel is mostly waste."""
    t = np.arange(duration_s)
    v = peak_m_per_s * np.sin(np.pi * t / (duration_s / 2)) ** 2
    v[-1] = 0.0
    return Cycle.from_speed(cycle_id, v)


def urban_cycle(cycle_id: str = "synthetic-urban") -> Cycle:
    """Two short urban trips (accelerate, cruise, brake, stop), 120 s."""
    v = np.concatenate(
        [
            np.linspace(0, 12, 13),
            np.full(40, 12.0),
            np.linspace(12, 0, 13),
            np.zeros(5),
            np.linspace(0, 8, 9),
            np.full(30, 8.0),
            np.linspace(8, 0, 9),
            np.zeros(1),
        ]
    )
    return Cycle.from_speed(cycle_id, v)


SPLIT = Split(
    split_id="test-split-0",
    source_ids=("synthetic-creep",),
    target_ids=("synthetic-urban",),
    n_source=1,
    include_targets=False,
    seed=0,
)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("agents-train")


@pytest.fixture(scope="module")
def cfg(store: Path) -> WorkbenchConfig:
    return tiny_config(store)


@pytest.fixture(scope="module")
def trained(cfg: WorkbenchConfig) -> agents.TrainResult:
    return agents.train(
        cfg, [creep_cycle()], seed=0, steps=512, split=SPLIT, tags={"workbench.study": "unit"}
    )


def _client(cfg: WorkbenchConfig) -> MlflowClient:
    return MlflowClient(cfg.tracking.mlflow_uri)


def test_training_logs_params_metrics_and_model(cfg: WorkbenchConfig, trained: agents.TrainResult) -> None:
    assert trained.status == "FINISHED" and trained.failure_reason is None
    client = _client(cfg)
    run = client.get_run(trained.run_id)
    assert run.info.status == "FINISHED"
    params = run.data.params
    assert params["cfg.ppo.learning_rate"] == "0.01"  # the paper's defaults, unchanged
    assert params["cfg.ppo.gamma"] == "0.9"
    assert params["cfg.ppo.gae_lambda"] == "0.92"
    assert params["cfg.ppo.net_arch"] == "16,16"
    assert params["split.split_id"] == "test-split-0"
    assert params["split.source_ids"] == "synthetic-creep"
    assert params["cycle_ids"] == "synthetic-creep"
    assert params["seed"] == "0" and params["git_sha"] and params["version.stable-baselines3"]
    assert params["data_hash"] == "in-memory cycles" and len(params["cycles_hash"]) == 16
    tags = run.data.tags
    assert tags["workbench.role"] == "expert"
    assert tags["workbench.seed"] == "0"
    assert tags["workbench.split_id"] == "test-split-0"
    assert tags["workbench.study"] == "unit"
    assert tags[VEHICLE_HASH] == vehicle_hash(cfg.env.vehicle)

    # 512 steps over 2 envs x 64 steps = 4 updates, each logged once at its rollout's timestep.
    for key in (
        "train/policy_gradient_loss",
        "train/value_loss",
        "train/entropy_loss",
        "train/loss",
        "train/approx_kl",
        "train/clip_fraction",
        "train/explained_variance",
    ):
        history = client.get_metric_history(trained.run_id, key)
        assert sorted(m.step for m in history) == [128, 256, 384, 512], key
        assert all(math.isfinite(m.value) for m in history)
    # 512 steps over 2 envs on a 120 s cycle: each env ends 2 episodes.
    rewards = client.get_metric_history(trained.run_id, "episode/total_reward")
    assert [m.step for m in sorted(rewards, key=lambda m: m.step)] == [0, 1, 2, 3]
    assert [m.value for m in sorted(rewards, key=lambda m: m.step)] == trained.episode_rewards
    assert len(client.get_metric_history(trained.run_id, "episode/fuel_g")) == 4
    assert len(client.get_metric_history(trained.run_id, "episode/final_soc")) == 4
    metrics = run.data.metrics
    for key in ("jumpstart_reward", "final_reward", "normalized_auc", "episodes", "timesteps"):
        assert key in metrics and trained.metrics[key] == pytest.approx(metrics[key])
    assert metrics["jumpstart_reward"] == trained.episode_rewards[0]
    assert metrics["timesteps"] == 512

    artifacts = {a.path for a in client.list_artifacts(trained.run_id, "model")}
    assert artifacts == {"model/model.zip", "model/model.json"}
    assert trained.model_path.is_file() and trained.model_path.name == "model.zip"


def test_reloaded_model_acts_as_the_trained_one(cfg: WorkbenchConfig, trained: agents.TrainResult) -> None:
    spec = agents.load_spec(trained.run_id, cfg)
    model = agents.load_model(trained.run_id, cfg)
    actions, _ = model.predict(probe_observations(), deterministic=True)
    # The spec's probe actions were computed by the in-memory model before it was saved.
    assert np.asarray(actions, dtype=np.float64).ravel().tolist() == spec["probe"]["actions"]
    assert spec["cycle_ids"] == ["synthetic-creep"] and spec["ppo"]["learning_rate"] == 0.01
    again = agents.load_model(trained.run_id, cfg)
    for a, b in zip(model.policy.state_dict().values(), again.policy.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_power_history_model_trains_saves_and_reloads_on_its_four_columns(store: Path) -> None:
    cfg = tiny_config(store, "env.power_history_s=30")
    result = agents.train(cfg, [creep_cycle()], seed=0, steps=128)
    spec = agents.load_spec(result.run_id, cfg)
    model = agents.load_model(result.run_id, cfg)
    assert model.observation_space.shape == (4,)
    probe = probe_observations(4)
    assert probe.shape == (72, 4) and np.array_equal(probe[:36, :3], probe_observations())
    assert set(probe[:, 3].tolist()) == {-0.5, 0.5}
    actions, _ = model.predict(probe, deterministic=True)
    assert np.asarray(actions, dtype=np.float64).ravel().tolist() == spec["probe"]["actions"]
    # The history column moves the action: the fingerprint tells two policies apart by it too.
    flat = np.asarray(actions).ravel()
    assert not np.array_equal(flat[:36], flat[36:])


def test_same_seed_same_result_other_seed_differs(cfg: WorkbenchConfig, trained: agents.TrainResult) -> None:
    same = agents.train(cfg, [creep_cycle()], seed=0, steps=512)
    other = agents.train(cfg, [creep_cycle()], seed=1, steps=512)
    assert same.episode_rewards == trained.episode_rewards
    assert other.episode_rewards != trained.episode_rewards
    first = agents.load_model(trained.run_id, cfg).policy.state_dict()
    for key, value in agents.load_model(same.run_id, cfg).policy.state_dict().items():
        assert torch.equal(value, first[key]), key
    assert not torch.equal(
        agents.load_model(other.run_id, cfg).policy.state_dict()["action_net.weight"],
        first["action_net.weight"],
    )


def test_episode_budget_keeps_exactly_that_many_episodes(cfg: WorkbenchConfig) -> None:
    result = agents.train(cfg, [creep_cycle()], seed=3, episodes=3)
    assert result.status == "FINISHED"
    assert len(result.episode_rewards) == len(result.episode_end_wall_s) == 3
    assert result.metrics["episodes"] == 3
    assert result.episode_end_wall_s == sorted(result.episode_end_wall_s)
    # Episodes 3-4 end at step 240 of each env, in the 4th rollout; training stops as the 5th starts.
    assert result.metrics["timesteps"] == 4 * 128 + 2  # SB3 counts the one step of the 5th rollout


STABLE = project_root() / "studies" / "configs" / "ppo_stable.toml"
TUNED = project_root() / "studies" / "configs" / "ppo_tuned.toml"


def test_stable_config_changes_only_the_learning_rate() -> None:
    stable = load_config(STABLE)
    assert stable.ppo.learning_rate == 0.001
    assert dataclasses.replace(stable.ppo, learning_rate=0.01) == PPOConfig()
    assert stable.env == EnvConfig()


def test_tuned_config_changes_only_its_documented_fields() -> None:
    tuned = load_config(TUNED)
    changed = {k: v for k, v in dataclasses.asdict(tuned.ppo).items() if v != getattr(PPOConfig(), k)}
    assert set(changed) == {
        "learning_rate",
        "gamma",
        "log_std_init",
        "reward_scale",
        "ent_coef",
        "charge_value_g_per_soc",
        "charge_shaping",
    }, changed
    assert tuned.env == EnvConfig(action_map="on-off")


@pytest.mark.parametrize(
    ("seed", "path", "steps"),
    [(0, None, 512), (1, None, 512), (0, STABLE, 512), (0, TUNED, 2048)],
    ids=["paper-0", "paper-1", "stable-0", "tuned-0"],
)
def test_short_training_beats_a_random_policy_on_its_cycle(
    cfg: WorkbenchConfig, store: Path, seed: int, path: Path | None, steps: int
) -> None:
    cfg = tiny_config(store, path=path) if path is not None else cfg
    cycle = creep_cycle()
    rng = np.random.default_rng(seed)
    random_rewards = [
        float(rollout(cycle, lambda obs, t: rng.uniform(-1.0, 1.0, size=1))["reward"].sum()) for _ in range(5)
    ]
    result = agents.train(cfg, [cycle], seed=seed, steps=steps)
    trained_reward = agents.evaluate(result.run_id, cycle, cfg=cfg, log=False).metrics["total_reward"]
    # Random torque burns ~65 g here for a charge that is not rewarded; 512 steps learn to hold back
    # (the tuned config's smaller steps from lr 1e-3 and std 0.37 take longer: -47 after 512 steps).
    assert trained_reward > float(np.mean(random_rewards)) + 20.0, (trained_reward, random_rewards)


def test_divergence_ends_the_run_failed_with_the_reason(cfg: WorkbenchConfig) -> None:
    bad = tiny_config(
        Path(cfg.tracking.mlflow_uri.removeprefix("sqlite:///")).parent, "ppo.learning_rate=1e6"
    )
    result = agents.train(bad, [urban_cycle()], seed=0, steps=512)
    assert result.status == "FAILED"
    assert result.failure_reason is not None and result.failure_reason.startswith("diverged: ")
    run = _client(cfg).get_run(result.run_id)
    assert run.info.status == "FAILED"
    assert run.data.tags["failure_reason"] == result.failure_reason
    assert not _client(cfg).list_artifacts(result.run_id, "model")  # no model of a diverged run
    with pytest.raises(ValueError, match=r"has no model/model\.zip"):
        agents.load_model(result.run_id, cfg)


def test_guard_names_the_non_finite_parameter_action_or_reward(cfg: WorkbenchConfig) -> None:
    model = build_model(cfg.ppo, BatchedHybridEnv.from_pool([creep_cycle()], 2, cfg.env), seed=0)
    model.set_logger(Logger(folder=None, output_formats=[]))
    guard = DivergenceGuard()
    guard.init_callback(model)
    guard.check_update()  # a fresh model is finite
    guard.update_locals({"actions": np.zeros((2, 1)), "values": torch.zeros(2, 1), "rewards": np.zeros(2)})
    assert guard.on_step()
    guard.update_locals({"rewards": np.array([0.0, np.inf])})
    with pytest.raises(TrainingDivergedError, match="rewards hold inf"):
        guard.on_step()
    guard.update_locals({"rewards": np.zeros(2), "actions": np.array([[np.nan], [0.0]])})
    with pytest.raises(TrainingDivergedError, match="actions hold nan"):
        guard.on_step()
    with torch.no_grad():
        model.policy.value_net.bias.fill_(float("nan"))
    with pytest.raises(TrainingDivergedError, match=r"value_net\.bias holds nan"):
        guard.check_update()


def test_no_run_is_left_running(cfg: WorkbenchConfig, trained: agents.TrainResult) -> None:
    del trained
    client = _client(cfg)
    experiment = client.get_experiment_by_name(cfg.tracking.experiment)
    assert experiment is not None
    runs = client.search_runs([experiment.experiment_id])
    assert runs and all(r.info.status in {"FINISHED", "FAILED", "KILLED"} for r in runs)
    assert mlflow.active_run() is None


def test_sigterm_ends_the_run_killed_not_running(
    cfg: WorkbenchConfig, trained: agents.TrainResult, tmp_path: Path
) -> None:
    """The signal comes while ``learn`` runs: the child's TerminationCheck callback (the real one, which
    every env step of SB3's ``learn`` calls) writes a file at its first call, and the test waits for it."""
    del trained  # the store exists, so the child does not create it
    learning = tmp_path / "learning"
    script = textwrap.dedent(
        f"""
        from pathlib import Path
        from test_agents_train import creep_cycle, tiny_config
        from workbench import agents
        from workbench.agents.callbacks import TerminationCheck
        check = TerminationCheck._on_step
        def announce(self):
            Path({str(learning)!r}).touch()
            return check(self)
        TerminationCheck._on_step = announce
        cfg = tiny_config(Path({str(Path(cfg.tracking.mlflow_uri.removeprefix("sqlite:///")).parent)!r}))
        agents.train(cfg, [creep_cycle()], seed=5, steps=10_000_000, run_name="to-be-terminated")
        """
    )
    child = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parent)
    client = _client(cfg)
    experiment = client.get_experiment_by_name(cfg.tracking.experiment)
    assert experiment is not None
    query = "attributes.run_name = 'to-be-terminated'"
    try:
        deadline = time.monotonic() + 300  # bounds a hang only (slow start under load)
        while not learning.exists():
            assert child.poll() is None, "the training child exited early"
            assert time.monotonic() < deadline, "the training child did not reach learn()"
            time.sleep(0.1)
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=120) == 143
    finally:  # a failed assertion must not leave a 10M-step training running
        if child.poll() is None:
            child.kill()
            child.wait()
    (run,) = client.search_runs([experiment.experiment_id], query)
    assert run.info.status == "KILLED"
    assert run.data.tags["failure_reason"] == "terminated (143)"


def test_budget_errors_name_the_problem(cfg: WorkbenchConfig) -> None:
    with pytest.raises(ValueError, match="exactly one budget"):
        agents.train(cfg, [creep_cycle()], seed=0, steps=64, episodes=1)
    with pytest.raises(ValueError, match="exactly one budget"):
        agents.train(cfg, [creep_cycle()], seed=0)
    with pytest.raises(ValueError, match="at least one cycle"):
        agents.train(cfg, [], seed=0, steps=64)


def test_log_std_init_default_is_sb3s_and_is_saved_with_the_model(store: Path) -> None:
    env = BatchedHybridEnv.from_pool([creep_cycle()], 2, EnvConfig())
    paper = build_model(PPOConfig(net_arch=(8,)), env, seed=0)
    assert torch.equal(paper.policy.log_std.detach(), torch.zeros(1))  # SB3's default, the paper's runs
    cfg = tiny_config(store, "ppo.log_std_init=-1.0")
    fresh = build_model(cfg.ppo, env, seed=0)
    assert torch.equal(fresh.policy.log_std.detach(), torch.full((1,), -1.0))
    result = agents.train(cfg, [creep_cycle()], seed=0, steps=128)
    loaded = agents.load_model(result.run_id, cfg)
    assert loaded.policy_kwargs["log_std_init"] == -1.0
    assert agents.run_config(result.run_id, cfg).ppo.log_std_init == -1.0


def test_reward_scale_scales_only_what_ppo_learns_from(store: Path) -> None:
    from workbench.agents.training import TrainingReward, training_env

    cfg = tiny_config(store)
    assert isinstance(training_env([creep_cycle()], cfg), BatchedHybridEnv)  # the paper: no wrapper
    bare = BatchedHybridEnv.from_pool([creep_cycle()], 2, cfg.env)
    scaled = training_env([creep_cycle()], tiny_config(store, "ppo.reward_scale=0.01"))
    assert isinstance(scaled, TrainingReward)
    bare.seed(3)
    scaled.seed(3)
    bare.reset()
    scaled.reset()
    actions = np.full((2, 1), 0.3, dtype=np.float32)
    for _ in range(130):  # past the end of the 120 s episode
        _, r_bare, done, info_bare = bare.step(actions)
        _, r_scaled, _, info_scaled = scaled.step(actions)
        np.testing.assert_allclose(r_scaled, 0.01 * r_bare, rtol=1e-6)
        for i in np.flatnonzero(done):
            assert info_scaled[i]["episode"]["r"] == info_bare[i]["episode"]["r"]  # unscaled eq. (7)
    result = agents.train(tiny_config(store, "ppo.reward_scale=0.01"), [creep_cycle()], seed=0, steps=256)
    assert agents.run_config(result.run_id, cfg).ppo.reward_scale == 0.01
    assert min(result.episode_rewards) < -1.0  # the recorded curve is in the paper's units


def test_charge_value_shaping_telescopes_to_eq7_plus_the_valued_soc_change(store: Path) -> None:
    """The "difference" shaping: per step r + k dSOC (times the scale), so per episode eq. (7)'s return
    + k (SOC_T - SOC_0)."""
    from workbench.agents.training import TrainingReward, training_env

    k, scale = 150.0, 0.01
    cfg = tiny_config(
        store,
        f"ppo.charge_value_g_per_soc={k}",
        f"ppo.reward_scale={scale}",
        "ppo.charge_shaping=difference",
    )
    shaped = training_env([creep_cycle()], cfg)
    assert isinstance(shaped, TrainingReward)
    bare = BatchedHybridEnv.from_pool([creep_cycle()], 2, cfg.env)
    shaped.seed(5)
    bare.seed(5)
    shaped.reset()
    bare.reset()
    rng = np.random.default_rng(0)
    total = np.zeros(2)
    episodes = 0
    for _ in range(125):  # past the end of the 120 s episode
        actions = rng.uniform(-1.0, 1.0, size=(2, 1)).astype(np.float32)
        soc_before = bare._soc.copy()
        _, r_bare, done, info_bare = bare.step(actions)
        _, r_shaped, _, info_shaped = shaped.step(actions)
        soc_after = np.where(done, [i.get("episode_final_soc", np.nan) for i in info_bare], bare._soc)
        np.testing.assert_allclose(r_shaped, scale * (r_bare + k * (soc_after - soc_before)), rtol=1e-5)
        total += r_shaped / scale
        for i in np.flatnonzero(done):
            eq7 = info_bare[i]["episode"]["r"]
            assert info_shaped[i]["episode"]["r"] == eq7  # the curve stays in eq. (7)'s units
            final_soc = info_bare[i]["episode_final_soc"]
            assert total[i] == pytest.approx(eq7 + k * (final_soc - cfg.env.initial_soc), rel=1e-4)
            assert k * abs(final_soc - cfg.env.initial_soc) > 1e-3  # the shaping is not vacuous here
            total[i] = 0.0
            episodes += 1
    assert episodes == 2
    result = agents.train(cfg, [creep_cycle()], seed=0, steps=256)
    trained = agents.run_config(result.run_id, cfg).ppo
    assert (trained.charge_value_g_per_soc, trained.charge_shaping) == (k, "difference")


def _discounted_returns(rewards: list[float], gamma: float) -> list[float]:
    """``G_t = sum_{j >= t} gamma^(j - t) r_j`` for every step ``t`` of one episode."""
    returns, g = [], 0.0
    for r in reversed(rewards):
        g = r + gamma * g
        returns.append(g)
    return returns[::-1]


def test_potential_shaping_returns_are_eq7_returns_minus_the_potential(store: Path) -> None:
    """Ng et al.: from every state, the discounted shaped return is eq. (7)'s minus ``Phi = k SOC``.

    One 120 s episode of random actions, the default ``charge_shaping`` ("potential"), the tuned gamma
    0.98: the shaped return from the start state is eq. (7)'s return minus ``k SOC_0`` (and from any
    later state minus ``k SOC_t``), because ``Phi`` is 0 past the last step. The "difference" credit
    on the same actions is off by much more than rounding.
    """
    from workbench.agents.training import TrainingReward, training_env

    k, scale, gamma = 150.0, 0.01, 0.98
    overrides = (f"ppo.charge_value_g_per_soc={k}", f"ppo.reward_scale={scale}", f"ppo.gamma={gamma}")
    cfg = tiny_config(store, *overrides, "ppo.n_envs=1")
    assert cfg.ppo.charge_shaping == "potential"
    difference = tiny_config(store, *overrides, "ppo.n_envs=1", "ppo.charge_shaping=difference")
    envs = {
        "potential": training_env([creep_cycle()], cfg),
        "difference": training_env([creep_cycle()], difference),
    }
    bare = BatchedHybridEnv.from_pool([creep_cycle()], 1, cfg.env)
    for env in (*envs.values(), bare):
        env.seed(7)
        env.reset()
    rng = np.random.default_rng(1)
    eq7: list[float] = []
    socs = [float(bare.soc[0])]
    shaped: dict[str, list[float]] = {name: [] for name in envs}
    done = False
    while not done:
        actions = rng.uniform(-1.0, 1.0, size=(1, 1)).astype(np.float32)
        _, r_bare, dones, infos = bare.step(actions)
        for name, env in envs.items():
            assert isinstance(env, TrainingReward)
            shaped[name].append(float(env.step(actions)[1][0]) / scale)
        eq7.append(float(r_bare[0]))
        done = bool(dones[0])
        socs.append(float(infos[0]["episode_final_soc"]) if done else float(bare.soc[0]))
    assert len(eq7) == 120 and abs(socs[-1] - socs[0]) > 1e-3  # a whole episode, the SOC moved
    g_eq7 = _discounted_returns(eq7, gamma)
    g_potential = _discounted_returns(shaped["potential"], gamma)
    expected = [g - k * soc for g, soc in zip(g_eq7, socs[:-1], strict=True)]
    np.testing.assert_allclose(g_potential, expected, rtol=0, atol=1e-3 * max(map(abs, g_eq7)))
    assert g_potential[0] == pytest.approx(g_eq7[0] - k * cfg.env.initial_soc, rel=1e-5)
    g_difference = _discounted_returns(shaped["difference"], gamma)
    assert abs(g_difference[0] - expected[0]) > 1.0  # not potential-based: another objective
