"""``agents.train``/``transfer`` with ``ppo.trainer = "vectorised"`` and ``train_many`` groups, recorded in a
real temporary MLflow store as SB3 runs are (tiny networks, short budgets).

An SB3 run and a vectorised run of the same arguments must have the same param names, the documented
episode and per-run metrics, the same model artifacts and the same tags (plus the trainer's two); the
saved zip loads with ``PPO.load`` and evaluates. In a group, a diverged agent's run ends FAILED with its
reason while the others finish; SIGTERM ends every run of the group KILLED.
"""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch
from mlflow.tracking import MlflowClient
from stable_baselines3 import PPO
from test_agents_train import SPLIT, creep_cycle, tiny_config, urban_cycle

from workbench import agents
from workbench.agents.ppo import probe_observations
from workbench.config import WorkbenchConfig
from workbench.tags import FAILURE_REASON, GROUP_SIZE, TRAINER

EPISODE_METRICS = ("episode/total_reward", "episode/fuel_g", "episode/final_soc", "episode/end_wall_s")
RUN_METRICS = (
    "jumpstart_reward",
    "final_reward",
    "episodes_to_95pct",
    "seconds_to_95pct",
    "normalized_auc",
    "episodes",
    "timesteps",
    "train_wall_s",
    "steps_per_s",
    "final_value_loss",
    "final_loss",
)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("agents-train-many")


@pytest.fixture(scope="module")
def sb3_cfg(store: Path) -> WorkbenchConfig:
    return tiny_config(store)


@pytest.fixture(scope="module")
def vec_cfg(store: Path) -> WorkbenchConfig:
    return tiny_config(store, "ppo.trainer=vectorised")


def _client(cfg: WorkbenchConfig) -> MlflowClient:
    return MlflowClient(cfg.tracking.mlflow_uri)


def _metric_names(client: MlflowClient, run_id: str) -> set[str]:
    return set(client.get_run(run_id).data.metrics)


def _artifacts(client: MlflowClient, run_id: str) -> set[str]:
    return {a.path for a in client.list_artifacts(run_id, "model")} | {
        a.path for a in client.list_artifacts(run_id) if not a.is_dir
    }


def _assert_recorded_alike(client: MlflowClient, sb3_id: str, vec_id: str, group_size: int) -> None:
    sb3, vec = client.get_run(sb3_id), client.get_run(vec_id)
    assert sb3.info.status == vec.info.status == "FINISHED"
    assert set(vec.data.params) == set(sb3.data.params)
    assert vec.data.params["cfg.ppo.trainer"] == "vectorised"
    assert {k: v for k, v in vec.data.params.items() if not k.startswith("cfg.ppo.trainer")} == {
        k: v for k, v in sb3.data.params.items() if not k.startswith("cfg.ppo.trainer")
    }
    assert set(vec.data.tags) - set(sb3.data.tags) == {TRAINER, GROUP_SIZE}
    assert vec.data.tags[TRAINER] == "vectorised" and vec.data.tags[GROUP_SIZE] == str(group_size)
    sb3_names, vec_names = _metric_names(client, sb3_id), _metric_names(client, vec_id)
    for name in (*EPISODE_METRICS, *RUN_METRICS):
        assert name in sb3_names and name in vec_names, name
    assert vec_names <= sb3_names, vec_names - sb3_names  # per-update train/*: the last update only
    assert _artifacts(client, vec_id) == _artifacts(client, sb3_id)
    assert {"model/model.zip", "model/model.json", "provenance.json"} <= _artifacts(client, vec_id)


