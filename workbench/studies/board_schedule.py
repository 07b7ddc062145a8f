"""The board's workers: every strategy's study and its held-out evaluations share one pool of processes.

:func:`run_board` starts ``workers`` processes (one per core, ``torch.set_num_threads(1)``; 1: this
process) over the prepared studies of every strategy; each runs :func:`board_worker`, which repeats:

1. in pool order, a study's work that waits for no other worker: its group phase without waiting
   (:func:`workbench.studies.groups.run_groups`, ``wait=False``) or a cell ranked runnable by
   :mod:`workbench.studies.readiness`;
2. else the held-out evaluation of a finished expert (:func:`evaluate_expert`);
3. else, while cells wait for work other workers hold, it polls; with nothing left it returns.

So a worker moves on to the next strategy's experts instead of waiting at the end of a study, and the
zero-shot held-out rollouts of the trained experts run in the workers whenever no study has work a
worker can start.

Pool order is board order with the longest pieces first: the off-policy learners' groups, then the
other grouped studies, then the studies of one trial per cell (the clone rows' short trials fill the
tail). A group phase splits its study's free experts and students among the workers
(:func:`workbench.studies.groups.group_size`) only when no other study has work to start: a group's
wall-clock grows little with its agents (one batched step for all), so while another study has work the
worker takes up to ``ppo.group_size`` of them and the other workers take the other study's work.

A held-out evaluation is claimed in the registry study ``workbench-evaluations`` (key: the expert's
run and the cycles; the claim protocol of :mod:`workbench.studies.storage`), so it runs once however
many workers look; the claim records its seconds (:data:`~workbench.tags.EVAL_SECONDS`). The rollouts
are logged on the expert's run (:func:`workbench.studies.board_held_out.evaluate_held_out` skips what
is logged).
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import os
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import optuna
from optuna.trial import TrialState

from workbench.progress import ProgressLog, on_terminal, show_progress
from workbench.redact import mask_text
from workbench.studies import experts as ex
from workbench.studies import mlruns
from workbench.studies import runner as study_runner
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies.board_held_out import expert_evaluated
from workbench.studies.context import RunSpec
from workbench.studies.definition import cells
from workbench.studies.readiness import READY, TRAIN_EXPERT, Readiness, knows_work
from workbench.studies.records import load_study, progress_of
from workbench.tags import EVAL_SECONDS, PARENT_ATTR, REGISTRY_RUN_ID

EVAL_REGISTRY = "workbench-evaluations"
POLL_S = 1.0


def eval_registry(storage: optuna.storages.BaseStorage) -> optuna.Study:
    """The held-out evaluation registry (created on first use)."""
    return ex.registry_study(storage, EVAL_REGISTRY)


def eval_key(expert_run_id: str, cycles: Sequence[str]) -> str:
    """The registry key of expert ``expert_run_id``'s rollouts on ``cycles``."""
    digest = hashlib.sha256(",".join(sorted(cycles)).encode()).hexdigest()[:12]
    return f"{expert_run_id}:{digest}"


@dataclasses.dataclass
class _Study:
    """One strategy's study as a worker sees it."""

    spec: RunSpec
    study: optuna.Study
    experts: optuna.Study
    students: optuna.Study
    parent: str
    client: Any
    exp_id: str
    ready: Readiness | None
    grouped: bool
    works: dict[str, Any] = dataclasses.field(default_factory=dict)  # group phase cache

    @classmethod
    def open(cls, spec: RunSpec, storage: optuna.storages.BaseStorage) -> _Study:
        cfg = spec.config()
        client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
        study = load_study(spec, storage)
        experts, students = ex.registry(storage), sr.registry(storage)
        spec.load_trial_fn()  # imported at the start: a trial module's set-up runs before any work
        ready = Readiness(spec, experts, students) if knows_work(spec) else None
        parent = str(study.user_attrs[PARENT_ATTR])
        grouped = spec.definition.kind != "tune" and cfg.ppo.trainer == "vectorised"
        return cls(spec, study, experts, students, parent, client, exp_id, ready, grouped)

    def waiting(self) -> bool:
        return bool(self.study.get_trials(deepcopy=False, states=(TrialState.WAITING,)))


def _threads_one() -> None:
    """One thread per worker process: torch reads OMP_NUM_THREADS when the agents first import it."""
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    optuna.logging.set_verbosity(optuna.logging.WARNING)


