"""The clone_transfer study: the DP clone's students zero-shot, fine-tuned by RL, and scratch PPO.

The quick profile of the committed definition end to end on temporary stores (an Optuna journal, an
MLflow SQLite store), with the real DP clone and PPO shrunk as in tests/test_studies_e2e.py (tiny
networks, a 2-epoch median clone without DAgger from one initial SOC, two student episodes, one target):
the zero-shot student trains no RL step, the fine-tuned one does, both start from one expert run, and the
scratch run has none. The grid and key checks read the committed definition as it is.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import mlflow
import pytest
from optuna.trial import TrialState
from test_studies_e2e import temp_spec

from workbench.config import ConfigError
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies.definition import (
    STUDY_NAMES,
    cells,
    definition_hash,
    expert_group,
    parse_definition,
)
from workbench.studies.trials import cell_work
from workbench.tags import EXPERT_RUN_ID, REGISTRY_RUN_ID

TINY = ("ppo.net_arch=8,8", "ppo.n_steps=64", "ppo.batch_size=64", "ppo.n_epochs=2", "ppo.n_envs=2")
# The clone shrunk: 2 epochs, no DAgger (its DP queries are the slow part), one initial SOC.
SMALL_CLONE = ("clone.epochs=2", "clone.dagger_rounds=0", "clone.initial_socs=0.65")
INITS = ("clone-fine-tune", "clone-zero-shot", "ppo-scratch")


def _spec(tmp_path: Path, episodes: int = 2) -> RunSpec:
    defn = load_definition("clone_transfer")
    quick = dataclasses.replace(defn.profiles.quick, expert_steps=256, student_episodes=episodes)
    defn = dataclasses.replace(
        defn,
        profiles=dataclasses.replace(defn.profiles, quick=quick),
        design=dataclasses.replace(defn.design, target=("TDC2",)),
    )
    return temp_spec(defn, tmp_path, "clone-transfer", *TINY, *SMALL_CLONE)


def test_committed_study_is_listed_and_its_levels_share_one_expert_per_seed() -> None:
    assert "clone_transfer" in STUDY_NAMES
    defn = load_definition("clone_transfer")
    assert defn.design.init == INITS and defn.design.include_targets == (False,)
    for profile in ("quick", "paper"):
        overrides = defn.profile(profile).overrides
        assert "agent.algo=dp-clone" in overrides and "clone.dagger_rounds=4" in overrides
    spec = RunSpec(defn, "quick")
    cfg = spec.config()
    grid = cells(defn, spec.budget)
    assert len(grid) == len(INITS) * len(defn.design.target)
    works = {(c.params["init"], c.params["target"]): cell_work(spec, cfg, c) for c in grid}
    for target in defn.design.target:
        tuned, zero = works["clone-fine-tune", target], works["clone-zero-shot", target]
        scratch = works["ppo-scratch", target]
        assert tuned.expert_key is not None and tuned.expert_key == zero.expert_key
        assert expert_group(tuned.cell) == expert_group(zero.cell) != expert_group(scratch.cell)
        assert scratch.expert_key is None and scratch.split is None
        assert len({tuned.student_key, zero.student_key, scratch.student_key}) == 3
        assert tuned.student_cfg.clone.fine_tune == "ppo" and zero.student_cfg.clone.fine_tune == "none"
        assert scratch.student_cfg.agent.algo == "ppo" and scratch.student_cfg.clone.dagger_rounds == 0
        assert (tuned.agent_init, zero.agent_init, scratch.agent_init) == ("expert", "expert", "scratch")
        assert scratch.student_cfg.env == tuned.student_cfg.env  # the same MDP (the power action map)
    # a base config that fine-tunes (or guides) keys the same expert: an expert reads neither option
    tuned_spec = RunSpec(defn, "quick", overrides=("clone.fine_tune=ppo", "guided.critic_warmup_updates=2"))
    tuned_cfg = tuned_spec.config()
    warmup = {"clone-fine-tune": 2, "clone-zero-shot": 0, "ppo-scratch": 0}  # GuidedPPO: fine-tune only
    for c in grid:
        w = cell_work(tuned_spec, tuned_cfg, c)
        assert w.expert_key == works[c.params["init"], c.params["target"]].expert_key
        assert w.student_cfg.guided.critic_warmup_updates == warmup[c.params["init"]]


def test_clone_levels_need_a_dp_clone_config_and_the_other_studies_keep_their_hashes() -> None:
    defn = load_definition("clone_transfer")
    plain = dataclasses.replace(
        defn,
        profiles=dataclasses.replace(
            defn.profiles, quick=dataclasses.replace(defn.profiles.quick, overrides=())
        ),
    )
    spec = RunSpec(plain, "quick")
    with pytest.raises(ConfigError, match=r"init level 'clone-fine-tune' needs .*agent\.algo = 'dp-clone'"):
        cell_work(spec, spec.config(), cells(plain, spec.budget)[0])
    # The init levels are new values of design.init only: a definition without them hashes as it did
    # (this inline definition's hash, computed before the levels existed), and its cells keep their keys.
    paper_like = {
        "name": "x",
        "design": {"init": ["expert", "scratch"], "target": ["TDC1"]},
        "profiles": {p: {"seeds": 2, "expert_steps": 64, "student_episodes": 1} for p in ("quick", "paper")},
    }
    old = parse_definition(paper_like, "t")
    assert definition_hash(old, "quick") == "b04fe37c2eab"
    assert [c.key for c in cells(old, old.profile("quick"))][:2] == [
        "n_source=20,include_targets=true,init=expert,target=TDC1,seed=0",
        "n_source=20,include_targets=true,init=scratch,target=TDC1,seed=0",
    ]
    bad = {
        "name": "x",
        "design": {"init": ["clone-fine-tune", "clone-zero-shot", "fine-tune"]},
        "profiles": {"quick": {"expert_steps": 1}, "paper": {"expert_steps": 1}},
    }
    with pytest.raises(ConfigError, match="init"):
        parse_definition(bad, "t")


@pytest.mark.slow
@pytest.mark.realdata  # the pool's cycles
def test_quick_study_end_to_end_zero_shot_fine_tune_and_scratch(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    reg = ex.registry(st.open_storage(spec.storage_url))
    experts = [str(t.user_attrs[REGISTRY_RUN_ID]) for t in reg.get_trials(states=(TrialState.COMPLETE,))]
    assert len(experts) == 1  # one clone for both clone levels
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    expert = client.get_run(experts[0])
    assert expert.data.params["cfg.agent.algo"] == "dp-clone" and expert.data.metrics["timesteps"] == 0
    by_init: dict[str, dict[str, object]] = {}
    for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,)):
        info = t.user_attrs[runner.INFO]
        student = client.get_run(info["student_run_id"])
        assert student.info.status == "FINISHED"
        by_init[t.params["init"]] = {"run": student, "metrics": t.user_attrs[runner.METRICS], "info": info}
    assert set(by_init) == set(INITS)
    zero, tuned, scratch = (by_init[i]["run"] for i in ("clone-zero-shot", "clone-fine-tune", "ppo-scratch"))
    assert isinstance(zero, mlflow.entities.Run) and isinstance(tuned, mlflow.entities.Run)
    assert isinstance(scratch, mlflow.entities.Run)
    # RL steps: none for the zero-shot student, its episode budget for the fine-tuned one and scratch
    assert zero.data.metrics["timesteps"] == 0 and zero.data.metrics["episodes"] == 0
    assert tuned.data.metrics["timesteps"] > 0 and tuned.data.metrics["episodes"] >= 2
    assert scratch.data.metrics["timesteps"] > 0 and scratch.data.params["cfg.agent.algo"] == "ppo"
    assert tuned.data.params["cfg.clone.fine_tune"] == "ppo"
    # both clone students start from the one expert run; scratch from none
    assert zero.data.tags[EXPERT_RUN_ID] == tuned.data.tags[EXPERT_RUN_ID] == experts[0]
    assert EXPERT_RUN_ID not in scratch.data.tags and scratch.data.tags["workbench.role"] == "scratch"
    zm, tm, sm = (by_init[i]["metrics"] for i in ("clone-zero-shot", "clone-fine-tune", "ppo-scratch"))
    assert isinstance(zm, dict) and isinstance(tm, dict) and isinstance(sm, dict)
    # the zero-shot student is its expert: its evaluation is the expert's zero-shot rollout (same process)
    assert zm["total_reward"] == pytest.approx(zm["expert_total_reward"], rel=1e-9)
    assert zm["jumpstart_reward"] is None and zm["normalized_auc"] is None  # no learning curve
    for m in (tm, sm):
        assert m["jumpstart_reward"] is not None and math.isfinite(m["normalized_auc"])
    for m in (zm, tm, sm):
        assert m["gap_to_dp_pct"] is not None and m["gap_to_dp_pct"] > -0.5  # DP grid's error at most
    written = json.loads((tmp_path / "results" / "claims.json").read_text())
    statements = [c["statement"] for c in written["claims"]]
    defn = spec.definition
    assert all(any(s.startswith(c.statement) for s in statements) for c in defn.claims)
