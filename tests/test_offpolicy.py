"""SAC and TD3 beside PPO (``agent.algo``): train, transfer and evaluate end to end on a real temporary
MLflow store, the expert's tensors in the student, the algorithm travelling with the model, and the
setups that are refused (a PPO expert for a SAC student).

A "frozen" pair trains with ``offpolicy.learning_starts`` above its budget, so no gradient step (and no
Polyak update of the targets) runs: a student trained so still holds exactly what ``transfer`` copied.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.logger import Logger
from test_agents_train import creep_cycle, tiny_config, urban_cycle
from typer.testing import CliRunner

from workbench import agents
from workbench.agents.algorithms import Agent, build_agent, init_agent_from_expert
from workbench.agents.artifacts import load_spec
from workbench.agents.callbacks import DivergenceGuard, TrainingDivergedError
from workbench.agents.ppo import probe_observations
from workbench.cli import app
from workbench.config import ConfigError, WorkbenchConfig, load_config, neutral_keys, result_sections
from workbench.envs import BatchedHybridEnv
from workbench.studies import RunSpec, load_definition
from workbench.studies.experts import config_key

ALGOS = ("sac", "td3")
CLASSES = {"sac": SAC, "td3": TD3}
SMALL = ("offpolicy.buffer_size=5000", "offpolicy.batch_size=32", "offpolicy.learning_starts=64")
FROZEN = ("offpolicy.buffer_size=5000", "offpolicy.learning_starts=100000")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("offpolicy")


def _cfg(store: Path, algo: str, *overrides: str) -> WorkbenchConfig:
    return tiny_config(store, f"agent.algo={algo}", *overrides)


@pytest.fixture(scope="module", params=ALGOS)
def expert(request: pytest.FixtureRequest, store: Path) -> tuple[str, WorkbenchConfig, agents.TrainResult]:
    """A SAC or TD3 expert trained for 300 env steps (about 120 gradient steps) on the creep cycle."""
    algo = str(request.param)
    cfg = _cfg(store, algo, *SMALL)
    result = agents.train(cfg, [creep_cycle()], seed=0, steps=300)
    assert result.status == "FINISHED", result.failure_reason
    return algo, cfg, result


def _state(model: Agent) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.policy.state_dict().items()}


def test_an_offpolicy_expert_is_tracked_as_a_ppo_run_is(
    expert: tuple[str, WorkbenchConfig, agents.TrainResult],
) -> None:
    algo, cfg, result = expert
    run = MlflowClient(cfg.tracking.mlflow_uri).get_run(result.run_id)
    assert run.data.tags["workbench.role"] == "expert" and run.data.tags["workbench.seed"] == "0"
    assert run.data.params["cfg.agent.algo"] == algo
    assert run.data.params["cfg.offpolicy.learning_starts"] == "64"
    assert run.data.params["budget.steps"] == "300" and "data_hash" in run.data.params
    artifacts = {a.path for a in MlflowClient(cfg.tracking.mlflow_uri).list_artifacts(result.run_id)}
    assert {"provenance.json", "model"} <= artifacts
    history = MlflowClient(cfg.tracking.mlflow_uri).get_metric_history(result.run_id, "episode/total_reward")
    assert len(history) == result.metrics["episodes"] == 2  # 2 envs x 150 steps, 120 s episodes
    assert result.metrics["timesteps"] == 300
    assert math.isfinite(result.metrics["final_critic_loss"])
    assert math.isfinite(result.metrics["final_actor_loss"])
    if algo == "sac":
        assert 0.0 < result.metrics["final_ent_coef"] < 1.0  # learned down from its initial 1.0
    spec = load_spec(result.run_id, cfg)
    assert spec["algorithm"] == CLASSES[algo].__name__
    assert spec["agent"] == {"algo": algo} and spec["offpolicy"]["batch_size"] == 32


def test_the_loaded_model_acts_as_the_trained_one(
    expert: tuple[str, WorkbenchConfig, agents.TrainResult],
) -> None:
    """model.json's probe holds the in-memory model's deterministic actions at the end of training."""
    algo, cfg, result = expert
    loaded = agents.load_model(result.run_id, cfg)
    assert type(loaded) is CLASSES[algo]
    actions, _ = loaded.predict(probe_observations(), deterministic=True)
    probe = np.asarray(load_spec(result.run_id, cfg)["probe"]["actions"])
    np.testing.assert_allclose(np.asarray(actions, dtype=np.float64).ravel(), probe, rtol=0, atol=1e-6)
    assert np.ptp(probe) > 0  # the probe tells observations apart


def _teacher_and_student(
    expert: tuple[str, WorkbenchConfig, agents.TrainResult],
) -> tuple[str, Agent, Agent, dict[str, torch.Tensor]]:
    """The algorithm, the loaded expert, a fresh student of its config (seed 7) and its initial tensors."""
    algo, cfg, result = expert
    teacher = agents.load_model(result.run_id, cfg)
    student = build_agent(cfg, BatchedHybridEnv.from_pool([urban_cycle()], 2, cfg.env), seed=7)
    return algo, teacher, student, _state(student)


def test_init_expert_copies_every_actor_critic_and_target_tensor(
    expert: tuple[str, WorkbenchConfig, agents.TrainResult],
) -> None:
    algo, teacher, student, fresh = _teacher_and_student(expert)
    copied = init_agent_from_expert(student, teacher, "expert")
    groups = {k.split(".")[0] for k in copied}
    assert groups == (
        {"actor", "critic", "critic_target", "log_ent_coef"}
        if algo == "sac"
        else {"actor", "actor_target", "critic", "critic_target"}
    )
    for key, value in teacher.policy.state_dict().items():
        assert torch.equal(student.policy.state_dict()[key], value), key
    assert all(
        not torch.equal(fresh[k], student.policy.state_dict()[k]) for k in copied if k.endswith("weight")
    )
    if isinstance(student, SAC) and isinstance(teacher, SAC):
        assert student.log_ent_coef is not None and teacher.log_ent_coef is not None
        assert torch.equal(student.log_ent_coef, teacher.log_ent_coef)
        assert student.ent_coef_optimizer is not None and not student.ent_coef_optimizer.state
        # the copy is in place: the student's optimizer still steps its coefficient
        assert student.ent_coef_optimizer.param_groups[0]["params"][0] is student.log_ent_coef
    assert not student.actor.optimizer.state and not student.critic.optimizer.state


def test_init_hidden_copies_the_hidden_layers_only(
    expert: tuple[str, WorkbenchConfig, agents.TrainResult],
) -> None:
    algo, teacher, student, fresh = _teacher_and_student(expert)
    copied = init_agent_from_expert(student, teacher, "hidden")
    # 16x16: linear layers 0 and 2 are hidden, 4 is the head (Q, or TD3's action); SAC's actor heads
    # are actor.mu and actor.log_std beside actor.latent_pi
    assert copied and not any(
        ".4." in k or k.startswith(("actor.mu.weight", "actor.log_std")) for k in copied
    )
    assert any(k.startswith("critic_target.") for k in copied)
    for key, value in student.policy.state_dict().items():
        source = teacher.policy.state_dict() if key in copied else fresh
        assert torch.equal(value, source[key]), key
    del algo


@pytest.mark.parametrize("algo", ALGOS)
def test_transfer_end_to_end_starts_from_the_expert_and_evaluates(store: Path, algo: str) -> None:
    cfg = _cfg(store, algo, *FROZEN)
    trained = agents.train(cfg, [creep_cycle()], seed=0, steps=200)
    assert trained.status == "FINISHED"
    result = agents.transfer(cfg, trained.run_id, urban_cycle(), episodes=2, seed=1)
    assert result.status == "FINISHED" and result.metrics["episodes"] == 2
    teacher = _state(agents.load_model(trained.run_id, cfg))
    student = _state(agents.load_model(result.run_id, cfg))
    assert student.keys() == teacher.keys()
    for key in teacher:
        assert torch.equal(student[key], teacher[key]), key
    run = MlflowClient(cfg.tracking.mlflow_uri).get_run(result.run_id)
    assert run.data.tags["workbench.role"] == "student" and run.data.tags["workbench.init"] == "expert"
    assert run.data.tags["workbench.expert_run_id"] == trained.run_id
    assert run.data.params["from_run_id"] == trained.run_id
    assert "jumpstart_reward" in result.metrics

    ev = agents.evaluate(result.run_id, urban_cycle(), cfg=cfg)
    assert ev.trajectory.height == urban_cycle().duration_s
    assert math.isfinite(ev.metrics["total_reward"]) and math.isfinite(ev.metrics["gap_to_dp_pct"])
    logged = MlflowClient(cfg.tracking.mlflow_uri).get_run(result.run_id)
    assert logged.data.metrics["eval/synthetic-urban/total_reward"] == pytest.approx(
        ev.metrics["total_reward"]
    )
    assert logged.data.tags["workbench.evaluated.synthetic-urban"] == "true"


def test_a_ppo_expert_cannot_seed_a_sac_student(store: Path) -> None:
    ppo_cfg = tiny_config(store)
    ppo_expert = agents.train(ppo_cfg, [creep_cycle()], seed=0, steps=128)
    assert ppo_expert.status == "FINISHED"
    assert type(agents.load_model(ppo_expert.run_id, ppo_cfg)) is PPO
    sac_cfg = _cfg(store, "sac")
    with pytest.raises(ValueError, match=r"agent\.algo: expert 'ppo', given 'sac'"):
        agents.transfer(sac_cfg, ppo_expert.run_id, urban_cycle(), episodes=1, seed=1)
    # the CLI's --algo goes over the expert's config, so the check still sees it
    base = [
        f"--set=tracking.mlflow_uri={ppo_cfg.tracking.mlflow_uri}",
        "--set=tracking.experiment=agents-test",
    ]
    out = CliRunner().invoke(
        app, ["transfer", "--from", ppo_expert.run_id, "--cycle", "udds", "--algo", "sac", *base]
    )
    assert out.exit_code == 2 and "agent.algo: expert 'ppo', given 'sac'" in out.output
    # and directly: the models of two algorithms do not mix
    student = build_agent(sac_cfg, BatchedHybridEnv.from_pool([urban_cycle()], 2, sac_cfg.env), seed=0)
    with pytest.raises(ValueError, match="a PPO expert cannot initialise a SAC student"):
        init_agent_from_expert(student, agents.load_model(ppo_expert.run_id, ppo_cfg), "expert")


def test_the_vectorised_trainer_takes_sac_and_td3_and_refuses_the_clone_naming_both_fields(
    tmp_path: Path,
) -> None:
    path = tmp_path / "x.toml"
    path.write_text('[ppo]\ntrainer = "vectorised"\n[agent]\nalgo = "dp-clone"\n')
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert str(path) in msg and "ppo.trainer = 'vectorised'" in msg and "agent.algo = 'dp-clone'" in msg
    for algo in ALGOS:
        assert load_config(None, ["ppo.trainer=vectorised", f"agent.algo={algo}"]).agent.algo == algo
    assert load_config(None, ["ppo.trainer=vectorised"]).agent.algo == "ppo"  # PPO's default stays
    out = CliRunner().invoke(app, ["train", "--cycles", "udds", "--steps", "64", "--algo", "a2c"])
    assert out.exit_code == 2 and "--algo must be one of ppo, sac, td3" in out.output


def test_offpolicy_settings_are_checked_and_named(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[offpolicy]\ntau = 1.5\n")
    with pytest.raises(ConfigError, match=r"bad\.toml: offpolicy\.tau: must be in \(0, 1\], got 1\.5"):
        load_config(path)
    with pytest.raises(ConfigError, match=r"offpolicy\.ent_coef: 'learned' is not one of 'auto', 'fixed'"):
        load_config(None, ["offpolicy.ent_coef=learned"])
    with pytest.raises(ConfigError, match=r"offpolicy\.gradient_steps: must be >= 1 or -1, got 0"):
        load_config(None, ["offpolicy.gradient_steps=0"])
    assert load_config().agent.algo == "ppo"


def test_the_algorithm_and_its_section_decide_registry_keys_but_not_under_ppo() -> None:
    """Under PPO the off-policy sections change no key (every cached PPO expert and study stays valid); under
    SAC or TD3 the algorithm and every off-policy setting do."""
    ppo = load_config()
    key = config_key(ppo, "h", "sqlite:///m.db", {"seed": 0})
    assert set(result_sections(ppo)) == {"ppo", "env"}
    assert config_key(load_config(None, ["offpolicy.tau=0.01"]), "h", "sqlite:///m.db", {"seed": 0}) == key
    assert {"agent.algo", "offpolicy.tau", "ppo.group_size"} <= neutral_keys(ppo)
    sac = load_config(None, ["agent.algo=sac"])
    sac_key = config_key(sac, "h", "sqlite:///m.db", {"seed": 0})
    td3_key = config_key(load_config(None, ["agent.algo=td3"]), "h", "sqlite:///m.db", {"seed": 0})
    assert len({key, sac_key, td3_key}) == 3
    tau = load_config(None, ["agent.algo=sac", "offpolicy.tau=0.01"])
    assert config_key(tau, "h", "sqlite:///m.db", {"seed": 0}) != sac_key
    assert neutral_keys(sac) == {"ppo.group_size"}
    # a study's config hash likewise: an off-policy setting resumes a PPO study, the algorithm does not
    spec = RunSpec(load_definition("transfer_vs_scratch"), "quick")
    tau_spec = dataclasses.replace(spec, overrides=("offpolicy.tau=0.01",))
    sac_spec = dataclasses.replace(spec, overrides=("agent.algo=sac",))
    assert tau_spec.config_hash() == spec.config_hash() != sac_spec.config_hash()


@pytest.mark.parametrize("algo", ALGOS)
def test_the_divergence_guard_reads_offpolicy_losses(tmp_path: Path, algo: str) -> None:
    cfg = _cfg(tmp_path, algo)
    model = build_agent(cfg, BatchedHybridEnv.from_pool([urban_cycle()], 2, cfg.env), seed=0)
    model.set_logger(Logger(folder=None, output_formats=[]))
    guard = DivergenceGuard()
    guard.init_callback(model)
    guard.check_update()
    model.logger.record("train/critic_loss", float("nan"))
    with pytest.raises(TrainingDivergedError, match=r"train/critic_loss is nan"):
        guard.check_update()


def test_cli_trains_td3_and_evaluate_reads_the_algorithm_from_the_run(store: Path) -> None:
    runner = CliRunner()
    base = [
        f"--set=tracking.mlflow_uri=sqlite:///{store / 'mlflow.db'}",
        "--set=tracking.experiment=offpolicy-cli",
    ]
    tiny = [f"--set={s}" for s in ("ppo.net_arch=16,16", "ppo.n_envs=2", *SMALL)]
    args = ["train", "--cycles", "udds", "--steps", "200", "--algo", "td3", "--json", *base, *tiny]
    out = runner.invoke(app, args)
    assert out.exit_code == 0, out.output
    trained = json.loads(out.stdout)
    assert trained["status"] == "FINISHED"
    run = MlflowClient(f"sqlite:///{store / 'mlflow.db'}").get_run(trained["run_id"])
    assert run.data.params["cfg.agent.algo"] == "td3"
    out = runner.invoke(app, ["evaluate", "--run", trained["run_id"], "--cycle", "udds", "--json", *base])
    assert out.exit_code == 0, out.output
    assert math.isfinite(json.loads(out.stdout)["metrics"]["total_reward"])
