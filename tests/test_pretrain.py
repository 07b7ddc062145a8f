"""``ppo.pretrain = "dp-bc"``: the behaviour clone of the DP optimum, through ``train`` and both trainers.

The DP solves go to a temporary cache (``WORKBENCH_DP_CACHE``), the runs to a temporary MLflow store.

Bounds of the clone on the first 400 s of UDDS (ppo_tuned.toml with the power map, 16x16 net, 100 epochs
of batch 128; from SOC 0.65 alone 0.08 and 0.9 %, the random initialisation 0.85 and 26.6 %): the RMSE
of its mean action to the DP's below 0.15, and the SOC-corrected fuel of its deterministic rollout within
3 % of the yardstick (``gap_to_dp_pct``); both hold with the default five initial SOCs. Its eq. (7)
reward is not bounded here: the SOC drift that several initial SOCs correct is measured on the 20 source
cycles (docs/evidence/dp-cloning-screens.md).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import PPO
from test_agents_train import TINY, creep_cycle, tiny_config, urban_cycle
from typer.testing import CliRunner

from workbench import agents
from workbench.agents.ppo import build_model
from workbench.agents.pretrain import (
    Demonstrations,
    check_pretrain,
    clone,
    concatenate,
    dagger_demonstrations,
    dp_actions,
    dp_demonstrations,
    dp_labels,
    dp_policies,
    fit_errors,
    roll_out,
)
from workbench.agents.training import training_env
from workbench.baselines.dp import dp_reference
from workbench.baselines.yardstick import evaluation_metrics
from workbench.cli import app
from workbench.config import ConfigError, EnvConfig, WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.envs import rollout
from workbench.paths import project_root

TUNED = project_root() / "studies" / "configs" / "ppo_tuned.toml"
ACTION_RMSE_BOUND = 0.15
FUEL_GAP_BOUND_PCT = 3.0
BC = ("ppo.pretrain=dp-bc", "clone.epochs=20", "clone.batch_size=64")


pytestmark = pytest.mark.usefixtures("dp_cache")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("pretrain")


def _client(cfg: WorkbenchConfig) -> MlflowClient:
    return MlflowClient(cfg.tracking.mlflow_uri)


def test_the_clone_reproduces_the_dp_actions_on_its_source_cycle() -> None:
    from workbench.data import load_cycle

    cycle = Cycle.from_speed("udds-400s", load_cycle("udds").speed_m_per_s[:400])
    overrides = ["env.action_map=power", "ppo.net_arch=16,16", "clone.epochs=100", "clone.batch_size=128"]
    cfg = load_config(TUNED, overrides)
    demos = dp_demonstrations([cycle], cfg)
    socs = cfg.clone.initial_socs  # the default: SOC_ref +- 0.1, one demonstration from each
    assert demos.initial_socs == socs and demos.lengths == (cycle.duration_s,) * len(socs)
    at = socs.index(cfg.env.initial_soc) * cycle.duration_s  # the demonstration from env.initial_soc
    own = demos.actions[at : at + cycle.duration_s]
    np.testing.assert_array_equal(own[:, 0], dp_actions(cycle, cfg).astype(np.float32))
    assert np.all(np.abs(demos.actions) <= 1.0)
    # the demonstrations are the DP optimum through the power map: stepped through the env they cost
    # what DP costs but for the map's one loss, running torques below its 6 kW threshold raised to it
    # (0.51 % of eq. (7) here; the DP/env identity test of test_baselines_dp.py)
    dp = dp_reference(cycle, cfg, "reward")
    replay = rollout(cycle, lambda _o, t: own[t], config=cfg.env)
    assert abs(float(replay["reward"].sum()) / dp["total_reward"] - 1.0) < 0.01

    model = build_model(cfg.ppo, training_env([cycle], cfg), 0)
    random_rmse, _ = fit_errors(model.policy, demos)
    log_std = model.policy.log_std.detach().clone()
    rmse, value_loss = clone(model.policy, demos, cfg.clone, 0)
    assert random_rmse > 0.5 and rmse < ACTION_RMSE_BOUND, (random_rmse, rmse)
    assert torch.equal(model.policy.log_std, log_std)  # exploration stays log_std_init
    assert value_loss < float(np.var(demos.returns))
    trajectory = rollout(cycle, lambda o, _t: model.predict(o, deterministic=True)[0], config=cfg.env)
    gap = evaluation_metrics(trajectory, cycle, cfg)["gap_to_dp_pct"]
    assert abs(gap) < FUEL_GAP_BOUND_PCT, gap


def test_dagger_labels_are_the_dp_policy_where_the_clone_goes() -> None:
    """On the DP's own path the labels are the DP's actions; a DAgger round then lowers the clone's action
    error on the states its own rollout visits (the error DAgger exists to fix), at a fuel gap still
    within the clone's bound."""
    from workbench.data import load_cycle

    cycle = Cycle.from_speed("udds-400s", load_cycle("udds").speed_m_per_s[:400])
    overrides = ["env.action_map=power", "ppo.net_arch=16,16", "clone.epochs=100", "clone.batch_size=128"]
    # the linear map executes every DP torque exactly, so the DP's actions replay the DP's own path; the
    # power map raises running torques below its threshold, which leaves that path (10.8 % of the labels
    # differ here as the SOC drifts apart)
    linear = load_config(TUNED, [*overrides, "env.action_map=linear"])
    own = dp_actions(cycle, linear)
    replay = roll_out([cycle], linear, linear.env.initial_soc, lambda t, _obs: own[t : t + 1])
    np.testing.assert_allclose(dp_labels(replay, dp_policies([cycle], linear), linear)[:, 0], own, atol=1e-9)

    cfg = load_config(TUNED, overrides)
    policies = dp_policies([cycle], cfg)
    model = build_model(cfg.ppo, training_env([cycle], cfg), 0)
    clone(model.policy, dp_demonstrations([cycle], cfg), cfg.clone, 0)
    visited = dagger_demonstrations(model.policy, [cycle], cfg, policies)
    assert visited.initial_socs == cfg.clone.initial_socs and visited.n_samples == 5 * cycle.duration_s
    before, _ = fit_errors(model.policy, visited)
    clone(model.policy, concatenate([dp_demonstrations([cycle], cfg), visited]), cfg.clone, 0)
    after, _ = fit_errors(model.policy, dagger_demonstrations(model.policy, [cycle], cfg, policies))
    assert after < before, (before, after)
    trajectory = rollout(cycle, lambda o, _t: model.predict(o, deterministic=True)[0], config=cfg.env)
    gap = evaluation_metrics(trajectory, cycle, cfg)["gap_to_dp_pct"]
    assert abs(gap) < FUEL_GAP_BOUND_PCT, gap


