"""The study runner: prepare (create or resume) a study, run its trials in N worker processes, finish it.

* :func:`prepare` creates or loads the Optuna study, marks stale trials ``interrupted``, closes their
  MLflow runs, enqueues the grid cells that hold no trial (or the paper-defaults trial of a tune study)
  and opens the study's MLflow parent run. It is idempotent: running it again changes nothing.
* :func:`worker` claims trials (see :mod:`workbench.studies.storage`), runnable ones first, until none
  is left; one per process, ``torch.set_num_threads(1)``.
* :func:`run` = prepare, N spawned workers (or the calling process for N = 1) with a progress bar on a
  terminal (plain lines on stderr otherwise: experts, students and evaluations done, elapsed, ETA; see
  :class:`workbench.progress.ProgressLog`), then, when the study is complete, its baselines (once per
  target, :mod:`workbench.studies.baselines`) and the summary. Ctrl-C or kill -9 at any moment: the same
  command resumes.

A trial lost to an unreachable service (the storage or the tracking server past ``tracking.service_wait_s``,
:mod:`workbench.outage`) ends ``outage``: what can still be closed is closed (the trial if the storage is
there, its MLflow run if the server is), the worker stops with the service's one-line error, and the next
run of the same command runs the cell again and repairs what was left RUNNING.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import multiprocessing
import os
import signal
import sys
import time
import traceback
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import mlflow
import optuna
from optuna.trial import FrozenTrial, TrialState

from workbench import outage
from workbench.config import ConfigError, to_dict
from workbench.progress import ProgressLog, eta, on_terminal, show_progress
from workbench.redact import mask_output, mask_text, mask_uri
from workbench.studies import experts as ex
from workbench.studies import mlruns
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies.baselines import ensure_baselines
from workbench.studies.context import RunSpec, TrialContext, TrialOutcome, cell_tags, study_tags
from workbench.studies.definition import Cell, cells, study_pool
from workbench.studies.migration import legacy_config_hashes
from workbench.studies.readiness import Readiness, knows_work
from workbench.studies.records import (
    Progress,
    held_slots,
    load_study,
    progress_of,
    pruner_for,
    sampler_for,
    slot_total,
    trials_table,
)
from workbench.studies.results import Summary, summarize_study, write_results
from workbench.studies.tuning import check_defaults_in_space, search_params
from workbench.tags import (
    CELL,
    CFG_HASH,
    CLAIM,
    DEF_HASH,
    FAILURE_REASON,
    INFO,
    METRICS,
    OPTUNA_STUDY,
    PARENT_ATTR,
    PARENT_URI_ATTR,
    REASON,
    REFERENCE,
    RETRY_BELOW,
    ROLE,
    RUN_ID,
    SLOT,
    STORAGE,
    TIMINGS,
    TOTAL,
    TRIAL,
    TRIAL_STATUS,
)
from workbench.tracking import resolve_tracking_uri

__all__ = [  # the reading helpers of workbench.studies.records are part of the runner's API too
    "Progress",
    "RunReport",
    "close_stale_runs",
    "eta",
    "load_study",
    "missing_cells",
    "prepare",
    "progress_of",
    "run",
    "slot_total",
    "trials_table",
    "worker",
]


@dataclasses.dataclass(frozen=True)
class RunReport:
    """What :func:`run` did."""

    study: str
    parent_run_id: str
    complete: bool
    interrupted: bool
    progress: Progress
    wall_s: float
    summary: Summary | None = None  # when complete
    errors: tuple[str, ...] = ()  # workers that crashed (their traceback went to stderr)
    baselines_s: float = 0.0  # wall-clock of the per-target baselines at the study's end (0: cached/none)


def _create_or_load(spec: RunSpec, storage: optuna.storages.BaseStorage) -> tuple[optuna.Study, bool]:
    try:
        study = optuna.create_study(
            storage=storage,
            study_name=spec.name,
            direction="maximize",
            sampler=sampler_for(spec),
            pruner=pruner_for(spec),
        )
    except optuna.exceptions.DuplicatedStudyError:
        return load_study(spec, storage), False
    study.set_user_attr(DEF_HASH, spec.definition_hash())
    study.set_user_attr(CFG_HASH, spec.config_hash())
    return study, True


def _claim_resolver(storage: optuna.storages.BaseStorage) -> Callable[[str], str | None]:
    """Map a run's ``workbench.claim`` to the status its RUNNING MLflow run should get (None: leave)."""
    cache: dict[str, int] = {}

    def resolve(claim: str) -> str | None:
        name, _, number = claim.rpartition("#")
        try:
            if name not in cache:
                cache[name] = storage.get_study_id_from_name(name)
            tid = storage.get_trial_id_from_study_id_trial_number(cache[name], int(number))
            trial = storage.get_trial(tid)
        except (KeyError, ValueError):
            return "KILLED"
        if trial.state == TrialState.RUNNING and not st.is_stale(trial):
            return None
        if trial.state == TrialState.COMPLETE:
            return "FINISHED"
        return "KILLED"

    return resolve


