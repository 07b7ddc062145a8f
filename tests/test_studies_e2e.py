"""Quick-profile studies end to end with the real PPO agents, on temp Optuna journals and SQLite stores.

The committed definitions are used with their quick profile shrunk further (tiny networks, a few
hundred expert steps, one student episode, one target) so the suite stays fast; nothing is mocked:
experts and students are trained by :mod:`workbench.agents` and evaluated on real pool cycles.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import mlflow
import pytest
from optuna.trial import TrialState
from test_studies_runner import _assert_grid_exactly_once

from workbench.figures.build import build_study
from workbench.figures.tracked import load_study
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies.baselines import BASELINE_METRICS
from workbench.studies.definition import Design, Profile, Profiles, StudyDefinition
from workbench.tags import REGISTRY_RUN_ID

pytestmark = [
    pytest.mark.slow,
    pytest.mark.realdata,  # the studies train on real pool cycles
]

TINY = (
    "ppo.net_arch=8,8",
    "ppo.n_steps=64",
    "ppo.batch_size=64",
    "ppo.n_epochs=2",
    "ppo.n_envs=2",
)


def _tiny(name: str, tmp_path: Path, **design: object) -> RunSpec:
    defn = load_definition(name)
    quick = Profile(seeds=1, expert_steps=256, student_episodes=1)
    defn = dataclasses.replace(
        defn,
        profiles=Profiles(quick=quick, paper=defn.profiles.paper),
        design=dataclasses.replace(defn.design, target=("TDC2",), **design),  # type: ignore[arg-type]
    )
    assert isinstance(defn.design, Design)
    return temp_spec(defn, tmp_path, "e2e", *TINY, results_dir=tmp_path / "results" / name)


def temp_spec(
    defn: StudyDefinition, tmp_path: Path, experiment: str, *overrides: str, results_dir: Path | None = None
) -> RunSpec:
    """The quick profile of ``defn`` on temporary stores under ``tmp_path``: an Optuna journal, an MLflow
    SQLite store (experiment ``experiment``) and the results, under ``overrides``."""
    return RunSpec(
        definition=defn,
        profile="quick",
        storage_url=str(tmp_path / "journal.log"),
        overrides=(
            *overrides,
            f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
            f"tracking.experiment={experiment}",
        ),
        results_dir=str(results_dir or tmp_path / "results"),
    )


def _experts(spec: RunSpec) -> list[str]:
    reg = ex.registry(st.open_storage(spec.storage_url))
    return [str(t.user_attrs[REGISTRY_RUN_ID]) for t in reg.get_trials(states=(TrialState.COMPLETE,))]


def test_quick_studies_end_to_end_share_experts(tmp_path: Path) -> None:
    spec = _tiny("source_count", tmp_path, n_source=(5, 20))
    report = run(spec, workers=2, progress=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    _assert_grid_exactly_once(spec)
    assert len(_experts(spec)) == 2  # 5 and 20 SDC
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,)):
        m = t.user_attrs[runner.METRICS]
        for key in ("total_reward", "fuel_l_per_100km", "soc_corrected_fuel_l_per_100km", "final_soc"):
            assert key in m and m[key] is not None, key
        assert "jumpstart_reward" in m and "expert_total_reward" in m
        student = client.get_run(t.user_attrs[runner.INFO]["student_run_id"])
        assert student.data.tags["mlflow.parentRunId"] == t.user_attrs[runner.RUN_ID]
        assert student.data.tags["workbench.study"] == "source_count"
        assert student.info.status == "FINISHED"
    summary = report.summary
    assert summary is not None
    assert set(summary.table["n_source"].to_list()) == {"5", "20"}
    assert all("undecidable" in v.text for v in summary.verdicts)  # one seed: no test is possible
    assert (tmp_path / "results" / "source_count" / "summary.parquet").exists()
    _assert_real_baselines(spec, report.parent_run_id, client)

    # target_inclusion reuses source_count's 20-SDC-including expert: only the excluding one is new
    incl = _tiny("target_inclusion", tmp_path)
    assert run(incl, workers=1, progress=False).complete
    assert len(_experts(spec)) == 3
    rows = runner.trials_table(runner.load_study(incl))
    reused = [r["info"]["expert_trained_here"] for r in rows if r["cell"]["levels"]["include_targets"]]
    assert reused == [False]
    # (transfer_vs_scratch, which needs no new expert, runs end to end in test_studies_e2e_kill.py)

    # the dashboards read both studies back from the same real store (their tag and artifact conventions)
    for name, levels in (
        ("source_count", ("5 SDC", "20 SDC")),
        ("target_inclusion", ("SDC include TDC", "SDC exclude TDC")),
    ):
        data = load_study(client, name, "quick")
        assert data.levels == levels
        assert len(data.targets) == 1 and data.label(data.targets[0]).startswith("TDC2 (")
        assert ("dp", data.targets[0]) in data.baselines  # the study's baseline run, found by its tags
        for r in data.runs:
            assert r.trajectory is not None and r.trajectory.height > 0
            assert r.episode_rewards.size >= 1 and "total_reward" in r.metrics
        pages = build_study(client, name, "quick", tmp_path / "dash", png=False)
        assert all(p.html_path.exists() for p in pages)


def _assert_real_baselines(spec: RunSpec, parent_id: str, client: mlflow.MlflowClient) -> None:
    """The quick study's summary JSON holds the four baselines on TDC2 (real DP, ECMS, A-ECMS, rule runs
    logged under the study's parent run) and the two claims against A-ECMS and the rule."""
    written = json.loads((Path(str(spec.results_dir)) / "claims.json").read_text())
    rows = {b["baseline"]: b for b in written["baselines"]}
    assert set(rows) == {"dp", "ecms", "aecms", "rule"} and {b["target"] for b in rows.values()} == {"TDC2"}
    for b in rows.values():
        assert all(math.isfinite(b[m]) for m in BASELINE_METRICS), b
        assert b["gap_to_dp_pct"] > -0.5  # at most the DP grid's error below the yardstick
        run_ = client.get_run(b["mlflow_run_id"])
        assert (
            run_.data.tags["mlflow.parentRunId"] == parent_id and run_.data.tags["workbench.baseline"] in rows
        )
    assert rows["dp"]["reward_gap_to_dp_pct"] == pytest.approx(0.0, abs=1e-9)  # the eq. (7) optimum itself
    assert rows["aecms"]["causal"] and not rows["ecms"]["causal"]
    claims = [
        c for c in written["claims"] if c["statement"].startswith("the learned EMS uses less fuel than")
    ]
    assert [c["statement"].split(" (")[0] for c in claims] == [
        "the learned EMS uses less fuel than A-ECMS",
        "the learned EMS uses less fuel than the rule-based EMS",
    ]
    best = min((c for c in written["conditions"] if c["metric"] == "gap_to_dp_pct"), key=lambda c: c["mean"])
    assert all(
        c["condition"] == f"n_source={best['n_source']}, include_targets=true, init=expert" for c in claims
    )
    assert all("undecidable (needs >= 2 seeds)" in c["text"] for c in claims)  # quick: one seed