def test_dagger_rounds_through_train_log_their_rows(store: Path) -> None:
    cfg = tiny_config(store, *BC, "clone.dagger_rounds=2")
    res = agents.train(cfg, [creep_cycle(), urban_cycle()], seed=0, steps=64)
    metrics = _client(cfg).get_run(res.run_id).data.metrics
    assert metrics["bc/dagger_rounds"] == 2 and metrics["bc/dagger_samples"] == 2 * 5 * 240
    assert metrics["bc/samples"] == 3 * 5 * 240


def test_demonstrations_from_several_initial_socs_start_on_both_sides_of_soc_ref(dp_cache: Path) -> None:
    """Each initial SOC is its own DP solve (its own cache entry) stepped through an env started there,
    so the clone sees SOC below and above SOC_ref, and what DP does there: charge towards SOC_ref from
    below, discharge from above."""
    socs = (0.55, 0.65, 0.75)
    cfg = load_config(TUNED, ["env.action_map=power", "clone.initial_socs=0.55,0.65,0.75"])
    assert cfg.clone.initial_socs == socs
    cycle = urban_cycle()
    demos = dp_demonstrations([cycle], cfg)
    assert demos.initial_socs == socs and demos.cycle_ids == (cycle.cycle_id,) * 3
    assert demos.lengths == (cycle.duration_s,) * 3 and demos.n_samples == 3 * cycle.duration_s
    starts = np.cumsum((0, *demos.lengths[:-1]))
    first_soc_obs = demos.observations[starts, 2]
    np.testing.assert_allclose(first_soc_obs, [2 * s - 1 for s in socs], atol=1e-6)  # "unit": 2 SOC - 1
    soc_ref_obs = 2 * cfg.env.soc_ref - 1
    assert first_soc_obs[0] < soc_ref_obs < first_soc_obs[2]
    last_soc_obs = demos.observations[starts + cycle.duration_s - 1, 2]
    assert last_soc_obs[0] > first_soc_obs[0] and last_soc_obs[2] < first_soc_obs[2], last_soc_obs
    # the DP's cache keys the initial SOC: three solves, three entries, three action sequences
    entries = [json.loads(p.read_text()) for p in dp_cache.glob("*.json")]
    cached = {e["env"]["initial_soc"] for e in entries if e["cycle_id"] == cycle.cycle_id}
    assert set(socs) <= cached
    actions = [dp_actions(cycle, cfg, s) for s in socs]
    assert not np.array_equal(actions[0], actions[1]) and not np.array_equal(actions[1], actions[2])
    np.testing.assert_array_equal(actions[1], dp_actions(cycle, cfg))  # 0.65 is env.initial_soc