def close_stale_runs(spec: RunSpec, storage: optuna.storages.BaseStorage) -> list[str]:
    """End RUNNING MLflow runs of this storage whose owning trial is not running any more."""
    cfg = spec.config()
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    resolve = _claim_resolver(storage)
    flt = f"tags.`{STORAGE}` = '{st.storage_id(spec.storage_url)}' and attributes.status = 'RUNNING'"
    ended: list[str] = []
    for run in client.search_runs([exp_id], filter_string=flt, max_results=50000):
        if run.data.tags.get(ROLE) in ("study", "leaderboard"):
            continue  # a study's or leaderboard's own run: its owner sets its status (re-opened, ended)
        claim = run.data.tags.get(CLAIM)
        status = "KILLED" if claim is None else resolve(claim)
        if status is None:
            continue
        if status == "KILLED":
            client.set_tag(run.info.run_id, TRIAL_STATUS, "interrupted")
        mlruns.set_status(client, run.info.run_id, status)
        ended.append(run.info.run_id)
    return ended


def prepare(spec: RunSpec) -> tuple[optuna.Study, str]:
    """Create or resume the study of ``spec``; returns it and its MLflow parent run id (see module doc)."""
    outage.set_window(spec.config().tracking.service_wait_s)
    storage = st.open_storage(spec.storage_url)
    study, created = _create_or_load(spec, storage)
    for attr, want in ((DEF_HASH, spec.definition_hash()), (CFG_HASH, spec.config_hash())):
        have = study.user_attrs.get(attr)
        if have is not None and have != want:
            moved = legacy_config_hashes(spec.identity()).get(str(have)) if attr == CFG_HASH else None
            if moved is not None:
                raise ConfigError(
                    f"study {spec.name!r} in this storage was stored under the old names of its "
                    f"configuration: {moved}, and its results and registry entries are keyed with them. "
                    "Run it as a new study (--study-name NEW; on the leaderboard, a fresh --storage and "
                    "MLflow store), or on fresh stores"
                )
            what = "definition/profile" if attr == DEF_HASH else "configuration"
            raise ConfigError(
                f"study {spec.name!r} in this storage was created with another {what} ({have} != {want}); "
                "resume with the same files and options, or pass --study-name NEW to start a new study"
            )
    registries = (ex.registry(storage), sr.registry(storage))
    st.fail_stale(study)
    for reg in registries:
        st.fail_stale(reg)
    if spec.retry_failed:
        study.set_user_attr(RETRY_BELOW, len(study.get_trials(deepcopy=False)))
        for reg in registries:
            reg.set_user_attr(RETRY_BELOW, len(reg.get_trials(deepcopy=False)))
    study.set_user_attr(TOTAL, slot_total(spec))

    cfg = spec.config()
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    uri = mask_uri(resolve_tracking_uri(cfg.tracking.mlflow_uri))  # stored and compared masked
    parent = study.user_attrs.get(PARENT_ATTR)
    if not created and parent is None:
        for _ in range(30):  # the creating process is about to record it
            time.sleep(1.0)
            parent = load_study(spec, storage).user_attrs.get(PARENT_ATTR)
            if parent is not None:
                break
    if (
        parent is None
        or mask_uri(str(study.user_attrs.get(PARENT_URI_ATTR))) != uri  # also a study stored unmasked
        or not mlruns.run_exists(client, parent)
    ):
        record = mlruns.study_record(
            {
                "definition": dataclasses.asdict(spec.definition),
                "profile": spec.profile,
                "config_file": spec.config_file(),
                "config": to_dict(cfg),
            },
            {"optuna_study": spec.name, "storage": st.storage_id(spec.storage_url)},
        )
        parent = mlruns.create_parent_run(
            client,
            exp_id,
            spec.definition.name,
            spec.profile,
            {STORAGE: st.storage_id(spec.storage_url), OPTUNA_STUDY: spec.name},
            record,
        )
        study.set_user_attr(PARENT_ATTR, parent)
        study.set_user_attr(PARENT_URI_ATTR, uri)
    else:
        mlruns.set_status(client, parent, "RUNNING")
        if study.user_attrs.get(PARENT_URI_ATTR) != uri:  # an older workbench stored it unmasked
            study.set_user_attr(PARENT_URI_ATTR, uri)
    close_stale_runs(spec, storage)
    _enqueue_missing(spec, study)
    return study, str(parent)


