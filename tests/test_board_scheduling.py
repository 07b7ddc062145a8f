"""No idle worker while runnable work exists: one worker's expert is slow, the other runs the ready cells.

A real study (tiny PPO agents, real registries, journal and SQLite MLflow store) of two seeds and two
targets, so two experts and four cells in claim order (TDC1, s0), (TDC1, s1), (TDC2, s0), (TDC2, s1).
The seed-0 expert waits on a barrier file (``tests/board_slow_expert.py``) that the test creates only
once both seed-1 students are done: a worker that waited for the seed-0 expert instead of taking the
ready (TDC2, s1) cell would never get there, and the test's deadline (which only bounds that hang)
fails it; with one expert per trial (SB3) the watcher also sees the broken state itself, the
(TDC2, s0) cell claimed while (TDC2, s1) waits, and fails at once. Run with both trainers: SB3 and
the group phase (vectorised).
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import mlflow
import pytest
from optuna.trial import TrialState
from test_studies_e2e import _tiny, pytestmark  # noqa: F401  (same skips and markers)
from test_studies_grouping import _grouped
from test_studies_runner import _assert_grid_exactly_once

from workbench.studies import RunSpec, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies.board_schedule import _Study, board_worker, has_work_to_start, pool_order
from workbench.studies.definition import Profile, Profiles, cells
from workbench.studies.readiness import Readiness
from workbench.tags import GROUP_SIZE, ROLE, SLOT, STUDY

DEADLINE_S = 900.0  # only bounds a hang: the watcher releases the barrier on a state, not a time


def _student_done(ready: Readiness, seed: int) -> int:
    """How many students of ``seed``'s cells the student registry holds done."""
    spec = ready.spec
    keys = {ready.work(c).student_key for c in cells(spec.definition, spec.budget) if c.seed == seed}
    holders = ex.holders(ready.students)
    return sum(1 for k in keys if (h := holders.get(k)) is not None and h.state == TrialState.COMPLETE)