def pool_order(studies: Sequence[_Study]) -> list[_Study]:
    """``studies`` in pool order (module doc): the off-policy learners' grouped studies, the other grouped
    studies, the rest, each in board order."""

    def weight(s: _Study) -> int:
        if not s.grouped:
            return 2
        return 0 if s.spec.config().agent.algo in ("sac", "td3") else 1

    return sorted(studies, key=weight)


def has_work_to_start(s: _Study) -> bool:
    """Whether a waiting cell of ``s`` has long work no worker holds: its expert free, or its expert
    finished and its student free (a cell that only reads a finished student does not count)."""
    waiting = s.study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    if s.ready is None:
        return bool(waiting)
    rank = s.ready.ranker(blocked=False)
    return any(rank(t) in (TRAIN_EXPERT, READY) for t in waiting)


@dataclasses.dataclass
class _Starts:
    """Which studies have work to start (:func:`has_work_to_start`), read once per pass of a worker."""

    studies: Sequence[_Study]
    known: dict[int, bool] = dataclasses.field(default_factory=dict)  # by id() of the study

    def elsewhere(self, s: _Study) -> bool:
        """Whether a study other than ``s`` has work to start."""
        return any(self._starts(t) for t in self.studies if t is not s)

    def _starts(self, t: _Study) -> bool:
        if id(t) not in self.known:
            self.known[id(t)] = has_work_to_start(t)
        return self.known[id(t)]


def _runnable_trial(s: _Study, workers: int, elsewhere: Callable[[_Study], bool]) -> bool:
    """Run one piece of ``s``'s work that waits for no other worker; False when there is none.
    ``elsewhere(s)``: whether another study has work to start (then ``s``'s groups are not split)."""
    if s.grouped:
        from workbench.studies.groups import run_groups  # the agents stack, as the workers load it

        split = 1 if workers > 1 and elsewhere(s) else workers
        if run_groups(s.spec, s.study, s.experts, s.students, s.parent, split, wait=False, works=s.works):
            return True
    tid = study_runner._claim(s.spec, s.study, s.ready, blocked=False)
    if tid is None:
        return False
    study_runner._run_one(s.spec, s.study, s.experts, s.students, tid, s.parent, s.client, s.exp_id)
    return True


def evaluate_expert(spec: RunSpec, reg: optuna.Study, run_id: str, cycles: Sequence[str]) -> bool:
    """Claim and run the held-out rollouts of expert ``run_id`` on ``cycles`` (those not logged on it);
    False when another worker holds the claim or it is finished."""
    key = eval_key(run_id, cycles)
    if key in ex.holders(reg):
        return False
    tid = ex.claim(reg, key, {"expert_run_id": run_id, "study": spec.name})
    if tid is None:
        return False
    storage = reg._storage
    t0 = time.perf_counter()
    try:
        with st.heartbeat(storage, [tid]):
            from workbench.agents import evaluate_cycles  # the agents stack, as the workers load it

            cfg = spec.config()
            client, _ = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
            run = client.get_run(run_id)
            missing = [c for c in cycles if not expert_evaluated(run, c)]
            if missing:
                evaluate_cycles(run_id, missing, cfg=cfg, log=True)
    except Exception as exc:  # the row lacks this seed; the leaderboard's own pass tries it again
        traceback.print_exc()
        st.finish(storage, tid, TrialState.FAIL, "failed", mask_text(f"{type(exc).__name__}: {exc}"))
        return True
    except BaseException as exc:
        st.finish(storage, tid, TrialState.FAIL, "interrupted", f"{type(exc).__name__}: {exc}")
        raise
    storage.set_trial_user_attr(tid, EVAL_SECONDS, time.perf_counter() - t0)
    ex.complete(reg, tid, run_id)
    return True


def _held_out_work(studies: Sequence[_Study], reg: optuna.Study, held_out: Sequence[str]) -> bool:
    """Run one held-out evaluation of a finished expert; False when none is free."""
    if not held_out:
        return False
    for s in studies:
        if s.ready is None:
            continue
        for run_id in s.ready.expert_runs(cells(s.spec.definition, s.spec.budget)):
            if evaluate_expert(s.spec, reg, run_id, held_out):
                return True
    return False


