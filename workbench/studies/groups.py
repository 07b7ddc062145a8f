"""A grid study's group phase: with ``ppo.trainer = "vectorised"``, experts and students train in groups.

Before it claims trials, every worker of a grid study whose config has ``ppo.trainer = "vectorised"``
runs :func:`run_groups`. It trains the shared work of the study's open cells (those that no done,
failed or running trial holds) with :func:`workbench.agents.train_many`, as many agents at once as the
group size allows, and leaves the results in the expert and student registries. The normal trial loop
then finds every expert and student cached.

1. Experts: the expert registry keys the open cells need (:func:`workbench.studies.trials.cell_work`,
   the keys ``transfer_trial`` uses) that no claim holds. The worker claims up to
   ``G = min(ppo.group_size, ceil(free keys / workers))`` of them, so that the workers split them, and
   trains them as one group (parent run: the study's MLflow parent run; the board passes ``workers =
   1`` while another study has work to start, :mod:`workbench.studies.board_schedule`). It repeats
   while keys are free; while other workers still train needed experts, it trains the students that
   are ready (step 2) instead of waiting, and waits only when none is (``wait=False``: it returns then,
   for a scheduler that has other studies' work, :mod:`workbench.studies.board_schedule`).
2. Students: the same for the student keys of the open cells whose expert is COMPLETE (or that train
   from scratch), one group per kind of init (``hidden`` apart from ``expert`` and ``scratch``). Each
   student is evaluated and its result stored as ``_student_cell`` stores it
   (:func:`~workbench.studies.trials.student_result`).

Invariants, the registries' own (:func:`workbench.studies.experts.get_or_run`):

* a key is claimed with ``st.create_running`` + ``st.within_budget(reg, tid, 1)``: one holder per key,
  whatever the workers do; stale claims are taken over, a failed key is not retried (unless
  ``--retry-failed`` moved the registry's ``retry_below``);
* every claim of a group heartbeats while the group trains;
* every claim ends COMPLETE with its run id (and result), FAIL ``failed`` with the reason (a diverged
  agent: every cell that needs it then fails with that reason), or FAIL ``interrupted`` (Ctrl-C,
  SIGTERM); a kill -9 leaves it RUNNING until it is stale, and the next run takes it over.

Timings: each registry trial computed in a group holds :data:`~workbench.tags.GROUP_TIMING`
``{"study", "phase", "agents", "train_s", "eval_s"}``, ``train_s`` its share of the group's
wall-clock (the group's seconds / its agents) and ``eval_s`` its zero-shot and final evaluations.
:func:`group_times` sums them per study (``make bench-studies`` adds them to ``expert_s``,
``student_s`` and ``eval_s``); the trials that then reuse the cached work record only their waits.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from workbench.agents import AgentRun, train_many, train_run, transfer_run
from workbench.config import ConfigError, WorkbenchConfig
from workbench.redact import mask_text
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies import trials
from workbench.studies.context import RunSpec, cell_tags, study_tags
from workbench.studies.definition import Cell, cells, study_pool
from workbench.studies.trials import CellWork
from workbench.tags import GROUP_TIMING, REGISTRY_RUN_ID, SLOT

POLL_S = 1.0  # how often a worker looks whether other workers' expert groups are done


def grouped(spec: RunSpec, cfg: WorkbenchConfig) -> bool:
    """Whether the workers of ``spec`` run a group phase: a grid study with the vectorised trainer."""
    return spec.definition.kind != "tune" and cfg.ppo.trainer == "vectorised"


def open_cells(spec: RunSpec, study: optuna.Study) -> list[Cell]:
    """The grid cells that no counting trial holds except a WAITING one (done, failed or running cells
    need nothing more)."""
    below = st.retry_below(study)
    busy = {
        str(t.user_attrs.get(SLOT))
        for t in study.get_trials(deepcopy=False)
        if st.counts(t, below) and t.state != TrialState.WAITING
    }
    return [cell for cell in cells(spec.definition, spec.budget) if cell.key not in busy]


def group_size(cap: int, open_keys: int, workers: int) -> int:
    """``min(cap, ceil(open_keys / workers))``: the workers split the open keys (free, or claimed by a
    worker still training them), each group at most ``cap``. Counting the claimed ones keeps the split
    even: with 5 keys and 2 workers the second worker takes the 2 left, not ceil(2 / 2) = 1."""
    return max(1, min(cap, math.ceil(open_keys / max(1, workers))))


@dataclasses.dataclass
class _Phase:
    """What both phases of one worker share."""

    spec: RunSpec
    cfg: WorkbenchConfig
    experts: optuna.Study
    students: optuna.Study
    parent_run_id: str
    workers: int
    base_tags: dict[str, str]

    def timing(self, phase: str, agents: int, train_s: float, eval_s: float = 0.0) -> dict[str, Any]:
        return {
            "study": self.spec.name,
            "phase": phase,
            "agents": agents,
            "train_s": train_s,
            "eval_s": eval_s,
        }


def run_groups(
    spec: RunSpec,
    study: optuna.Study,
    experts: optuna.Study,
    students: optuna.Study,
    parent_run_id: str,
    workers: int,
    wait: bool = True,
    works: dict[str, CellWork] | None = None,
) -> bool:
    """The group phase of one worker (see the module docstring); nothing unless :func:`grouped`.
    Returns whether it claimed any work; ``works`` caches the cells' work between calls.

    An error that ends a whole group is recorded on its claims (so the cells that need them fail with
    the reason) and printed; the worker goes on to its trials. Ctrl-C and SIGTERM are re-raised.
    """
    cfg = spec.config()
    if not grouped(spec, cfg):
        return False
    if cfg.ppo.group_size < 1:
        raise ConfigError(f"ppo.group_size: must be at least 1, got {cfg.ppo.group_size}")
    cache = {} if works is None else works
    todo = open_cells(spec, study)
    if any(cell.key not in cache for cell in todo):
        pool = study_pool(cfg)
        for cell in todo:
            cache.setdefault(cell.key, trials.cell_work(spec, cfg, cell, pool))
    open_works = [cache[cell.key] for cell in todo]
    phase = _Phase(spec, cfg, experts, students, parent_run_id, workers, study_tags(spec))
    ran = _expert_groups(phase, open_works, wait)
    while _student_round(phase, open_works):
        ran = True
    return ran


def _claim_some(
    reg: optuna.Study, describe: Mapping[str, dict[str, str]], size: int
) -> list[tuple[str, int]]:
    """Claim up to ``size`` of the free keys of ``describe`` (in order, skipping those another worker
    got first); ``describe[key]`` are the claim's attributes."""
    claimed: list[tuple[str, int]] = []
    for key, attrs in describe.items():
        if len(claimed) >= size:
            break
        tid = ex.claim(reg, key, attrs)
        if tid is not None:
            claimed.append((key, tid))
    return claimed