def _students(spec: RunSpec) -> list[object]:
    reg = sr.registry(st.open_storage(spec.storage_url))
    return list(reg.get_trials())


def test_two_studies_sharing_a_cell_train_its_student_once(tmp_path: Path) -> None:
    """source_count's 20-SDC cell and transfer_vs_scratch's expert cell are one shared computation."""
    counts = _tiny("source_count", tmp_path, n_source=(20,))
    transfer = _tiny("transfer_vs_scratch", tmp_path, init=("expert",))
    assert run(counts, workers=1, progress=False).complete
    assert run(transfer, workers=1, progress=False).complete
    (a,) = runner.load_study(counts).get_trials(states=(TrialState.COMPLETE,))
    (b,) = runner.load_study(transfer).get_trials(states=(TrialState.COMPLETE,))
    assert a.user_attrs[st.SLOT] == b.user_attrs[st.SLOT]  # the same cell key in both studies
    assert a.user_attrs[runner.INFO]["student_trained_here"] is True
    assert b.user_attrs[runner.INFO]["student_trained_here"] is False
    assert b.user_attrs[runner.METRICS] == a.user_attrs[runner.METRICS] and b.value == a.value
    student_id = a.user_attrs[runner.INFO]["student_run_id"]
    assert b.user_attrs[runner.INFO]["student_run_id"] == student_id
    assert (
        "student_wait_s" in b.user_attrs[runner.TIMINGS] and "student_s" not in b.user_attrs[runner.TIMINGS]
    )
    assert [t.state for t in _students(counts)] == [TrialState.COMPLETE]
    assert len(_experts(counts)) == 1
    client = mlflow.MlflowClient(counts.config().tracking.mlflow_uri)
    students = [
        r
        for r in client.search_runs([e.experiment_id for e in client.search_experiments()])
        if r.data.tags.get("workbench.role") == "student"
    ]
    assert [r.info.run_id for r in students] == [student_id]  # trained once, in source_count
    for t in (a, b):
        trial_run = client.get_run(t.user_attrs[runner.RUN_ID])
        assert trial_run.data.tags["workbench.student_run_id"] == student_id
        assert trial_run.data.tags["workbench.config_file"] == "(defaults)"  # _tiny: no profile config
        assert trial_run.info.status == "FINISHED"
    # each study's figures find the shared student through its trial run's link
    data = load_study(client, "transfer_vs_scratch", "quick")
    assert [r.run_id for r in data.runs] == [student_id] and data.levels == ("PPO with TL",)
    assert data.runs[0].trajectory is not None and "total_reward" in data.runs[0].metrics


def test_a_failed_shared_student_fails_every_trial_that_needs_it(tmp_path: Path) -> None:
    """A diverged student (learning rate 1e6) is recorded once and fails both studies' trials."""
    specs = [
        dataclasses.replace(
            _tiny("transfer_vs_scratch", tmp_path, init=("scratch",)),
            study_name=name,
            overrides=(*_tiny("transfer_vs_scratch", tmp_path).overrides, "ppo.learning_rate=1e6"),
        )
        for name in ("first", "second")
    ]
    for spec in specs:
        report = run(spec, workers=1, progress=False)
        assert report.complete and report.progress.failed == 1
    reasons = []
    client = mlflow.MlflowClient(specs[0].config().tracking.mlflow_uri)
    for spec in specs:
        (t,) = runner.load_study(spec).get_trials()
        assert st.status_of(t) == "failed"
        reasons.append(t.user_attrs[st.REASON])
        run_ = client.get_run(t.user_attrs[runner.RUN_ID])
        assert run_.info.status == "FAILED" and run_.data.tags["failure_reason"] == reasons[-1]
    assert reasons[0] == reasons[1] and reasons[0].startswith("student ") and "diverged" in reasons[0]
    (claim,) = _students(specs[0])
    assert st.status_of(claim) == "failed"  # type: ignore[arg-type]