@pytest.mark.parametrize("trainer", ["sb3", "vectorised"])
def test_the_other_worker_runs_the_ready_students_while_an_expert_is_slow(
    tmp_path: Path, trainer: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = _tiny("target_inclusion", tmp_path, include_targets=(False,))
    defn = spec.definition
    defn = dataclasses.replace(
        defn,
        design=dataclasses.replace(defn.design, target=("TDC1", "TDC2")),
        profiles=dataclasses.replace(defn.profiles, quick=dataclasses.replace(spec.budget, seeds=2)),
    )
    spec = dataclasses.replace(
        spec,
        definition=defn,
        trial_fn="board_slow_expert:run_trial",
        overrides=(*spec.overrides, f"ppo.trainer={trainer}", "ppo.group_size=4"),
    )
    assert [(c.params["target"], c.seed) for c in cells(spec.definition, spec.budget)] == [
        ("TDC1", 0),
        ("TDC1", 1),
        ("TDC2", 0),
        ("TDC2", 1),
    ]
    barrier = tmp_path / "barrier"
    monkeypatch.setenv("WORKBENCH_TEST_BARRIER", str(barrier))
    runner.prepare(spec)
    outcome: dict[str, object] = {}

    def release() -> None:
        study = runner.load_study(spec)
        storage = st.open_storage(spec.storage_url)
        ready = Readiness(spec, ex.registry(storage), sr.registry(storage))
        deadline = time.time() + DEADLINE_S
        while time.time() < deadline:
            if (tmp_path / "slow-expert-started").exists() and _student_done(ready, 1) == 2:
                outcome["seed1_before_expert0"] = True
                break
            state = {t.user_attrs[SLOT]: t.state for t in study.get_trials(deepcopy=False)}
            if state.get(_key("TDC2", 0)) == TrialState.RUNNING and state.get(_key("TDC2", 1)) == (
                TrialState.WAITING
            ):  # a worker waits for the slow expert while a ready cell waits for a worker
                outcome["blocked"] = True
                break
            time.sleep(0.2)
        barrier.touch()

    def _key(target: str, seed: int) -> str:
        return next(
            c.key
            for c in cells(spec.definition, spec.budget)
            if c.params["target"] == target and c.seed == seed
        )

    watcher = threading.Thread(target=release, daemon=True)
    watcher.start()
    report = run(spec, workers=2, progress=False)
    watcher.join()
    assert not outcome.get("blocked"), "a worker waited for the slow expert while a ready cell waited"
    assert outcome.get("seed1_before_expert0"), (
        "no worker ran the ready seed-1 students while expert 0 waited"
    )
    assert report.complete
    _assert_grid_exactly_once(spec)
    storage = st.open_storage(spec.storage_url)
    done = [t for t in ex.registry(storage).get_trials() if st.status_of(t) == "done"]
    assert len(done) == 2 and len({t.user_attrs[SLOT] for t in done}) == 2  # each expert trained once


def _second_study(tmp_path: Path) -> RunSpec:
    """target_inclusion on TDC2 without the target, 2 seeds, the vectorised trainer, in the stores of
    ``_grouped(tmp_path)`` (its own learning rate: no expert shared with that study)."""
    spec = _tiny("target_inclusion", tmp_path, include_targets=(False,))
    quick = Profile(seeds=2, expert_steps=256, student_episodes=1)
    defn = dataclasses.replace(spec.definition, profiles=Profiles(quick=quick, paper=quick))
    extra = ("ppo.trainer=vectorised", "ppo.learning_rate=0.0005")
    return dataclasses.replace(spec, definition=defn, overrides=(*spec.overrides, *extra))


def _group_sizes(spec: RunSpec, role: str) -> list[int]:
    """The group size of each ``role`` run of ``spec``'s study definition (its tags)."""
    cfg = spec.config()
    client = mlflow.MlflowClient(cfg.tracking.mlflow_uri)
    exp = client.get_experiment_by_name(cfg.tracking.experiment)
    assert exp is not None
    where = f"tags.`{STUDY}` = '{spec.definition.name}'"
    runs = client.search_runs([exp.experiment_id], where, max_results=1000)
    return [int(r.data.tags[GROUP_SIZE]) for r in runs if r.data.tags.get(ROLE) == role]


def test_a_study_s_groups_are_whole_while_another_study_has_work_and_split_when_it_is_the_last(
    tmp_path: Path,
) -> None:
    """One worker told of two (``board_worker(..., workers=2)`` in this process, so the order is
    certain): the first study's 4 experts and then its 4 students train as one group each while the
    second study has experts to start; the second study, the last with work, splits its 2 experts and
    2 students into groups of ceil(2 / 2) = 1, as a study alone on two workers does."""
    first, second = _grouped(tmp_path), _second_study(tmp_path)
    for spec in (first, second):
        runner.prepare(spec)
    assert board_worker([first, second], [], workers=2) > 0
    for spec in (first, second):  # every cell once (the studies' own runs end when the board finishes)
        done = [t.user_attrs[SLOT] for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,))]
        assert sorted(done) == sorted(c.key for c in cells(spec.definition, spec.budget))
    assert _group_sizes(first, "expert") == [4] * 4 and _group_sizes(first, "student") == [4] * 4
    assert _group_sizes(second, "expert") == [1, 1] and _group_sizes(second, "student") == [1, 1]


def test_the_pool_takes_off_policy_groups_first_then_grouped_studies_then_the_rest(tmp_path: Path) -> None:
    """Board order PPO (vectorised), SB3 PPO, SAC (vectorised): the pool visits SAC, PPO, SB3 PPO; and a
    study has work to start until its experts are claimed, then not while they train."""
    ppo = _grouped(tmp_path)
    second = _second_study(tmp_path)
    sb3 = dataclasses.replace(second, overrides=(*second.overrides, "ppo.trainer=sb3"))
    sac_defn = dataclasses.replace(ppo.definition, name="source_count_sac")
    sac = dataclasses.replace(ppo, definition=sac_defn, overrides=(*ppo.overrides, "agent.algo=sac"))
    storage = st.open_storage(ppo.storage_url)
    studies = []
    for spec in (ppo, sb3, sac):
        runner.prepare(spec)
        studies.append(_Study.open(spec, storage))
    assert [s.spec.name for s in pool_order(studies)] == [sac.name, ppo.name, sb3.name]
    s = studies[0]
    assert has_work_to_start(s)
    assert s.ready is not None
    for cell in cells(ppo.definition, ppo.budget):
        key = s.ready.work(cell).expert_key
        if key is not None and key not in ex.holders(s.experts):
            assert ex.claim(s.experts, key, {"test": "held"}) is not None
    assert not has_work_to_start(s)  # every expert held RUNNING: its students are not ready
