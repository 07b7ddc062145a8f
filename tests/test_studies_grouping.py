"""Grid studies with ``ppo.trainer = "vectorised"``: experts and students trained in groups by the workers.

Real agents on real pool cycles (the shrunk quick profile of ``test_studies_e2e``), temp Optuna journals
and SQLite MLflow stores. Every cell runs exactly once, experts and students train in groups and each
registry key is held once; a kill -9 during the grouped expert training resumes with every cell once;
an expert with a NaN weight fails its own cell's student, not the other students of the group.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from collections import Counter
from pathlib import Path

import mlflow
import optuna
import pytest
import torch
from optuna.trial import TrialState
from test_studies_e2e import _tiny, pytestmark  # noqa: F401  (same skips and markers)
from test_studies_runner import _assert_grid_exactly_once

from workbench import agents
from workbench.config import ConfigError
from workbench.studies import RunSpec, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies.definition import Profile, Profiles, cells
from workbench.studies.groups import group_size, group_times, run_groups
from workbench.studies.trials import cell_work
from workbench.tags import GROUP_SIZE, ROLE, STUDENT_KEY, TRAINER


def _grouped(tmp_path: Path, seeds: int = 2, expert_steps: int = 256, **design: object) -> RunSpec:
    """source_count on TDC2 with 5 and 20 SDC, ``seeds`` seeds, the vectorised trainer."""
    spec = _tiny("source_count", tmp_path, n_source=(5, 20), **design)
    quick = Profile(seeds=seeds, expert_steps=expert_steps, student_episodes=1)
    defn = dataclasses.replace(spec.definition, profiles=Profiles(quick=quick, paper=quick))
    return dataclasses.replace(spec, definition=defn, overrides=(*spec.overrides, "ppo.trainer=vectorised"))


def _client(spec: RunSpec) -> mlflow.MlflowClient:
    return mlflow.MlflowClient(spec.config().tracking.mlflow_uri)


def _runs(spec: RunSpec) -> list[mlflow.entities.Run]:
    client = _client(spec)
    return client.search_runs([e.experiment_id for e in client.search_experiments()], max_results=5000)


def _registry_claims(spec: RunSpec, reg: optuna.Study | None = None) -> Counter[tuple[str, str]]:
    storage = st.open_storage(spec.storage_url)
    trials = (reg or ex.registry(storage)).get_trials()
    return Counter((str(t.user_attrs[st.SLOT]), st.status_of(t)) for t in trials)


def _each_key_done_once(claims: Counter[tuple[str, str]], n_keys: int) -> None:
    done = Counter(slot for (slot, status), n in claims.items() if status == "done" for _ in range(n))
    assert len(done) == n_keys and set(done.values()) == {1}, claims
    assert not [c for c in claims if c[1] in ("running", "waiting")], claims


def test_a_grouped_study_runs_every_cell_once_with_experts_and_students_in_groups(tmp_path: Path) -> None:
    spec = _grouped(tmp_path)
    report = run(spec, workers=2, progress=False, summarize=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    _assert_grid_exactly_once(spec)
    storage = st.open_storage(spec.storage_url)
    _each_key_done_once(_registry_claims(spec), 4)  # 5 and 20 SDC x 2 seeds
    _each_key_done_once(_registry_claims(spec, sr.registry(storage)), 4)  # one target: a student per cell
    runs = _runs(spec)
    for role in ("expert", "student"):
        agent_runs = [r for r in runs if r.data.tags.get(ROLE) == role]
        assert len(agent_runs) == 4 and all(r.info.status == "FINISHED" for r in agent_runs), role
        assert {r.data.tags[TRAINER] for r in agent_runs} == {"vectorised"}
        sizes = [int(r.data.tags[GROUP_SIZE]) for r in agent_runs]
        assert max(sizes) > 1, (role, sizes)  # two workers split four: 2 + 2 (2 + 1 + 1 if one ends first)
        parents = {r.data.tags["mlflow.parentRunId"] for r in agent_runs}
        assert parents == {report.parent_run_id}  # trained before any trial: under the study's run
    for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,)):
        info, metrics = t.user_attrs[runner.INFO], t.user_attrs[runner.METRICS]
        assert info["student_trained_here"] is False  # the trials found them cached
        assert metrics["expert_total_reward"] is not None and metrics["total_reward"] is not None
        assert metrics["student_train_wall_s"] is not None and "jumpstart_reward" in metrics
    times = group_times(storage, spec.name)
    assert times["expert_s"] > 0 and times["student_s"] > 0 and times["eval_s"] > 0

    n_runs, n_claims = len(runs), sum(_registry_claims(spec).values())
    again = run(spec, workers=1, progress=False, summarize=False)
    assert again.complete
    assert len(_runs(spec)) == n_runs and sum(_registry_claims(spec).values()) == n_claims
    _assert_grid_exactly_once(spec)


_KILLED = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from workbench.studies import runner
import test_studies_grouping as t
if __name__ == "__main__":
    runner.run(t._grouped(Path({tmp!r}), seeds=1, expert_steps={steps}), workers=1, progress=False,
               summarize=False)
"""