def missing_cells(spec: RunSpec, study: optuna.Study) -> list[Cell]:
    """The cells of a grid study that no counting trial holds: what :func:`prepare` enqueues again."""
    held = held_slots(study)
    return [cell for cell in cells(spec.definition, spec.budget) if cell.key not in held]


def _enqueue_missing(spec: RunSpec, study: optuna.Study) -> int:
    """Enqueue every grid cell that no counting trial holds (or the tune study's reference trial)."""
    if spec.definition.kind == "tune":
        below = st.retry_below(study)
        if any(t.user_attrs.get(REFERENCE) and st.counts(t, below) for t in study.get_trials(deepcopy=False)):
            return 0
        cfg = spec.config()
        bad = check_defaults_in_space(spec.definition.tune.space, cfg)
        if bad:
            raise ConfigError(
                f"study {spec.name}: the reference PPO config is outside the search space: {bad}"
            )
        study.enqueue_trial(search_params(cfg), user_attrs={REFERENCE: "paper-defaults"})
        return 1
    missing = missing_cells(spec, study)
    for cell in missing:
        attrs = {SLOT: cell.key, CELL: {"levels": dict(cell.levels), "seed": cell.seed}}
        study.enqueue_trial({**cell.params, "seed": cell.seed}, user_attrs=attrs)
    return len(missing)


def _claim(
    spec: RunSpec, study: optuna.Study, ready: Readiness | None = None, blocked: bool = True
) -> int | None:
    """The next trial this worker may run, or None when the study has no work left.

    With ``ready`` a grid study's cells are taken runnable first (:mod:`workbench.studies.readiness`);
    ``blocked=False`` leaves the cells that would wait for another worker (None if only those are left).
    """
    if spec.definition.kind != "tune":
        prefer = None if ready is None else ready.ranker(blocked)
        return st.claim_waiting(study, budget=1, prefer=prefer)
    n = spec.budget.n_trials
    tid = st.claim_waiting(study, budget=n)
    if tid is not None:
        return tid
    now = progress_of(study, spec)
    if now.done + now.running >= n:
        return None
    tid = st.create_running(study, None)  # a new TPE trial; the sampler runs when _run_one suggests
    if not st.within_budget(study, tid, n):
        st.finish(study._storage, tid, TrialState.FAIL, "duplicate", "the trial budget is used")
        return None
    return tid


def _cell_of(frozen: FrozenTrial) -> Cell | None:
    raw = frozen.user_attrs.get(CELL)
    if raw is None:
        return None
    return Cell(tuple(raw["levels"].items()), int(raw["seed"]))


def _jsonable(d: dict[str, Any]) -> dict[str, Any]:
    return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in d.items()}


