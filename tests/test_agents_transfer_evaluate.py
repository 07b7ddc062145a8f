"""Transfer (expert, hidden, scratch), evaluation and the agent CLI, on a real temporary MLflow store.

Learning rate 0 makes an update a no-op (Adam's step is lr x a finite ratio), so a student trained with
it still holds exactly its initial parameters: the end-to-end check of what ``transfer`` copied.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import polars as pl
import pytest
import torch
from mlflow.tracking import MlflowClient
from test_agents_train import creep_cycle, tiny_config, urban_cycle
from typer.testing import CliRunner

from workbench import agents
from workbench.agents.ppo import build_model
from workbench.baselines.dp import GRID_TOLERANCE_PCT
from workbench.cli import app
from workbench.config import WorkbenchConfig
from workbench.data.vehicles import load_powertrain
from workbench.envs import BatchedHybridEnv
from workbench.metrics import summarize


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("agents-transfer")


@pytest.fixture(scope="module")
def frozen_cfg(store: Path) -> WorkbenchConfig:
    return tiny_config(store, "ppo.learning_rate=0")


@pytest.fixture(scope="module")
def frozen_expert(frozen_cfg: WorkbenchConfig) -> str:
    result = agents.train(frozen_cfg, [creep_cycle()], seed=0, steps=128)
    assert result.status == "FINISHED"
    return result.run_id


@pytest.fixture(scope="module")
def expert(store: Path) -> tuple[WorkbenchConfig, str]:
    cfg = tiny_config(store)
    result = agents.train(cfg, [creep_cycle()], seed=0, steps=256)
    assert result.status == "FINISHED"
    return cfg, result.run_id


def _state(run_id: str, cfg: WorkbenchConfig) -> dict[str, torch.Tensor]:
    return dict(agents.load_model(run_id, cfg).policy.state_dict())


def test_init_from_expert_copies_every_actor_and_critic_tensor(expert: tuple[WorkbenchConfig, str]) -> None:
    cfg, run_id = expert
    teacher = agents.load_model(run_id, cfg)
    student = build_model(cfg.ppo, BatchedHybridEnv.from_pool([urban_cycle()], 2, cfg.env), seed=7)
    fresh = {k: v.clone() for k, v in student.policy.state_dict().items()}
    copied = agents.init_from_expert(student, teacher, "expert")
    assert copied == sorted(teacher.policy.state_dict())
    assert {k.split(".")[0] for k in copied} == {"log_std", "mlp_extractor", "action_net", "value_net"}
    for key, value in teacher.policy.state_dict().items():
        assert torch.equal(student.policy.state_dict()[key], value), key
    assert any(not torch.equal(fresh[k], student.policy.state_dict()[k]) for k in copied)
    assert not student.policy.optimizer.state  # Adam starts without moment estimates


def test_init_hidden_copies_only_the_hidden_layers(expert: tuple[WorkbenchConfig, str]) -> None:
    cfg, run_id = expert
    teacher = agents.load_model(run_id, cfg)
    student = build_model(cfg.ppo, BatchedHybridEnv.from_pool([urban_cycle()], 2, cfg.env), seed=7)
    fresh = {k: v.clone() for k, v in student.policy.state_dict().items()}
    copied = agents.init_from_expert(student, teacher, "hidden")
    assert copied and all(k.startswith("mlp_extractor.") for k in copied)
    now = student.policy.state_dict()
    for key, value in now.items():
        source = teacher.policy.state_dict() if key in copied else fresh
        assert torch.equal(value, source[key]), key


def test_transfer_run_starts_from_every_expert_tensor(
    frozen_cfg: WorkbenchConfig, frozen_expert: str
) -> None:
    result = agents.transfer(frozen_cfg, frozen_expert, urban_cycle(), episodes=1, seed=1)
    assert result.status == "FINISHED"
    teacher = _state(frozen_expert, frozen_cfg)
    student = _state(result.run_id, frozen_cfg)
    assert student.keys() == teacher.keys()
    for key in teacher:
        assert torch.equal(student[key], teacher[key]), key
    run = MlflowClient(frozen_cfg.tracking.mlflow_uri).get_run(result.run_id)
    assert run.data.tags["workbench.role"] == "student"
    assert run.data.tags["workbench.init"] == "expert"
    assert run.data.tags["workbench.expert_run_id"] == frozen_expert
    assert run.data.tags["workbench.cycle"] == "synthetic-urban"
    assert run.data.params["from_run_id"] == frozen_expert
    assert len(result.episode_rewards) == 1 and "jumpstart_reward" in result.metrics


def test_scratch_and_hidden_runs_do_not_take_the_expert_heads(
    frozen_cfg: WorkbenchConfig, frozen_expert: str
) -> None:
    scratch = agents.transfer(frozen_cfg, frozen_expert, urban_cycle(), episodes=1, seed=1, init="scratch")
    hidden = agents.transfer(frozen_cfg, frozen_expert, urban_cycle(), episodes=1, seed=1, init="hidden")
    teacher = _state(frozen_expert, frozen_cfg)
    fresh = _state(scratch.run_id, frozen_cfg)
    half = _state(hidden.run_id, frozen_cfg)
    weights = [k for k in teacher if k.endswith("weight")]
    assert weights
    for key in weights:  # SB3 initialises biases and log_std to 0, weights orthogonally at random
        assert not torch.equal(fresh[key], teacher[key]), key
    for key in teacher:
        expected = teacher[key] if key.startswith("mlp_extractor.") else fresh[key]
        assert torch.equal(half[key], expected), key
    client = MlflowClient(frozen_cfg.tracking.mlflow_uri)
    tags = client.get_run(scratch.run_id).data.tags
    assert tags["workbench.role"] == "scratch" and "workbench.expert_run_id" not in tags
    assert client.get_run(hidden.run_id).data.tags["workbench.init"] == "hidden"


def test_transfer_refuses_other_hyperparameters_naming_them(
    frozen_cfg: WorkbenchConfig, frozen_expert: str, store: Path
) -> None:
    other = tiny_config(store, "ppo.learning_rate=0", "ppo.gamma=0.99")
    with pytest.raises(ValueError, match=r"ppo\.gamma: expert 0\.9, given 0\.99"):
        agents.transfer(other, frozen_expert, urban_cycle(), episodes=1, seed=1)
    assert agents.run_config(frozen_expert, other).ppo == frozen_cfg.ppo


def test_transfer_nests_under_a_parent_run(frozen_cfg: WorkbenchConfig, frozen_expert: str) -> None:
    client = MlflowClient(frozen_cfg.tracking.mlflow_uri)
    experiment = client.get_experiment_by_name(frozen_cfg.tracking.experiment)
    assert experiment is not None
    parent = client.create_run(experiment.experiment_id, run_name="study-parent").info.run_id
    child = agents.transfer(
        frozen_cfg, None, urban_cycle(), episodes=1, seed=2, init="scratch", parent_run_id=parent
    )
    client.set_terminated(parent)
    assert client.get_run(child.run_id).data.tags["mlflow.parentRunId"] == parent


def test_evaluation_has_one_row_per_second_and_matches_its_metrics(
    expert: tuple[WorkbenchConfig, str], tmp_path: Path
) -> None:
    cfg, run_id = expert
    cycle = urban_cycle()
    result = agents.evaluate(run_id, cycle, cfg=cfg)
    traj = result.trajectory
    assert traj.height == cycle.duration_s
    assert traj["t_s"].to_list() == list(range(cycle.duration_s))
    np.testing.assert_allclose(traj["speed_m_per_s"].to_numpy(), cycle.speed_m_per_s)
    for column in ("soc", "engine_power_kw", "battery_power_kw", "engine_torque_nm", "engine_speed_rpm"):
        assert column in traj.columns
    assert result.metrics["total_reward"] == pytest.approx(float(traj["reward"].sum()), rel=1e-12)
    assert result.metrics["fuel_g"] == pytest.approx(float(traj["fuel_g"].sum()), rel=1e-12)
    assert result.metrics["final_soc"] == float(traj["soc_next"][-1])
    assert result.metrics["duration_s"] == cycle.duration_s
    battery = load_powertrain(cfg.env.vehicle).params.battery
    for key, value in summarize(traj, battery.capacity_ah, battery.open_circuit_voltage_v).to_dict().items():
        assert result.metrics[key] == pytest.approx(value, rel=1e-12), key
    # DP of the same objective on the same cycle is the optimum: no policy beats it beyond grid error.
    assert math.isfinite(result.metrics["gap_to_dp_pct"])
    assert result.metrics["reward_gap_to_dp_pct"] >= -GRID_TOLERANCE_PCT
    # The yardstick: no policy uses less fuel than the least fuel at its own final SOC beyond grid error,
    # and the gaps are the baseline suite's (one definition, workbench.baselines.yardstick).
    assert result.metrics["gap_to_dp_pct"] >= -GRID_TOLERANCE_PCT
    from workbench.baselines.yardstick import evaluation_metrics

    shared = evaluation_metrics(traj, cycle, cfg.env)
    for key, value in shared.items():
        assert result.metrics[key] == pytest.approx(value, rel=1e-12), key

    client = MlflowClient(cfg.tracking.mlflow_uri)
    local = client.download_artifacts(run_id, "trajectories/synthetic-urban.parquet", str(tmp_path))
    assert pl.read_parquet(local).equals(traj)
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"  # evaluation does not reopen the run
    assert run.data.metrics["eval/synthetic-urban/total_reward"] == pytest.approx(
        result.metrics["total_reward"]
    )
    again = agents.evaluate(run_id, cycle, cfg=cfg, log=False)
    assert again.trajectory.equals(traj)  # deterministic


@pytest.mark.realdata
def test_cli_train_transfer_evaluate_json(store: Path) -> None:
    runner = CliRunner()
    base = [
        f"--set=tracking.mlflow_uri=sqlite:///{store / 'mlflow.db'}",
        "--set=tracking.experiment=agents-cli",
    ]
    tiny = [
        f"--set={s}" for s in ("ppo.net_arch=16,16", "ppo.n_envs=2", "ppo.n_steps=64", "ppo.batch_size=32")
    ]
    args = ["train", "--split", "n5-incl-s0", "--steps", "256", "--seed", "0", "--json", *base, *tiny]
    out = runner.invoke(app, args)
    assert out.exit_code == 0, out.output
    trained = json.loads(out.stdout)
    assert trained["status"] == "FINISHED" and trained["metrics"]["timesteps"] == 256
    split = agents.split_from_spec("n5-incl-s0")
    run = MlflowClient(f"sqlite:///{store / 'mlflow.db'}").get_run(trained["run_id"])
    assert run.data.tags["workbench.split_id"] == split.split_id
    assert run.data.params["cycle_ids"] == ",".join(split.source_ids)
    assert run.data.params["data_hash"].startswith("cmap:")
    # Without --config/--set for ppo, transfer takes the expert's hyperparameters.
    out = runner.invoke(
        app, ["transfer", "--from", trained["run_id"], "--cycle", "hwfet", "--episodes", "2", "--json", *base]
    )
    assert out.exit_code == 0, out.output
    student = json.loads(out.stdout)
    assert student["metrics"]["episodes"] == 2
    out = runner.invoke(app, ["evaluate", "--run", student["run_id"], "--cycle", "udds", "--json", *base])
    assert out.exit_code == 0, out.output
    evaluated = json.loads(out.stdout)
    assert evaluated["run_id"] == student["run_id"] and evaluated["metrics"]["duration_s"] == 1370
    assert math.isfinite(evaluated["metrics"]["total_reward"])


def test_cli_usage_errors_exit_2() -> None:
    runner = CliRunner()
    out = runner.invoke(app, ["train", "--cycles", "udds", "--seed", "0"])
    assert out.exit_code == 2 and "exactly one budget" in out.output
    out = runner.invoke(app, ["train", "--split", "twenty", "--steps", "64"])
    assert out.exit_code == 2 and "n<N>-<incl|excl>-s<SEED>" in out.output
    out = runner.invoke(app, ["transfer", "--cycle", "udds", "--init", "expert"])
    assert out.exit_code == 2 and "needs --from" in out.output


def test_split_spec_parser() -> None:
    spec = agents.parse_split_spec("n20-incl-s0")
    assert (spec.n_source, spec.include_targets, spec.seed) == (20, True, 0)
    assert agents.parse_split_spec("n5-excl-s12") == agents.SplitSpec(5, False, 12)
    with pytest.raises(ValueError, match=r"e\.g\. n20-incl-s0"):
        agents.parse_split_spec("n20-incl")


def test_same_setup_check_reads_keys_missing_from_older_experts_as_defaults(tmp_path: Path) -> None:
    from workbench.agents.training import _check_same_setup
    from workbench.config import to_dict

    cfg = tiny_config(tmp_path)
    old = {"ppo": to_dict(cfg.ppo), "env": to_dict(cfg.env)}
    del old["ppo"]["log_std_init"], old["ppo"]["reward_scale"]  # saved before these options existed
    _check_same_setup(cfg, old, "old-run")
    with pytest.raises(ValueError, match=r"ppo\.reward_scale"):
        _check_same_setup(tiny_config(tmp_path, "ppo.reward_scale=0.01"), old, "old-run")