def _replayed_final_soc(cycle: Cycle, actions: np.ndarray[Any, Any], env: EnvConfig) -> float:
    """The final SOC of ``actions`` stepped open loop through the env of ``env`` on ``cycle``."""
    return float(rollout(cycle, lambda _o, t: actions[t], config=env)["soc_next"][-1])


def test_the_fuel_objective_clones_the_least_fuel_dp_back_to_soc_ref() -> None:
    """``clone.dp_objective = "fuel"``: each demonstration is the least-fuel DP that ends at SOC >= SOC_ref
    from its initial SOC (the yardstick's objective), and DAgger asks that DP's policy. Under the linear
    map the env executes every DP torque, so the replays end where the DP does: never below SOC_ref (one
    SOC grid step of tolerance), and from below exactly there, having charged only as much as the bound
    asks (this 240 s cycle is too short to spend all of 0.75's charge electrically)."""
    from workbench.baselines.dp import DpGrid, dp_record

    socs = (0.55, 0.65, 0.75)
    over = ["env.action_map=linear", "clone.initial_socs=0.55,0.65,0.75"]
    fuel = load_config(TUNED, [*over, "clone.dp_objective=fuel"])
    reward = load_config(TUNED, over)
    cycle = urban_cycle()
    step = DpGrid().soc_step
    for soc in socs:
        env = dataclasses.replace(fuel.env, initial_soc=soc)
        actions = dp_actions(cycle, fuel, soc)
        final = _replayed_final_soc(cycle, actions, env)
        assert final >= fuel.env.soc_ref - step, (soc, final)
        if soc <= fuel.env.soc_ref:
            assert final == pytest.approx(fuel.env.soc_ref, abs=step), (soc, final)
        record = dp_record(cycle, env, "fuel", min_final_soc=fuel.env.soc_ref)
        assert record.metrics["final_soc"] == pytest.approx(final, abs=1e-6)
        if soc < fuel.env.soc_ref:  # below SOC_ref eq. (7)'s penalty charges otherwise
            assert not np.array_equal(actions, dp_actions(cycle, reward, soc))
    # from SOC_ref the fuel demonstration is the charge-sustaining yardstick DP itself
    sustaining = dp_record(cycle, fuel.env, "fuel")
    assert sustaining.min_final_soc is None  # the objective's default bound, soc_N >= soc_0 = SOC_ref
    # DAgger's expert is the same DP: on its own path its labels are its actions
    own = dp_actions(cycle, fuel)
    replay = roll_out([cycle], fuel, fuel.env.initial_soc, lambda t, _obs: own[t : t + 1])
    np.testing.assert_allclose(dp_labels(replay, dp_policies([cycle], fuel), fuel)[:, 0], own, atol=1e-9)
    with pytest.raises(ConfigError, match=r"clone\.dp_objective.*'yardstick'"):
        load_config(TUNED, ["clone.dp_objective=yardstick"])