def _run_one(
    spec: RunSpec,
    study: optuna.Study,
    registry: optuna.Study,
    students: optuna.Study,
    tid: int,
    parent_run_id: str,
    client: mlflow.MlflowClient,
    exp_id: str,
) -> str:
    """Run claimed trial ``tid`` and record it; returns its workbench status. Lost to an outage: the
    trial and its run are closed where their service answers, and the error is raised (module doc)."""
    opened: list[str] = []
    try:
        return _run_claimed(spec, study, registry, students, tid, parent_run_id, client, exp_id, opened)
    except Exception as exc:
        lost = outage.unavailable(exc)
        if lost is None:
            raise
        outage.attempt(lambda: st.finish(study._storage, tid, TrialState.FAIL, "outage", str(lost)))
        tags = {FAILURE_REASON: str(lost), TRIAL_STATUS: "outage"}
        for run_id in opened:
            outage.attempt(functools.partial(mlruns.end_trial_run, client, run_id, "KILLED", {}, tags))
        raise


def _run_claimed(
    spec: RunSpec,
    study: optuna.Study,
    registry: optuna.Study,
    students: optuna.Study,
    tid: int,
    parent_run_id: str,
    client: mlflow.MlflowClient,
    exp_id: str,
    opened: list[str],
) -> str:
    """The body of :func:`_run_one`; the id of the trial's MLflow run goes to ``opened``."""
    storage = study._storage
    frozen = storage.get_trial(tid)
    trial = optuna.Trial(study, tid)
    cell = _cell_of(frozen)
    defn = spec.definition
    tags = {
        **study_tags(spec),
        CLAIM: mlruns.claim_tag(spec.name, frozen.number),
        TRIAL: str(frozen.number),
    }
    params: dict[str, Any] = {}
    if cell is not None:
        for name, _value in cell.levels:
            levels = list(getattr(defn.design, name))
            params[name] = trial.suggest_categorical(name, levels)  # the enqueued value
        params["seed"] = trial.suggest_categorical("seed", list(range(spec.budget.seeds)))
        tags.update(cell_tags(spec, cell))
        run_name = f"{defn.name}-{cell.key.replace(',', '-').replace('=', '')}"
    else:
        run_name = f"{defn.name}-trial{frozen.number}"
    run_id = mlruns.create_trial_run(client, exp_id, parent_run_id, run_name, tags, params)
    opened.append(run_id)
    storage.set_trial_user_attr(tid, RUN_ID, run_id)
    ctx = TrialContext(
        spec=spec,
        cfg=spec.config(),
        cell=cell,
        trial=trial,
        run_id=run_id,
        tags=tags,
        experts=registry,
        students=students,
        storage_key=st.storage_id(spec.storage_url),
    )
    fn = spec.load_trial_fn()
    t0 = time.perf_counter()
    outcome: TrialOutcome | None = None
    with st.heartbeat(storage, [tid]):
        try:
            outcome = fn(ctx)
        except optuna.TrialPruned as exc:
            ctx.timings["trial_s"] = time.perf_counter() - t0
            _record(storage, tid, ctx, {})
            storage.set_trial_user_attr(tid, REASON, str(exc))
            st.finish(storage, tid, TrialState.PRUNED, "pruned")
            mlruns.end_trial_run(client, run_id, "FINISHED", {}, {TRIAL_STATUS: "pruned"})
            return "pruned"
        except Exception as exc:
            if outage.unavailable(exc) is not None:
                raise  # not the training's failure: _run_one closes what it can, the next run retries
            reason = mask_text(f"{type(exc).__name__}: {exc}")  # MLflow's errors can carry a URI's password
            ctx.timings["trial_s"] = time.perf_counter() - t0
            _record(storage, tid, ctx, {})
            st.finish(storage, tid, TrialState.FAIL, "failed", reason)
            tb = mask_text(traceback.format_exc())
            client.log_text(run_id, tb, "traceback.txt")
            mlruns.end_trial_run(
                client, run_id, "FAILED", {}, {FAILURE_REASON: reason, TRIAL_STATUS: "failed"}
            )
            return "failed"
        except BaseException:
            st.finish(storage, tid, TrialState.FAIL, "interrupted", "interrupted (Ctrl-C or signal)")
            with contextlib.suppress(Exception):
                mlruns.end_trial_run(client, run_id, "KILLED", {}, {TRIAL_STATUS: "interrupted"})
            raise
    ctx.timings["trial_s"] = time.perf_counter() - t0
    _record(storage, tid, ctx, outcome.metrics)
    metrics = {**outcome.metrics, **{f"time/{k}": v for k, v in ctx.timings.items()}}
    if outcome.failure_reason is not None:
        failure = mask_text(outcome.failure_reason)
        st.finish(storage, tid, TrialState.FAIL, "failed", failure)
        mlruns.end_trial_run(
            client,
            run_id,
            "FAILED",
            metrics,
            {FAILURE_REASON: failure, TRIAL_STATUS: "failed"},
        )
        return "failed"
    value = outcome.value if math.isfinite(outcome.value) else None
    if value is None:
        st.finish(storage, tid, TrialState.FAIL, "failed", f"objective is not finite ({outcome.value})")
        mlruns.end_trial_run(client, run_id, "FAILED", metrics, {TRIAL_STATUS: "failed"})
        return "failed"
    if not st.finish(storage, tid, TrialState.COMPLETE, "done", value=value):
        mlruns.end_trial_run(client, run_id, "KILLED", metrics, {TRIAL_STATUS: "superseded"})
        return "superseded"
    mlruns.end_trial_run(client, run_id, "FINISHED", metrics, {TRIAL_STATUS: "done"})
    return "done"


