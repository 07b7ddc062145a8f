"""``agent.algo = "dp-clone"``: the DP behaviour clone as a learner of its own, and the move of its options
from ``ppo.bc_*`` to ``[clone]``.

The DP solves go to a temporary cache (``WORKBENCH_DP_CACHE``), the runs to temporary MLflow stores and
Optuna journals; the study runs through the real runner, registries and evaluation on pool cycles.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mlflow
import numpy as np
import optuna
import pytest
import torch
from mlflow.tracking import MlflowClient
from optuna.trial import TrialState
from stable_baselines3 import PPO
from test_agents_train import creep_cycle, tiny_config, urban_cycle

from workbench import agents
from workbench.config import ConfigError, WorkbenchConfig, load_config
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies.definition import Design, Profile, Profiles
from workbench.studies.migration import flat_hash
from workbench.studies.storage import open_storage
from workbench.tags import CFG_HASH, DEF_HASH, METRICS

# a small fit: 2 epochs of the one demonstration from SOC_ref (one DP solve per cycle)
FAST = ("agent.algo=dp-clone", "clone.epochs=2", "clone.initial_socs=0.65")


pytestmark = pytest.mark.usefixtures("dp_cache")


def _client(cfg: WorkbenchConfig) -> MlflowClient:
    return MlflowClient(cfg.tracking.mlflow_uri)


def _rl_metrics(metrics: dict[str, float]) -> list[str]:
    """The metrics only an RL step or episode logs (SB3's per-update ``train/*``, ``rollout/*``,
    ``time/*`` and the per-episode ``episode/*``)."""
    return [k for k in metrics if k.startswith(("train/", "rollout/", "time/", "episode/"))]


def test_a_clone_expert_trains_no_rl_and_its_zero_shot_student_acts_as_it(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *FAST)
    expert = agents.train(cfg, [creep_cycle(), urban_cycle()], seed=0, steps=100_000)
    assert expert.status == "FINISHED"
    run = _client(cfg).get_run(expert.run_id)
    assert run.data.metrics["timesteps"] == 0 and run.data.metrics["episodes"] == 0
    assert run.data.metrics["bc/samples"] == 240 and not _rl_metrics(run.data.metrics)
    assert run.data.params["cfg.agent.algo"] == "dp-clone" and run.data.params["pretrain"] == "dp-bc"
    assert run.data.params["budget.steps"] == "100000"  # the budget asked for, of which none was used
    spec = agents.load_spec(expert.run_id, cfg)
    assert spec["algorithm"] == "PPO" and spec["agent"]["algo"] == "dp-clone"
    assert spec["num_timesteps"] == 0 and spec["clone"]["initial_socs"] == [0.65]
    assert isinstance(agents.load_model(expert.run_id, cfg), PPO)  # an SB3 PPO zip, loaded as any PPO's

    target = urban_cycle("target")
    student = agents.transfer(cfg, expert.run_id, target, episodes=5, seed=3)
    assert student.status == "FINISHED" and student.episode_rewards == []
    srun = _client(cfg).get_run(student.run_id)
    assert srun.data.metrics["timesteps"] == 0 and srun.data.metrics["episodes"] == 0
    assert not _rl_metrics(srun.data.metrics) and not any(k.startswith("bc/") for k in srun.data.metrics)
    assert srun.data.tags["workbench.role"] == "student" and srun.data.params["pretrain"] == "none"
    mine = PPO.load(student.model_path, device="cpu").policy.state_dict()
    for name, tensor in PPO.load(expert.model_path, device="cpu").policy.state_dict().items():
        assert torch.equal(mine[name], tensor), name  # the expert's weights, copied
    # zero-shot: the student's deterministic rollout on its target is the expert's (same process, same
    # weights: equal to float rounding, here exactly)
    a = agents.evaluate(expert.run_id, target, cfg=cfg, log=False).trajectory
    b = agents.evaluate(student.run_id, target, cfg=cfg, log=False).trajectory
    np.testing.assert_allclose(
        b["engine_torque_requested_nm"].to_numpy(), a["engine_torque_requested_nm"].to_numpy(), atol=0.0
    )


def test_fine_tuning_scratch_and_hidden_students_of_the_clone(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, *FAST)
    expert = agents.train(cfg, [creep_cycle()], seed=0)  # no budget: the clone needs none
    # clone.fine_tune = "ppo": PPO from the clone's weights for the student's episodes
    tuned = tiny_config(tmp_path, *FAST, "clone.fine_tune=ppo")
    student = agents.transfer(tuned, expert.run_id, urban_cycle(), episodes=2, seed=1)
    metrics = _client(cfg).get_run(student.run_id).data.metrics
    assert student.status == "FINISHED" and len(student.episode_rewards) == 2 and metrics["timesteps"] > 0
    assert any(k.startswith("train/") for k in metrics)
    # from scratch the learner is the clone of the target's own DP
    scratch = agents.transfer(cfg, None, urban_cycle(), episodes=2, seed=1, init="scratch")
    metrics = _client(cfg).get_run(scratch.run_id).data.metrics
    assert metrics["timesteps"] == 0 and metrics["bc/samples"] == 120
    with pytest.raises(ValueError, match=r"init 'hidden' .* random output layers.*clone\.fine_tune = 'ppo'"):
        agents.transfer(cfg, expert.run_id, urban_cycle(), episodes=2, seed=1, init="hidden")
    # a fine-tuning option nothing reads splits no key: refused
    with pytest.raises(
        ConfigError, match=r"clone\.fine_tune = 'ppo' applies only to agent\.algo = 'dp-clone'"
    ):
        agents.train(tiny_config(tmp_path, "clone.fine_tune=ppo"), [creep_cycle()], seed=0, steps=64)


def test_an_old_ppo_bc_key_is_an_error_naming_its_new_name(tmp_path: Path) -> None:
    with pytest.raises(
        ConfigError, match=r"override 'ppo\.bc_epochs=2': ppo\.bc_epochs is now clone\.epochs"
    ):
        load_config(None, ["ppo.bc_epochs=2"])
    path = tmp_path / "old.toml"
    path.write_text('[ppo]\npretrain = "dp-bc"\nbc_action_loss = "l1"\n')
    with pytest.raises(ConfigError, match=rf"{path}: ppo\.bc_action_loss is now clone\.action_loss"):
        load_config(path)
    cfg = load_config(None, ["ppo.pretrain=dp-bc", "clone.action_loss=l1"])
    assert cfg.clone.action_loss == "l1" and not hasattr(cfg.ppo, "bc_action_loss")


def test_a_model_json_with_the_old_keys_is_read_with_them_under_clone(tmp_path: Path) -> None:
    """A dp-bc expert saved before ``[clone]`` (its ``model.json`` has ``ppo.bc_*``) still loads, trains
    students and evaluates: the loader moves the keys."""
    cfg = tiny_config(tmp_path, "ppo.pretrain=dp-bc", "clone.epochs=2", "clone.initial_socs=0.65")
    expert = agents.train(cfg, [creep_cycle()], seed=0, steps=64)
    spec_path = expert.model_path.parent / "model.json"  # the file store's artifact, in place
    spec = json.loads(spec_path.read_text())
    clone = spec.pop("clone")
    spec["ppo"].update({f"bc_{k}": v for k, v in clone.items() if k != "fine_tune"})
    spec_path.write_text(json.dumps(spec))
    loaded = agents.load_spec(expert.run_id, cfg)
    assert loaded["clone"]["epochs"] == 2 and not any(k.startswith("bc_") for k in loaded["ppo"])
    assert agents.run_config(expert.run_id, cfg).ppo == cfg.ppo
    student = agents.transfer(cfg, expert.run_id, urban_cycle(), episodes=1, seed=1)
    assert student.status == "FINISHED"


def _clone_study(tmp_path: Path, *overrides: str) -> RunSpec:
    """transfer_vs_scratch's expert cells, shrunk: 5 source cycles, one seed, TDC2, the fast clone."""
    defn = load_definition("transfer_vs_scratch")
    quick = Profile(seeds=1, expert_steps=900_000, student_episodes=100, config=defn.profiles.quick.config)
    defn = dataclasses.replace(
        defn,
        profiles=Profiles(quick=quick, paper=defn.profiles.paper),
        design=Design(n_source=(5,), include_targets=(False,), init=("expert",), target=("TDC2",)),
        claims=(),
    )
    return RunSpec(
        definition=defn,
        profile="quick",
        storage_url=str(tmp_path / "journal.log"),
        overrides=(
            "ppo.net_arch=8,8",
            "ppo.n_envs=2",
            *FAST,
            *overrides,
            f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
            "tracking.experiment=clone-study",
        ),
        results_dir=str(tmp_path / "results"),
    )


@pytest.mark.slow
@pytest.mark.realdata
def test_a_clone_strategy_runs_zero_rl_steps(tmp_path: Path) -> None:
    """Through the study runner (registries, trial runs, evaluation) as any learner: its expert and its
    student each log 0 timesteps and 0 episodes, whatever the profile's 900k steps and 100 episodes."""
    spec = _clone_study(tmp_path)
    report = run(spec, workers=1, progress=False, summarize=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    (exp,) = [e for e in client.search_experiments() if e.name == "clone-study"]
    runs = client.search_runs([exp.experiment_id], max_results=100)
    by_role = {r.data.tags.get("workbench.role"): r for r in runs}
    assert {"expert", "student", "trial", "study"} <= set(by_role)
    for role in ("expert", "student"):
        r = by_role[role]
        assert r.info.status == "FINISHED", role
        assert r.data.metrics["timesteps"] == 0 and r.data.metrics["episodes"] == 0, role
        assert not _rl_metrics(r.data.metrics), (role, _rl_metrics(r.data.metrics))
        assert r.data.params["cfg.agent.algo"] == "dp-clone"
    assert by_role["student"].data.params["budget.episodes"] == "100"
    assert by_role["expert"].data.tags["workbench.expert_key"]  # the registry's key, as for any expert
    (trial,) = runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,))
    metrics = trial.user_attrs[METRICS]
    assert metrics["gap_to_dp_pct"] is not None and metrics["jumpstart_reward"] is None  # no curve
    # zero-shot: the student's evaluation is its expert's rollout on the target
    assert metrics["total_reward"] == pytest.approx(metrics["expert_total_reward"], rel=1e-9)


@pytest.mark.slow
@pytest.mark.realdata
def test_a_study_stored_under_the_old_names_is_refused_naming_what_moved(tmp_path: Path) -> None:
    """A clone-only study stored as PPO at learning rate 0 with ``ppo.bc_*`` options (its config hash made
    of those names, written here by hand) is refused with the rename and how to go on; a study under
    another configuration gets the plain mismatch."""
    spec = _clone_study(tmp_path, "clone.action_loss=l1")
    identity = spec.identity()
    old = {k: v for k, v in identity.items() if not k.startswith(("agent.", "clone."))}
    old.update({"ppo.pretrain": "dp-bc", "ppo.learning_rate": 0.0, "ppo.bc_epochs": 2})
    old.update({"ppo.bc_initial_socs": [0.65], "ppo.bc_action_loss": "l1"})
    storage = open_storage(spec.storage_url)
    for name, cfg_hash in ((spec.name, flat_hash(old)), ("other", "0123456789ab")):
        study = optuna.create_study(storage=storage, study_name=name)
        study.set_user_attr(DEF_HASH, spec.definition_hash())
        study.set_user_attr(CFG_HASH, cfg_hash)
    with pytest.raises(
        ConfigError, match=r"stored as PPO at learning rate 0 .*agent\.algo = 'dp-clone'.*--study-name NEW"
    ):
        runner.prepare(spec)
    with pytest.raises(ConfigError, match=r"created with another configuration"):
        runner.prepare(dataclasses.replace(spec, study_name="other"))


def test_the_clone_is_identified_by_its_learner_and_its_options_off_their_default() -> None:
    from workbench.config import neutral_keys, result_sections

    plain = load_config(None, ["agent.algo=dp-clone"])
    assert set(result_sections(plain)) == {"ppo", "env", "agent"}  # [offpolicy] reads nothing here
    assert "offpolicy.tau" in neutral_keys(plain) and "agent.algo" not in neutral_keys(plain)
    l1 = load_config(None, ["agent.algo=dp-clone", "clone.action_loss=l1"])
    assert result_sections(l1)["clone"] == {"action_loss": "l1"}
    # PPO after the clone at the default options keeps the keys it had before [clone] existed
    assert set(result_sections(load_config(None, ["ppo.pretrain=dp-bc"]))) == {"ppo", "env"}
    with pytest.raises(ConfigError, match=r"ppo\.pretrain = 'dp-bc' .*agent\.algo = 'dp-clone' is the clone"):
        load_config(None, ["agent.algo=dp-clone", "ppo.pretrain=dp-bc"])
    with pytest.raises(
        ConfigError, match=r"ppo\.trainer = 'vectorised' trains PPO, TD3, SAC only.*'dp-clone'"
    ):
        load_config(None, ["agent.algo=dp-clone", "ppo.trainer=vectorised"])