def test_kill_9_during_grouped_expert_training_resumes_every_cell_once(tmp_path: Path) -> None:
    steps = 40_000  # long enough to be killed while training, under load too
    spec = _grouped(tmp_path, seeds=1, expert_steps=steps)
    runner.prepare(spec)  # creates the stores first, so the child never races their creation
    code = textwrap.dedent(_KILLED).format(tests=str(Path(__file__).parent), tmp=str(tmp_path), steps=steps)
    proc = subprocess.Popen([sys.executable, "-c", code], env=dict(os.environ))
    try:
        deadline = time.time() + 600
        while True:  # both expert runs of the group opened and recorded their params: inside train_many
            assert proc.poll() is None and time.time() < deadline, "the study did not start its group"
            training = [
                r
                for r in _runs(spec)
                if r.data.tags.get(ROLE) == "expert"
                and r.info.status == "RUNNING"
                and "budget.steps" in r.data.params
            ]
            if len(training) == 2:
                break
            time.sleep(0.2)
        claims = _registry_claims(spec)
        assert sorted(status for _slot, status in claims) == ["running", "running"], claims
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert [r for r in _runs(spec) if r.info.status == "RUNNING"]  # left by the kill
    report = run(spec, workers=1, progress=False, summarize=False)
    assert report.complete and report.progress.failed == 0
    _assert_grid_exactly_once(spec)
    claims = _registry_claims(spec)
    _each_key_done_once(claims, 2)
    assert sum(n for (_slot, status), n in claims.items() if status == "interrupted") == 2
    runs = _runs(spec)
    assert not [r for r in runs if r.info.status == "RUNNING"]
    experts = Counter(r.info.status for r in runs if r.data.tags.get(ROLE) == "expert")
    assert experts == Counter({"FINISHED": 2, "KILLED": 2}), experts


def _nan_expert(spec: RunSpec, like_run_id: str) -> str:
    """A real MLflow expert run whose model.zip holds a NaN critic weight (a copy of ``like_run_id``'s):
    its deterministic actions, and so its zero-shot evaluation, are intact; a student it initialises
    diverges at its first value estimate."""
    cfg = spec.config()
    model = agents.load_model(like_run_id, cfg)
    with torch.no_grad():
        model.policy.value_net.weight[0, 0] = float("nan")
    client = _client(spec)
    like = client.get_run(like_run_id)
    run_id = client.create_run(
        like.info.experiment_id, run_name="nan-expert", tags={ROLE: "expert"}
    ).info.run_id
    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "model.zip")
        (Path(tmp) / "model.json").write_text(json.dumps(agents.load_spec(like_run_id, cfg)))
        client.log_artifact(run_id, str(Path(tmp) / "model.zip"), "model")
        client.log_artifact(run_id, str(Path(tmp) / "model.json"), "model")
    client.set_terminated(run_id, "FINISHED")
    return run_id