@contextlib.contextmanager
def _holding(storage: optuna.storages.BaseStorage, tids: Sequence[int]) -> Iterator[set[int]]:
    """Heartbeat claims ``tids`` while the block runs. The block removes each claim it ends from the
    yielded set; the claims still open when it raises end ``failed`` with the error (re-raised), or
    ``interrupted`` on Ctrl-C or SIGTERM, as :func:`~workbench.studies.experts.get_or_run` ends its own."""
    pending = set(tids)
    try:
        with st.heartbeat(storage, list(tids)):
            yield pending
    except Exception as exc:
        reason = mask_text(f"{type(exc).__name__}: {exc}")
        for tid in pending:
            st.finish(storage, tid, TrialState.FAIL, "failed", reason)
        raise
    except BaseException as exc:
        for tid in pending:
            st.finish(storage, tid, TrialState.FAIL, "interrupted", f"{type(exc).__name__}: {exc}")
        raise


def _end(
    reg: optuna.Study,
    pending: set[int],
    tid: int,
    timing: dict[str, Any],
    run_id: str | None,
    result: dict[str, Any] | None = None,
    failure: str | None = None,
) -> None:
    """End claim ``tid``: COMPLETE with ``run_id`` (and ``result``), or ``failed`` with ``failure``."""
    reg._storage.set_trial_user_attr(tid, GROUP_TIMING, timing)
    if failure is None and run_id is not None:
        ex.complete(reg, tid, run_id, result)
    else:
        st.finish(reg._storage, tid, TrialState.FAIL, "failed", failure or "no run")
    pending.discard(tid)