def _record(
    storage: optuna.storages.BaseStorage, tid: int, ctx: TrialContext, metrics: dict[str, float]
) -> None:
    with contextlib.suppress(optuna.exceptions.UpdateFinishedTrialError):
        storage.set_trial_user_attr(tid, METRICS, _jsonable(dict(metrics)))
        storage.set_trial_user_attr(tid, TIMINGS, _jsonable(dict(ctx.timings)))
        if ctx.info:
            storage.set_trial_user_attr(tid, INFO, _jsonable(dict(ctx.info)))


def worker(spec: RunSpec, max_trials: int | None = None, workers: int = 1) -> int:
    """Claim and run trials of a prepared study until none is left; returns how many it ran. A transfer
    study's cells are taken runnable first (:mod:`workbench.studies.readiness`), so a worker trains a
    free expert or a ready student before it waits for an expert another worker trains.

    With ``ppo.trainer = "vectorised"`` a grid study's worker first trains the open cells' experts and
    students in groups (:mod:`workbench.studies.groups`), sharing them with the other ``workers``.
    """
    # One thread per worker process: torch reads OMP_NUM_THREADS when the agents first import it.
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    cfg = spec.config()
    outage.set_window(cfg.tracking.service_wait_s)
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    storage = st.open_storage(spec.storage_url)
    study = load_study(spec, storage)
    registry = ex.registry(storage)
    students = sr.registry(storage)
    parent = str(study.user_attrs[PARENT_ATTR])
    spec.load_trial_fn()  # imported at the start: a trial module's set-up runs before any work
    if spec.definition.kind != "tune" and cfg.ppo.trainer == "vectorised":
        # imported only here: the agents (torch, SB3) are not loaded by SB3 or fake-trial workers
        from workbench.studies.groups import run_groups

        run_groups(spec, study, registry, students, parent, workers)
    ready = Readiness(spec, registry, students) if knows_work(spec) else None
    ran = 0
    while max_trials is None or ran < max_trials:
        tid = _claim(spec, study, ready)
        if tid is None:
            break
        _run_one(spec, study, registry, students, tid, parent, client, exp_id)
        ran += 1
    return ran