def test_vectorised_train_records_what_an_sb3_run_records(
    sb3_cfg: WorkbenchConfig, vec_cfg: WorkbenchConfig
) -> None:
    kwargs = {"seed": 0, "steps": 512, "split": SPLIT, "tags": {"workbench.study": "unit"}}
    sb3 = agents.train(sb3_cfg, [creep_cycle()], **kwargs)  # type: ignore[arg-type]
    vec = agents.train(vec_cfg, [creep_cycle()], **kwargs)  # type: ignore[arg-type]
    client = _client(vec_cfg)
    _assert_recorded_alike(client, sb3.run_id, vec.run_id, group_size=1)
    # 512 steps over 2 envs on a 120 s cycle: 4 episodes, each at its index
    history = sorted(client.get_metric_history(vec.run_id, "episode/total_reward"), key=lambda m: m.step)
    assert [m.step for m in history] == [0, 1, 2, 3]
    assert [m.value for m in history] == vec.episode_rewards
    assert vec.metrics["timesteps"] == 512 == client.get_run(vec.run_id).data.metrics["timesteps"]
    model = PPO.load(vec.model_path, device="cpu")
    spec = agents.load_spec(vec.run_id, vec_cfg)
    actions, _ = model.predict(probe_observations(), deterministic=True)
    assert actions.ravel().tolist() == pytest.approx(spec["probe"]["actions"], abs=1e-6)
    ev = agents.evaluate(vec.run_id, urban_cycle(), cfg=vec_cfg, log=True)
    assert math.isfinite(ev.metrics["total_reward"]) and 0.0 <= ev.metrics["final_soc"] <= 1.0


def test_vectorised_transfer_records_what_an_sb3_transfer_records(
    sb3_cfg: WorkbenchConfig, vec_cfg: WorkbenchConfig
) -> None:
    experts = {}
    for name, cfg in (("sb3", sb3_cfg), ("vec", vec_cfg)):
        experts[name] = agents.train(cfg, [creep_cycle()], seed=2, steps=256).run_id
    sb3 = agents.transfer(sb3_cfg, experts["sb3"], urban_cycle(), episodes=2, seed=1)
    vec = agents.transfer(vec_cfg, experts["vec"], urban_cycle(), episodes=2, seed=1)
    client = _client(vec_cfg)
    assert vec.status == "FINISHED" and len(vec.episode_rewards) == 2
    run = client.get_run(vec.run_id)
    assert run.data.tags["workbench.expert_run_id"] == experts["vec"]
    assert run.data.params["from_run_id"] == experts["vec"] and run.data.params["init"] == "expert"
    assert set(run.data.params) == set(client.get_run(sb3.run_id).data.params)
    assert set(run.data.tags) - set(client.get_run(sb3.run_id).data.tags) == {TRAINER, GROUP_SIZE}
    assert _metric_names(client, vec.run_id) <= _metric_names(client, sb3.run_id)
    assert _artifacts(client, vec.run_id) == _artifacts(client, sb3.run_id)
    # the vectorised student evaluates like the SB3 one: the same metrics, logged to its run
    evals = {
        name: agents.evaluate(r.run_id, urban_cycle(), cfg=vec_cfg, log=True)
        for name, r in (("sb3", sb3), ("vec", vec))
    }
    assert set(evals["vec"].metrics) == set(evals["sb3"].metrics)
    assert evals["vec"].trajectory.columns == evals["sb3"].trajectory.columns
    assert evals["vec"].trajectory.height == urban_cycle().duration_s
    assert (
        math.isfinite(evals["vec"].metrics["total_reward"])
        and 0.0 <= evals["vec"].metrics["final_soc"] <= 1.0
    )
    logged = client.get_run(vec.run_id).data.metrics
    for name, value in evals["vec"].metrics.items():
        if math.isfinite(value):
            assert logged[f"eval/{urban_cycle().cycle_id}/{name}"] == pytest.approx(value, rel=1e-12), name