# --- experts ----------------------------------------------------------------------------------------


def _expert_groups(phase: _Phase, works: Sequence[CellWork], wait: bool = True) -> bool:
    """Train the free experts ``works`` need in groups; while other workers train the rest, the ready
    students (``wait``) or return (not ``wait``). Returns whether it claimed any work."""
    needed: dict[str, CellWork] = {}
    for w in works:
        if w.expert_key is not None:
            needed.setdefault(w.expert_key, w)
    ran = False
    while needed:
        held = ex.holders(phase.experts)
        free = [k for k in needed if k not in held]
        if not free:
            if not wait or not any(held[k].state == TrialState.RUNNING for k in needed):
                return ran
            if _student_round(phase, works):  # no idle worker while another trains an expert
                ran = True
                continue
            time.sleep(POLL_S)  # nothing ready: the other workers' experts make students ready
            continue
        training = [k for k in needed if k in held and held[k].state == TrialState.RUNNING]
        size = group_size(phase.cfg.ppo.group_size, len(free) + len(training), phase.workers)
        claimed = _claim_some(phase.experts, {k: _describe_expert(needed[k]) for k in free}, size)
        if claimed:
            ran = True
            with contextlib.suppress(Exception):  # recorded on the claims; printed by _train_experts
                _train_experts(phase, [(needed[k], tid) for k, tid in claimed])
    return ran


def _describe_expert(w: CellWork) -> dict[str, str]:
    """The claim's attributes, as ``expert_run`` describes its claim."""
    assert w.split is not None
    return {"split_id": w.split.split_id, "seed": str(w.cell.seed)}


def _by_vehicle(
    claimed: Sequence[tuple[CellWork, int]], which: str
) -> list[tuple[WorkbenchConfig, list[tuple[CellWork, int]]]]:
    """``claimed`` split by the vehicle of their ``expert_cfg`` or ``student_cfg`` (``which``): one
    group trains on one vehicle (:func:`workbench.agents.train_many` takes one config)."""
    parts: dict[str, tuple[WorkbenchConfig, list[tuple[CellWork, int]]]] = {}
    for w, tid in claimed:
        cfg: WorkbenchConfig = getattr(w, which)
        parts.setdefault(cfg.env.vehicle, (cfg, []))[1].append((w, tid))
    return list(parts.values())


def _each_vehicle(
    claimed: Sequence[tuple[CellWork, int]],
    which: str,
    train: Callable[[WorkbenchConfig, Sequence[tuple[CellWork, int]]], None],
) -> None:
    """``train(cfg, part)`` for each vehicle's part of ``claimed``; a part that fails (its claims end
    ``failed``) does not stop the others; the first error is raised at the end."""
    error: Exception | None = None
    for cfg, part in _by_vehicle(claimed, which):
        try:
            train(cfg, part)
        except Exception as exc:
            error = error or exc
    if error is not None:
        raise error


def _train_experts(phase: _Phase, claimed: Sequence[tuple[CellWork, int]]) -> None:
    _each_vehicle(claimed, "expert_cfg", lambda cfg, part: _train_expert_group(phase, cfg, part))