def test_a_nan_expert_fails_its_cells_student_and_not_the_others_of_the_group(tmp_path: Path) -> None:
    spec = _grouped(tmp_path, seeds=1)
    runner.prepare(spec)
    cfg = spec.config()
    bad_cell, good_cell = cells(spec.definition, spec.budget)
    bad = cell_work(spec, cfg, bad_cell)
    assert bad.split is not None and bad.expert_key is not None
    healthy = agents.train(cfg, list(bad.split.source_ids), seed=0, steps=256, split=bad.split)
    nan_run = _nan_expert(spec, healthy.run_id)
    reg = ex.registry(st.open_storage(spec.storage_url))
    tid = ex.claim(reg, bad.expert_key, {"split_id": bad.split.split_id, "seed": "0"})
    assert tid is not None
    ex.complete(reg, tid, nan_run)  # the registry now serves the NaN expert for the bad cell

    report = run(spec, workers=1, progress=False, summarize=False)
    assert report.complete and report.progress.failed == 1
    by_cell = {t.user_attrs[st.SLOT]: t for t in runner.load_study(spec).get_trials()}
    failed, done = by_cell[bad_cell.key], by_cell[good_cell.key]
    assert st.status_of(failed) == "failed" and st.status_of(done) == "done"
    reason = str(failed.user_attrs[st.REASON])
    assert reason.startswith("student ") and "diverged" in reason and "nan" in reason.lower(), reason
    students = {str(r.data.tags[STUDENT_KEY]): r for r in _runs(spec) if r.data.tags.get(ROLE) == "student"}
    bad_student = students[bad.student_key]
    good_student = students[cell_work(spec, cfg, good_cell).student_key]
    assert bad_student.info.status == "FAILED" and bad_student.data.tags["failure_reason"] in reason
    assert good_student.info.status == "FINISHED"
    assert bad_student.data.tags[GROUP_SIZE] == good_student.data.tags[GROUP_SIZE] == "2"  # one group
    claims = _registry_claims(spec, sr.registry(st.open_storage(spec.storage_url)))
    assert sorted(status for _slot, status in claims) == ["done", "failed"]


def test_the_group_size_decides_no_result_and_splits_the_free_keys(tmp_path: Path) -> None:
    spec = _grouped(tmp_path, seeds=1)
    other = dataclasses.replace(spec, overrides=(*spec.overrides, "ppo.group_size=3"))
    assert other.config().ppo.group_size == 3 and spec.config().ppo.group_size == 16
    assert other.config_hash() == spec.config_hash()  # the study resumes with another group size
    for cell in cells(spec.definition, spec.budget):  # and reuses every cached expert and student
        mine, theirs = cell_work(spec, spec.config(), cell), cell_work(other, other.config(), cell)
        assert (mine.expert_key, mine.student_key) == (theirs.expert_key, theirs.student_key)
    assert [group_size(16, free, 2) for free in (1, 2, 3, 20, 40)] == [1, 1, 2, 10, 16]
    # open keys count the ones another worker is training: 5 experts on 2 workers are split 3 + 2
    assert group_size(16, 5, 2) == 3 and min(group_size(16, 2 + 3, 2), 2) == 2
    assert group_size(3, 20, 1) == 3
    bad = dataclasses.replace(spec, overrides=(*spec.overrides, "ppo.group_size=0"))
    study, parent = runner.prepare(bad)
    storage = st.open_storage(bad.storage_url)
    with pytest.raises(ConfigError, match=r"ppo\.group_size: must be at least 1, got 0"):
        run_groups(bad, study, ex.registry(storage), sr.registry(storage), parent, 1)