def test_a_scaled_soc_penalty_clones_the_dp_of_that_lambda() -> None:
    """``clone.dp_soc_penalty_scale``: the cloned DP and DAgger's expert solve eq. (7) with lambda times
    the scale (the env's reward keeps its lambda); from below SOC_ref a smaller lambda charges less."""
    from workbench.baselines.dp import dp_record
    from workbench.envs import engine_torque_to_action

    over = ["env.action_map=linear"]
    cfg = load_config(TUNED, [*over, "clone.dp_soc_penalty_scale=0.01"])
    assert cfg.env.soc_penalty_weight == 1000.0
    cycle = urban_cycle()
    low = dataclasses.replace(cfg.env, initial_soc=0.55)
    scaled = dataclasses.replace(low, soc_penalty_weight=10.0)
    torque_nm = pl.read_parquet(dp_record(cycle, scaled, "reward").trajectory_path)["engine_torque_nm"]
    np.testing.assert_array_equal(dp_actions(cycle, cfg, 0.55), engine_torque_to_action(torque_nm, cfg.env))
    full = load_config(TUNED, over)
    finals = []
    for c in (cfg, full):
        actions = dp_actions(cycle, c, 0.55)
        finals.append(_replayed_final_soc(cycle, actions, low))
    assert finals[0] < finals[1], finals
    own = dp_actions(cycle, cfg)
    replay = roll_out([cycle], cfg, cfg.env.initial_soc, lambda t, _obs: own[t : t + 1])
    np.testing.assert_allclose(dp_labels(replay, dp_policies([cycle], cfg), cfg)[:, 0], own, atol=1e-9)
    for bad, match in [
        (
            ["clone.dp_soc_penalty_scale=-1"],
            r"clone\.dp_soc_penalty_scale: must be a finite number >= 0, got -1",
        ),
        (
            ["clone.dp_soc_penalty_scale=0.1", "clone.dp_objective=fuel"],
            r"clone\.dp_soc_penalty_scale = 0\.1 applies only to clone\.dp_objective = 'reward'",
        ),
    ]:
        with pytest.raises(ConfigError, match=match):
            check_pretrain(load_config(TUNED, [*over, *bad]))


def test_dp_bc_through_train_logs_bc_metrics_then_trains(store: Path) -> None:
    cfg = tiny_config(store, *BC)
    res = agents.train(cfg, [creep_cycle(), urban_cycle()], seed=0, steps=256)
    assert res.status == "FINISHED" and res.metrics["timesteps"] == 256
    run = _client(cfg).get_run(res.run_id)
    metrics = run.data.metrics
    assert metrics["bc/samples"] == 5 * 240  # two 120 s cycles from each of the 5 default initial SOCs
    assert 0.0 <= metrics["bc/action_rmse"] < 0.5 and metrics["bc/value_loss"] >= 0.0
    assert metrics["bc/wall_s"] > 0.0
    assert run.data.params["cfg.ppo.pretrain"] == "dp-bc" and run.data.params["pretrain"] == "dp-bc"
    assert agents.load_spec(res.run_id, cfg)["clone"]["epochs"] == 20
    # a student of the clone transfers as from any expert and is not cloned again
    student = agents.transfer(cfg, res.run_id, urban_cycle(), episodes=1, seed=1)
    student_run = _client(cfg).get_run(student.run_id)
    assert student.status == "FINISHED" and student_run.data.params["pretrain"] == "none"
    assert not any(k.startswith("bc/") for k in student_run.data.metrics)


def test_transfer_init_scratch_with_dp_bc_starts_from_random(store: Path) -> None:
    """The paper's scratch baseline means "from random": a dp-bc config does not clone it, and its first
    policy is the seed's random one."""
    cfg = tiny_config(store, *BC)
    res = agents.transfer(cfg, None, urban_cycle(), episodes=1, seed=4, init="scratch")
    run = _client(cfg).get_run(res.run_id)
    assert run.data.params["pretrain"] == "none" and not any(k.startswith("bc/") for k in run.data.metrics)
    plain = agents.transfer(tiny_config(store), None, urban_cycle(), episodes=1, seed=4, init="scratch")
    theirs = PPO.load(plain.model_path, device="cpu").policy.state_dict()
    for name, tensor in PPO.load(res.model_path, device="cpu").policy.state_dict().items():
        torch.testing.assert_close(tensor, theirs[name], atol=1e-6, rtol=1e-5, msg=name)