def _train_expert_group(phase: _Phase, cfg: WorkbenchConfig, claimed: Sequence[tuple[CellWork, int]]) -> None:
    reg, prof = phase.experts, phase.spec.budget
    storage = reg._storage
    with _holding(storage, [tid for _, tid in claimed]) as pending:
        try:
            runs: list[AgentRun] = []
            for w, tid in claimed:
                assert w.split is not None and w.expert_key is not None  # needed only for such cells
                number = storage.get_trial(tid).number
                tags = trials.expert_tags(phase.base_tags, w.expert_key, w.split, w.cell.seed, number)
                run = train_run(
                    list(w.split.source_ids),
                    seed=w.cell.seed,
                    split=w.split,
                    role="expert",
                    tags=tags,
                    parent_run_id=phase.parent_run_id,
                )
                runs.append(run)
            t0 = time.perf_counter()
            results = train_many(cfg, runs, steps=prof.expert_steps, episodes=prof.expert_episodes)
            wall_s = time.perf_counter() - t0
        except Exception:
            traceback.print_exc()
            raise
        timing = phase.timing("expert", len(runs), wall_s / len(runs))
        for (_w, tid), res in zip(claimed, results, strict=True):
            failure = None
            if res.status != "FINISHED":  # as expert_run's train_it words it
                failure = f"expert {res.run_id} failed: {res.failure_reason}"
            _end(reg, pending, tid, timing, res.run_id, failure=failure)


# --- students ---------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Student:
    work: CellWork
    tid: int
    run: AgentRun
    zero_shot: dict[str, float]
    info: dict[str, Any]
    eval_s: float


def _ready_students(phase: _Phase, works: Sequence[CellWork]) -> list[CellWork]:
    """The open cells' students whose key is free and whose expert is COMPLETE (or none is needed)."""
    experts, students = ex.holders(phase.experts), ex.holders(phase.students)
    ready: dict[str, CellWork] = {}
    for w in works:
        if w.student_key in students or w.student_key in ready:
            continue
        if w.expert_key is not None:
            holder = experts.get(w.expert_key)
            if holder is None or holder.state != TrialState.COMPLETE:
                continue
        ready[w.student_key] = w
    return list(ready.values())


def _student_round(phase: _Phase, works: Sequence[CellWork]) -> bool:
    """Claim and train one group of ready students; False when none is ready and free."""
    ready = _ready_students(phase, works)
    if not ready:
        return False
    hidden = [w for w in ready if w.agent_init == "hidden"]
    kind = [w for w in ready if w.agent_init != "hidden"] or hidden  # one init per group (train_many)
    by_key = {w.student_key: w for w in kind}
    held = ex.holders(phase.students)
    training = {
        w.student_key for w in works if (t := held.get(w.student_key)) and t.state == TrialState.RUNNING
    }
    size = group_size(phase.cfg.ppo.group_size, len(kind) + len(training), phase.workers)
    study = phase.spec.definition.name
    describe = {k: {"cell": w.cell.key, "study": study} for k, w in by_key.items()}  # as transfer_trial
    claimed = _claim_some(phase.students, describe, size)
    if claimed:
        with contextlib.suppress(Exception):  # recorded on the claims; printed by _train_students
            _train_students(phase, [(by_key[k], tid) for k, tid in claimed])
    return bool(claimed)


def _expert_run_id(experts: dict[str, FrozenTrial], w: CellWork) -> str | None:
    if w.expert_key is None:
        return None
    return str(experts[w.expert_key].user_attrs[REGISTRY_RUN_ID])