def test_a_diverged_agent_fails_its_run_and_the_group_goes_on(vec_cfg: WorkbenchConfig) -> None:
    expert = agents.load_model(agents.train(vec_cfg, [creep_cycle()], seed=3, steps=256).run_id, vec_cfg)
    with torch.no_grad():
        expert.policy.action_net.weight[0, 0] = float("nan")
    runs = [
        agents.AgentRun((urban_cycle(),), 4, "student", "nan-student", expert=expert, init="expert"),
        agents.train_run([urban_cycle()], seed=5, role="scratch", run_name="healthy"),
        agents.train_run([creep_cycle()], seed=6, role="scratch", run_name="healthy-too"),
    ]
    bad, good, good_too = agents.train_many(vec_cfg, runs, episodes=2)
    client = _client(vec_cfg)
    assert bad.status == "FAILED" and bad.failure_reason is not None
    assert bad.failure_reason.startswith("diverged: ") and "NaN" in bad.failure_reason
    run = client.get_run(bad.run_id)
    assert run.info.status == "FAILED" and run.data.tags[FAILURE_REASON] == bad.failure_reason
    assert not client.list_artifacts(bad.run_id, "model")
    for res in (good, good_too):
        assert res.status == "FINISHED" and len(res.episode_rewards) == 2
        finished = client.get_run(res.run_id)
        assert finished.info.status == "FINISHED" and finished.data.tags[GROUP_SIZE] == "3"
        assert res.model_path.is_file()


def test_a_group_mixing_inits_is_refused(vec_cfg: WorkbenchConfig) -> None:
    model = agents.load_model(agents.train(vec_cfg, [creep_cycle()], seed=7, steps=128).run_id, vec_cfg)
    runs = [
        agents.AgentRun((urban_cycle(),), 1, "student", "a", expert=model, init="expert"),
        agents.AgentRun((urban_cycle(),), 2, "student", "b", expert=model, init="hidden"),
    ]
    with pytest.raises(ValueError, match=r"one init, got \['expert', 'hidden'\]"):
        agents.train_many(vec_cfg, runs, episodes=1)


def test_sigterm_ends_every_run_of_the_group_killed(vec_cfg: WorkbenchConfig, store: Path) -> None:
    """The signal comes inside the group's training: the child's trainer writes a file once its first
    iteration (a rollout and an update of every agent) is done, and the test waits for it."""
    agents.train(vec_cfg, [creep_cycle()], seed=0, steps=128)  # the store exists before the child
    learning = store / "learning"
    script = textwrap.dedent(
        f"""
        from pathlib import Path
        from test_agents_train import creep_cycle, tiny_config, urban_cycle
        from workbench import agents
        from workbench.agents.vectorised import VectorisedPPO
        iterate = VectorisedPPO.iterate
        def announce(self):
            iterate(self)
            Path({str(learning)!r}).touch()
        VectorisedPPO.iterate = announce
        cfg = tiny_config(Path({str(store)!r}), "ppo.trainer=vectorised")
        runs = [
            agents.train_run([creep_cycle()], seed=1, run_name="terminated-0"),
            agents.train_run([urban_cycle()], seed=2, run_name="terminated-1"),
        ]
        agents.train_many(cfg, runs, steps=10_000_000)
        """
    )
    client = _client(vec_cfg)
    experiment = client.get_experiment_by_name(vec_cfg.tracking.experiment)
    assert experiment is not None
    query = "attributes.run_name LIKE 'terminated-%'"
    child = subprocess.Popen([sys.executable, "-c", script], cwd=Path(__file__).parent)
    try:
        deadline = time.monotonic() + 300

        # both runs have their params (so no MLflow write is under way when the signal comes)
        def with_params() -> int:
            runs = client.search_runs([experiment.experiment_id], query)
            return sum("budget.steps" in r.data.params for r in runs)

        while with_params() < 2 or not learning.exists():
            assert child.poll() is None, "the training child exited early"
            assert time.monotonic() < deadline, "the training child did not reach its first update"
            time.sleep(0.2)
        child.send_signal(signal.SIGTERM)
        assert child.wait(timeout=120) == 143
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
    runs = client.search_runs([experiment.experiment_id], query)
    assert sorted(r.info.status for r in runs) == ["KILLED", "KILLED"]
    assert {r.data.tags[FAILURE_REASON] for r in runs} == {"terminated (143)"}