def test_a_cloned_agent_in_a_vectorised_group_is_the_agent_trained_alone(store: Path) -> None:
    """As the vectorised trainer's group = alone identity (tests/test_agents_vectorised.py, same
    tolerance): the clone depends on the agent's seed and cycles only, and PPO after it is unchanged."""
    cfg = tiny_config(store, *BC, "ppo.trainer=vectorised")
    cycles = [creep_cycle(), urban_cycle()]
    runs = [
        agents.train_run([urban_cycle("other")], seed=7, run_name="other"),
        agents.train_run(cycles, seed=3, run_name="in-group"),
        agents.train_run([creep_cycle()], seed=11, run_name="third"),
    ]
    steps = 2 * cfg.ppo.n_steps * cfg.ppo.n_envs
    group = agents.train_many(cfg, runs, steps=steps)
    alone = agents.train(cfg, cycles, seed=3, steps=steps)
    sb3 = agents.train(tiny_config(store, *BC), cycles, seed=3, steps=steps)
    client = _client(cfg)
    for res in (*group, alone, sb3):
        assert res.status == "FINISHED" and "bc/action_rmse" in client.get_run(res.run_id).data.metrics
    assert client.get_run(group[1].run_id).data.metrics["bc/action_rmse"] == pytest.approx(
        client.get_run(alone.run_id).data.metrics["bc/action_rmse"], rel=1e-6
    )
    mine = PPO.load(group[1].model_path, device="cpu").policy.state_dict()
    # Against SB3 the hidden tanh is torch's, not numpy's (workbench.agents.activations: within 1.4 ulp),
    # and 20 clone epochs carry that rounding to a few 1e-6 in the critic: the off-policy tests' atol.
    for other, atol in ((alone, 1e-6), (sb3, 1e-5)):
        theirs = PPO.load(other.model_path, device="cpu").policy.state_dict()
        for name, tensor in theirs.items():
            torch.testing.assert_close(mine[name], tensor, atol=atol, rtol=1e-5, msg=name)
    unrelated = PPO.load(group[0].model_path, device="cpu").policy.state_dict()
    assert not torch.equal(unrelated["action_net.weight"], mine["action_net.weight"])


@pytest.mark.parametrize(
    ("override", "field"),
    [
        ("clone.epochs=0", "clone.epochs"),
        ("clone.batch_size=-1", "clone.batch_size"),
        ("clone.learning_rate=0", "clone.learning_rate"),
        ("clone.learning_rate=nan", "clone.learning_rate"),
        ("clone.initial_socs=0.65,1.5", "clone.initial_socs"),
        ("clone.initial_socs=nan", "clone.initial_socs"),
        ("clone.initial_socs=", "clone.initial_socs"),
        ("clone.dagger_rounds=-1", "clone.dagger_rounds"),
    ],
)
def test_a_bad_bc_value_is_an_error_naming_the_field(store: Path, override: str, field: str) -> None:
    cfg = tiny_config(store, *BC, override)
    with pytest.raises(ConfigError, match=rf"{field}: .*got"):
        agents.train(cfg, [creep_cycle()], seed=0, steps=64)


def test_pretrain_is_a_choice_of_the_config() -> None:
    with pytest.raises(ConfigError, match=r"ppo.pretrain: 'dagger' is not one of 'none', 'dp-bc'"):
        load_config(None, ["ppo.pretrain=dagger"])
    assert load_config(None, []).ppo.pretrain == "none"  # the paper's method stays the default