def _held_out_pending(studies: Sequence[_Study], held_out: Sequence[str]) -> bool:
    """Whether another worker trains an expert the board needs (its held-out evaluation is to come)."""
    if not held_out:
        return False
    holders: dict[str, Any] | None = None
    for s in studies:
        if s.ready is None:
            continue
        holders = holders or ex.holders(s.experts)
        for cell in cells(s.spec.definition, s.spec.budget):
            key = s.ready.work(cell).expert_key
            h = holders.get(key) if key is not None else None
            if h is not None and h.state == TrialState.RUNNING:
                return True
    return False


def board_worker(specs: Sequence[RunSpec], held_out: Sequence[str], workers: int = 1) -> int:
    """One worker of the board (module doc): runs work until none is left; returns how many pieces."""
    _threads_one()
    storage = st.open_storage(specs[0].storage_url)
    studies = pool_order([_Study.open(spec, storage) for spec in specs])
    reg = eval_registry(storage)
    ran = 0
    while True:
        starts = _Starts(studies)
        if any(_runnable_trial(s, workers, starts.elsewhere) for s in studies) or _held_out_work(
            studies, reg, held_out
        ):
            ran += 1
            continue
        if not any(s.waiting() for s in studies) and not _held_out_pending(studies, held_out):
            return ran
        time.sleep(POLL_S)  # every open cell waits for an expert or student another worker holds


def board_counts(
    specs: Sequence[RunSpec], held_out: Sequence[str]
) -> Callable[[], dict[str, tuple[int, int]]]:
    """The board's progress counts, read from the stores at each call: the experts and students the
    cells need, the evaluated cells and, with held-out cycles, the experts evaluated on them."""
    storage = st.open_storage(specs[0].storage_url)
    studies = [load_study(spec, storage) for spec in specs]
    experts, students, evals = ex.registry(storage), sr.registry(storage), eval_registry(storage)
    works = [study_runner.shared_work(spec) for spec in specs]
    expert_keys = frozenset().union(*(w[0] for w in works if w is not None))
    student_keys = frozenset().union(*(w[1] for w in works if w is not None))

    def counts() -> dict[str, tuple[int, int]]:
        done = total = 0
        for spec, study in zip(specs, studies, strict=True):
            p = progress_of(study, spec)
            done, total = done + p.done, total + p.total
        out = {
            "experts": (study_runner.finished_keys(experts, expert_keys), len(expert_keys)),
            "students": (study_runner.finished_keys(students, student_keys), len(student_keys)),
            "evaluations": (done, total),
        }
        if held_out:
            trained = ex.holders(experts)
            runs = [
                str(h.user_attrs[REGISTRY_RUN_ID])
                for k in expert_keys
                if (h := trained.get(k)) is not None and h.state == TrialState.COMPLETE
            ]
            keys = frozenset(eval_key(run_id, held_out) for run_id in runs)
            out["held-out"] = (study_runner.finished_keys(evals, keys), len(expert_keys))
        return out

    return counts


@contextlib.contextmanager
def _progress(specs: Sequence[RunSpec], held_out: Sequence[str], enabled: bool) -> Iterator[None]:
    """A bar on a terminal, plain lines on stderr otherwise (:mod:`workbench.progress`)."""
    if not enabled:
        yield
        return
    counts = board_counts(specs, held_out)
    first = counts()
    if on_terminal():
        total = sum(t for _, t in first.values())
        with show_progress(
            "leaderboard", total, enabled=True, completed=sum(d for d, _ in first.values())
        ) as bar:

            def poll() -> None:
                now = counts()
                bar.update(
                    sum(d for d, _ in now.values()), ", ".join(f"{k} {d}/{t}" for k, (d, t) in now.items())
                )

            with st.every(1.0, poll, "workbench-board-progress"):
                yield
        return
    log = ProgressLog("leaderboard", first)
    try:
        with st.every(min(5.0, max(1.0, log.interval_s)), lambda: log.update(counts()), "board-log"):
            yield
    finally:
        final = None
        with contextlib.suppress(Exception):
            final = counts()
        log.close(final)


def run_board(
    specs: Sequence[RunSpec], held_out: Sequence[str], workers: int = 1, progress: bool = True
) -> list[str]:
    """Run every prepared study's work and the held-out evaluations with ``workers`` processes (module
    doc); returns crash notes; Ctrl-C and SIGTERM raise :class:`KeyboardInterrupt` after the workers
    stopped."""
    with _progress(specs, held_out, progress):
        if workers <= 1:
            board_worker(specs, held_out, 1)
            return []
        return study_runner.spawn_workers(
            board_worker, (list(specs), list(held_out), workers), workers, "board-worker"
        )