def _interrupt(signum: int, frame: types.FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _die_with_parent() -> None:
    """Linux: SIGTERM to this worker when its parent dies (e.g. kill -9 of ``workbench study run``)."""
    with contextlib.suppress(Exception):
        import ctypes

        pr_set_pdeathsig = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
        if os.getppid() == 1:  # the parent died before the call
            raise KeyboardInterrupt("the parent process is gone")


def worker_process(fn: Callable[..., object], *args: Any) -> None:
    """Entry point of a spawned worker running ``fn(*args)``: Ctrl-C, SIGTERM and the parent's death
    interrupt it cleanly.

    Both handlers are installed explicitly: a background job inherits SIGINT ignored, and the parent's
    death is signalled with SIGTERM, which a shell never ignores. Exit code 130 when interrupted,
    :data:`workbench.outage.EXIT_CODE` when a service stayed unreachable (its one line on stderr).
    """
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    mask_output()
    try:
        _die_with_parent()
        fn(*args)
    except KeyboardInterrupt:
        os._exit(130)
    except Exception as exc:  # one line for a lost service, else the traceback, masked either way
        outage.report(exc)
        sys.stderr.flush()
        os._exit(outage.EXIT_CODE if outage.unavailable(exc) is not None else 1)


@contextlib.contextmanager
def _progress_bar(spec: RunSpec, enabled: bool) -> Iterator[None]:
    """The study's :mod:`workbench.progress` bar (trials done, ETA) on a terminal, or its plain lines on
    stderr (:func:`_progress_lines`) otherwise; fed by polling the storage from a background thread."""
    if not enabled:
        yield
        return
    if not on_terminal():
        with _progress_lines(spec):
            yield
        return
    storage = st.open_storage(spec.storage_url)
    study = load_study(spec, storage)
    start = progress_of(study, spec)
    with show_progress(spec.name, start.total, enabled=True, completed=start.done) as bar:

        def poll() -> None:
            p = progress_of(study, spec)
            bar.update(p.done, f"running {p.running}" + (f", failed {p.failed}" if p.failed else ""))

        try:
            with st.every(1.0, poll, "workbench-progress"):
                yield
        finally:
            with contextlib.suppress(Exception):
                bar.update(progress_of(study, spec).done)


_DEFAULT_TRIAL_FN = next(f.default for f in dataclasses.fields(RunSpec) if f.name == "trial_fn")


def shared_work(spec: RunSpec) -> tuple[frozenset[str], frozenset[str]] | None:
    """The expert and student registry keys the cells of a transfer study with the real trial function
    need (:func:`workbench.studies.trials.cell_work`); None for any other study (no registry work known)."""
    if spec.definition.kind != "transfer" or spec.trial_fn != _DEFAULT_TRIAL_FN:
        return None
    from workbench.studies.trials import cell_work  # the agents stack, as the workers load it

    cfg = spec.config()
    pool = study_pool(cfg)
    works = [cell_work(spec, cfg, cell, pool) for cell in cells(spec.definition, spec.budget)]
    experts = frozenset(w.expert_key for w in works if w.expert_key is not None)
    return experts, frozenset(w.student_key for w in works)


def finished_keys(reg: optuna.Study, keys: frozenset[str]) -> int:
    """How many of registry ``reg``'s ``keys`` are finished (done or failed), read only."""
    below = st.retry_below(reg)
    first: dict[str, FrozenTrial] = {}
    for t in sorted(reg.get_trials(deepcopy=False), key=lambda t: t.number):
        slot = t.user_attrs.get(SLOT)
        if slot in keys and st.counts(t, below):
            first.setdefault(str(slot), t)
    return sum(st.status_of(t) in ("done", "failed") for t in first.values())


@contextlib.contextmanager
def _progress_lines(spec: RunSpec) -> Iterator[None]:
    """Plain progress lines on stderr while the block runs (:class:`~workbench.progress.ProgressLog`):
    the experts and students the cells need and the evaluated cells (trials of a tune study), done/total."""
    storage = st.open_storage(spec.storage_url)
    study = load_study(spec, storage)
    work = shared_work(spec)
    experts, students = ex.registry(storage), sr.registry(storage)

    def counts() -> dict[str, tuple[int, int]]:
        p = progress_of(study, spec)
        if work is None:
            return {"trials" if spec.definition.kind == "tune" else "evaluations": (p.done, p.total)}
        return {
            "experts": (finished_keys(experts, work[0]), len(work[0])),
            "students": (finished_keys(students, work[1]), len(work[1])),
            "evaluations": (p.done, p.total),
        }

    log = ProgressLog(spec.name, counts())
    poll_s = min(5.0, max(1.0, log.interval_s))  # a line is at most this late; the registries are shared
    try:
        with st.every(poll_s, lambda: log.update(counts()), "workbench-progress-log"):
            yield
    finally:
        final: dict[str, tuple[int, int]] | None = None
        with contextlib.suppress(Exception):  # a storage hiccup at the end: the last counts read
            final = counts()
        log.close(final)


def run(spec: RunSpec, workers: int = 1, progress: bool = True, summarize: bool = True) -> RunReport:
    """Prepare, run with ``workers`` processes, then summarise a complete study (see the module doc)."""
    t0 = time.perf_counter()
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    study, parent = prepare(spec)
    cfg = spec.config()
    client, _exp = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    interrupted = False
    errors: list[str] = []
    with _progress_bar(spec, progress):
        try:
            if workers <= 1:
                worker(spec)
            else:
                errors = _run_processes(spec, workers)
        except KeyboardInterrupt:
            interrupted = True
        except Exception as exc:
            if outage.unavailable(exc) is not None:  # the parent run is closed if the server answers
                outage.attempt(lambda: client.set_tag(parent, TRIAL_STATUS, "incomplete"))
                outage.attempt(lambda: mlruns.set_status(client, parent, "KILLED"))
            raise
    storage = st.open_storage(spec.storage_url)
    study = load_study(spec, storage)
    st.fail_stale(study)
    close_stale_runs(spec, storage)
    prog = progress_of(study, spec)
    complete = prog.done >= prog.total
    summary: Summary | None = None
    baselines_s = 0.0
    if complete:
        if summarize:
            t_base = time.perf_counter()
            try:
                ensure_baselines(spec, study, parent)
            except Exception as exc:  # the trials are done: summarise; the claims say what is missing
                if outage.unavailable(exc) is not None:
                    raise
                sys.stderr.write(mask_text(traceback.format_exc()))
                errors.append(mask_text(f"the baselines failed ({type(exc).__name__}: {exc})"))
            baselines_s = time.perf_counter() - t_base
            summary = summarize_study(spec, study)
            files = write_results(summary, Path(spec.results_dir) if spec.results_dir else None)
            mlruns.log_results(client, parent, files, summary.claims_json())
        mlruns.set_status(client, parent, "FINISHED")
    elif prog.running == 0:
        client.set_tag(parent, TRIAL_STATUS, "interrupted" if interrupted else "incomplete")
        mlruns.set_status(client, parent, "KILLED")
    wall = time.perf_counter() - t0
    return RunReport(
        spec.name, parent, complete, interrupted, prog, wall, summary, tuple(errors), baselines_s
    )


def _run_processes(spec: RunSpec, workers: int) -> list[str]:
    """``workers`` spawned processes running :func:`worker` (see :func:`spawn_workers`)."""
    return spawn_workers(worker, (spec, None, workers), workers, "study-worker")


def spawn_workers(fn: Callable[..., object], args: tuple[Any, ...], workers: int, name: str) -> list[str]:
    """``workers`` spawned processes running ``fn(*args)`` (:func:`worker_process`); Ctrl-C is passed on
    to them and waited for; returns crash notes."""
    ctx = multiprocessing.get_context("spawn")
    procs = [ctx.Process(target=worker_process, args=(fn, *args), name=f"{name}-{i}") for i in range(workers)]
    for p in procs:
        p.start()
    try:
        while any(p.is_alive() for p in procs):
            for p in procs:
                p.join(timeout=0.5)
    except KeyboardInterrupt:
        # A terminal Ctrl-C reached the workers too; give them a moment before passing it on.
        deadline = time.time() + 5.0
        while time.time() < deadline and any(p.is_alive() for p in procs):
            time.sleep(0.1)
        for p in procs:
            if p.is_alive() and p.pid is not None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGINT)
        for p in procs:
            p.join(timeout=60)
            if p.is_alive():
                p.terminate()
        raise
    if any(p.exitcode == 130 for p in procs):
        raise KeyboardInterrupt
    return [f"{p.name} exited with code {p.exitcode}" for p in procs if p.exitcode != 0]