def test_cli_train_init_sets_ppo_pretrain(store: Path) -> None:
    uri = f"sqlite:///{store / 'mlflow.db'}"
    base = ["train", "--cycles", "udds", "--steps", "128", "--json", f"--set=tracking.mlflow_uri={uri}"]
    base += [f"--set={s}" for s in (*TINY, "clone.epochs=2")]
    runner, client = CliRunner(), MlflowClient(uri)
    out = runner.invoke(app, [*base, "--init", "dp-bc"])
    assert out.exit_code == 0, out.output
    run = client.get_run(json.loads(out.stdout)["run_id"])
    assert run.data.params["pretrain"] == "dp-bc" and run.data.metrics["bc/samples"] == 5 * 1370
    scratch = [a for a in base if a != "--set=clone.epochs=2"]
    out = runner.invoke(app, [*scratch, "--set=ppo.pretrain=dp-bc", "--init", "scratch"])  # --init wins
    assert out.exit_code == 0, out.output
    run = client.get_run(json.loads(out.stdout)["run_id"])
    assert run.data.params["cfg.ppo.pretrain"] == "none" and "bc/samples" not in run.data.metrics
    # a clone.* value no one reads would only split the scratch run's keys: refused, naming it
    out = runner.invoke(app, [*base, "--init", "scratch"])
    assert out.exit_code != 0 and "clone.epochs = 2 applies only to agent.algo = 'dp-clone' or" in out.output
    out = runner.invoke(app, [*base, "--init", "expert"])
    assert out.exit_code == 2 and "--init must be scratch or dp-bc, got 'expert'" in out.output


@pytest.mark.parametrize(
    ("loss", "want"),
    [
        (["clone.action_loss=mse"], 0.7 * -1.0 + 0.3 * 0.5),
        (["clone.action_loss=l1"], -1.0),
        (["clone.action_loss=quantile", "clone.action_quantile=0.6"], -1.0),
        (["clone.action_loss=quantile", "clone.action_quantile=0.8"], 0.5),
    ],
)
def test_the_action_loss_fits_the_mean_or_a_quantile_of_bimodal_labels(loss: list[str], want: float) -> None:
    """One state labelled 70 % engine off (-1) and 30 % running (0.5), DP's on/off split in similar
    states: MSE fits the mean, -0.55, a low running power no label asks for; L1 fits the median, off;
    the pinball loss its quantile: off up to 0.7, running above."""
    cfg = load_config(TUNED, ["env.action_map=power", *loss, "clone.epochs=60"])
    model = build_model(cfg.ppo, training_env([creep_cycle()], cfg), 0)
    n = 1000
    actions = np.where(np.arange(n) < 0.7 * n, -1.0, 0.5).astype(np.float32)[:, None]
    demos = Demonstrations(
        observations=np.tile(np.array([[0.1, 0.0, 0.3]], dtype=np.float32), (n, 1)),
        actions=actions,
        returns=np.zeros(n, dtype=np.float32),
        cycle_ids=("bimodal",),
        initial_socs=(0.65,),
        lengths=(n,),
    )
    clone(model.policy, demos, cfg.clone, 0)
    mean = float(model.predict(demos.observations[0], deterministic=True)[0][0])
    # Adam at the default 1e-2 on the quantile losses' sign-like gradients leaves a jitter of a few
    # hundredths (up to 0.07 measured at q = 0.6, where the net pull is weakest): far from the other fits
    assert mean == pytest.approx(want, abs=0.1), (loss, mean)


def test_a_quantile_outside_0_1_is_an_error_naming_the_field() -> None:
    cfg = load_config(TUNED, ["clone.action_loss=quantile", "clone.action_quantile=1.0"])
    model = build_model(cfg.ppo, training_env([creep_cycle()], cfg), 0)
    empty = Demonstrations(
        np.zeros((0, 3), np.float32), np.zeros((0, 1), np.float32), np.zeros(0, np.float32), (), (), ()
    )
    with pytest.raises(ConfigError, match=r"clone\.action_quantile: must lie in \(0, 1\), got 1\.0"):
        clone(model.policy, empty, cfg.clone, 0)
    unused = load_config(TUNED, ["clone.action_loss=l1", "clone.action_quantile=0.7"])
    with pytest.raises(
        ConfigError, match=r"clone\.action_quantile = 0\.7 applies only to .*'quantile', got 'l1'"
    ):
        clone(model.policy, empty, unused.clone, 0)