def _prepare_student(phase: _Phase, experts: dict[str, FrozenTrial], w: CellWork, tid: int) -> _Student:
    """Zero-shot rollout of the cell's expert on its target and the student's :class:`AgentRun`, both on
    the cell's target vehicle (``w.student_cfg``)."""
    cfg = w.student_cfg
    t0 = time.perf_counter()
    from_run = _expert_run_id(experts, w)
    zero: dict[str, float] = {}
    info: dict[str, Any] = {}
    if from_run is not None:
        assert w.split is not None
        zero = trials.zero_shot_metrics(cfg, from_run, w.target)
        info = {"expert_run_id": from_run, "expert_key": w.expert_key, "split_id": w.split.split_id}
    eval_s = time.perf_counter() - t0
    number = phase.students._storage.get_trial(tid).number
    tags = trials.student_tags({**phase.base_tags, **cell_tags(phase.spec, w.cell)}, w.student_key, number)
    run = transfer_run(
        cfg,
        from_run,
        w.target,
        seed=w.cell.seed,
        init=w.agent_init,  # type: ignore[arg-type]  # expert | hidden | scratch
        tags=tags,
        parent_run_id=phase.parent_run_id,
        other_vehicle=cfg.env.vehicle != w.expert_cfg.env.vehicle,
    )
    return _Student(w, tid, run, zero, info, eval_s)


def _train_students(phase: _Phase, claimed: Sequence[tuple[CellWork, int]]) -> None:
    _each_vehicle(claimed, "student_cfg", lambda cfg, part: _train_student_group(phase, cfg, part))


def _train_student_group(
    phase: _Phase, cfg: WorkbenchConfig, claimed: Sequence[tuple[CellWork, int]]
) -> None:
    reg, prof = phase.students, phase.spec.budget
    storage = reg._storage
    with _holding(storage, [tid for _, tid in claimed]) as pending:
        experts = ex.holders(phase.experts)
        prepared: list[_Student] = []
        for w, tid in claimed:
            try:
                prepared.append(_prepare_student(phase, experts, w, tid))
            except Exception as exc:  # this cell's student fails with the reason; the group goes on
                traceback.print_exc()
                reason = mask_text(f"{type(exc).__name__}: {exc}")
                _end(reg, pending, tid, phase.timing("student", 0, 0.0), None, failure=reason)
        if not prepared:
            return
        try:
            t0 = time.perf_counter()
            results = train_many(cfg, [s.run for s in prepared], episodes=prof.student_episodes)
            wall_s = time.perf_counter() - t0
        except Exception:
            traceback.print_exc()
            raise
        share = wall_s / len(prepared)
        for s, res in zip(prepared, results, strict=True):
            t0 = time.perf_counter()
            try:
                run_id, result = trials.student_result(cfg, res, s.work.target, s.zero_shot, s.info)
            except sr.StudentFailedError as exc:
                timing = phase.timing("student", len(prepared), share, s.eval_s)
                _end(reg, pending, s.tid, timing, None, failure=str(exc))
                continue
            except Exception as exc:
                traceback.print_exc()
                timing = phase.timing("student", len(prepared), share, s.eval_s)
                _end(reg, pending, s.tid, timing, None, failure=mask_text(f"{type(exc).__name__}: {exc}"))
                continue
            eval_s = s.eval_s + time.perf_counter() - t0
            _end(reg, pending, s.tid, phase.timing("student", len(prepared), share, eval_s), run_id, result)


# --- reading ----------------------------------------------------------------------------------------


def group_times(storage: optuna.storages.BaseStorage, study_name: str) -> dict[str, float]:
    """Worker seconds that study ``study_name``'s group phases spent: ``expert_s``, ``student_s`` (each
    group's wall-clock) and ``eval_s`` (the students' zero-shot and final evaluations)."""
    totals = {"expert_s": 0.0, "student_s": 0.0, "eval_s": 0.0}
    for reg in (ex.registry(storage), sr.registry(storage)):
        for t in reg.get_trials(deepcopy=False):
            timing = t.user_attrs.get(GROUP_TIMING)
            if not isinstance(timing, dict) or timing.get("study") != study_name:
                continue
            totals[f"{timing['phase']}_s"] += float(timing.get("train_s", 0.0))
            totals["eval_s"] += float(timing.get("eval_s", 0.0))
    return totals
