"""Optuna storage and the exactly-once claim protocol shared by grid cells, TPE trials and experts.

Storage: an Optuna journal file (default ``studies/storage/studies.journal``, git-ignored; one file for
all studies so that experts are shared between them) or any Optuna RDB URL (``postgresql://...`` for
workers on several machines, ``sqlite:///...``). Optuna's own heartbeat is RDB-only, so liveness is
recorded here in trial user attributes, the same way for every storage.

Protocol (storage-agnostic; it relies only on the storage's atomic WAITING -> RUNNING transition and on
trial numbers increasing with creation):

* every trial belongs to a *slot* (``workbench.slot``: a grid cell key, ``tpe`` or an expert key) that
  is fixed when the trial is created;
* a trial *counts* for its slot while it is WAITING, RUNNING, COMPLETE or PRUNED, or FAIL with status
  ``failed`` (a recorded failure). FAIL with status ``interrupted``/``duplicate``/``superseded``/
  ``outage`` (a service was unreachable) does not count, and neither does a ``failed`` trial numbered
  below the study's ``workbench.retry_below``; so a slot lost to an outage is run again without a flag;
* a worker that has claimed a trial runs it only if fewer than ``budget`` counting trials of its slot have
  a lower number (budget 1 for a cell or an expert, ``n_trials`` for TPE); otherwise it marks the trial
  ``duplicate``. Lower-numbered trials can only stop counting (never start), so two workers can never
  both run a slot beyond its budget, whatever the interleaving.
* a RUNNING trial whose worker died is *stale*: same host and its pid is gone, or no heartbeat for
  ``GRACE_S``. Stale trials are marked ``interrupted`` (FAIL) and their slot is enqueued again.
* a worker names itself on a WAITING trial (``workbench.claimant:<host>:<pid>``) *before* it takes it,
  and records its pid only after; a worker killed between the two leaves a RUNNING trial without a pid,
  which is stale once every claimant named on it is a dead process of this host (the winner is always
  among them). New trials (``create_running``) carry host and pid from their creation.

An RDB storage waits for its database (:mod:`workbench.outage`): every storage call that fails on a lost
connection is retried for ``tracking.service_wait_s``, then raises ``ServiceUnavailableError`` naming the
masked URL. A write whose acknowledgement was lost may have committed: :func:`finish` accepts a trial
that already holds the state and status it was ending with.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import optuna
from optuna.exceptions import UpdateFinishedTrialError
from optuna.storages.journal import JournalFileBackend
from optuna.trial import FrozenTrial, TrialState

from workbench import outage
from workbench.paths import studies_dir
from workbench.tags import CLAIMANT, HEARTBEAT, HOST, PID, REASON, RETRY_BELOW, SLOT, STATUS, claimant_attr

HEARTBEAT_S = 10.0
GRACE_S = 120.0  # a worker on another machine is presumed dead after this long without a heartbeat
NOT_COUNTING = frozenset({"interrupted", "duplicate", "superseded", "outage"})
STORAGE_SERVICE = "study storage"
STORAGE_CHECK = (
    "check that the database server runs and accepts connections from the host running the command "
    "(host, port, user)"
)
# The RDBStorage methods that reach the database (the public API and what optuna's cache calls).
_RDB_CALLS = (
    "create_new_study",
    "delete_study",
    "set_study_user_attr",
    "set_study_system_attr",
    "get_study_id_from_name",
    "get_study_name_from_id",
    "get_study_directions",
    "get_study_user_attrs",
    "get_study_system_attrs",
    "get_trial_user_attrs",
    "get_trial_system_attrs",
    "get_all_studies",
    "create_new_trial",
    "_create_new_trial",
    "set_trial_param",
    "_set_trial_param",
    "get_trial_param",
    "set_trial_state_values",
    "set_trial_intermediate_value",
    "set_trial_user_attr",
    "set_trial_system_attr",
    "get_trial_id_from_study_id_trial_number",
    "get_trial",
    "get_all_trials",
    "_get_trials",
    "get_best_trial",
    "_get_best_trial_id",
    "record_heartbeat",
    "_get_stale_trial_ids",
)


def default_storage_url() -> str:
    """The journal file all studies share unless ``--storage`` says otherwise."""
    return str(studies_dir() / "storage" / "studies.journal")


def is_db_outage(exc: BaseException) -> bool:
    """Whether ``exc`` says the database is unreachable (lost or refused connection), not that the data
    was refused: a driver's OperationalError or InterfaceError, or Optuna's StorageInternalError
    ("invalid data in the commit") raised from one."""
    import sqlalchemy.exc

    for e in outage.chain(exc):
        if isinstance(e, sqlalchemy.exc.DBAPIError) and e.connection_invalidated:
            return True
        if isinstance(e, (sqlalchemy.exc.OperationalError, sqlalchemy.exc.InterfaceError)):
            return True
        if type(e).__name__ in ("OperationalError", "InterfaceError") and type(e).__module__.startswith(
            ("psycopg2", "psycopg", "sqlite3", "pymysql", "MySQLdb")
        ):
            return True
        if isinstance(e, ConnectionError):
            return True
    return False


class WaitingRDBStorage(optuna.storages.RDBStorage):
    """Optuna's RDBStorage whose every database call waits for the database (:mod:`workbench.outage`)."""

    def __init__(self, url: str) -> None:
        self.workbench_url = url
        super().__init__(url, engine_kwargs={"pool_pre_ping": True})


def _waiting(name: str) -> Callable[..., Any]:
    method = getattr(optuna.storages.RDBStorage, name)

    def wrapped(self: WaitingRDBStorage, *args: Any, **kwargs: Any) -> Any:
        return outage.call(
            STORAGE_SERVICE,
            self.workbench_url,
            lambda: method(self, *args, **kwargs),
            is_db_outage,
            STORAGE_CHECK,
        )

    wrapped.__name__ = name
    wrapped.__doc__ = method.__doc__
    return wrapped


for _name in _RDB_CALLS:
    setattr(WaitingRDBStorage, _name, _waiting(_name))


def _open_rdb(url: str) -> optuna.storages.RDBStorage:
    import sqlalchemy.exc

    for _ in range(4):  # machines starting at once race to create a fresh database's schema
        try:
            return WaitingRDBStorage(url)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.ProgrammingError):
            time.sleep(1.0)  # the winner's DDL commits; the next attempt finds the schema there
    return WaitingRDBStorage(url)


def open_storage(url: str | None = None) -> optuna.storages.BaseStorage:
    """An Optuna storage: an RDB for URLs (``postgresql://``, ``sqlite:///``; it waits for an unreachable
    database, see the module docstring), else a journal file path."""
    url = url or default_storage_url()
    if "://" in url:
        rdb_url = url
        return outage.call(STORAGE_SERVICE, url, lambda: _open_rdb(rdb_url), is_db_outage, STORAGE_CHECK)
    path = Path(url).expanduser()
    path.parent.mkdir(parents=True, exist_ok=True)
    return optuna.storages.JournalStorage(JournalFileBackend(str(path)))


def storage_id(url: str | None) -> str:
    """Short stable id of a storage, tagged on every MLflow run created for it."""
    text = url or default_storage_url()
    if "://" not in text:
        text = str(Path(text).expanduser().resolve())
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def status_of(trial: FrozenTrial) -> str:
    """The workbench status of a trial: waiting, running, done, pruned, failed or a non-counting one."""
    if trial.state == TrialState.WAITING:
        return "waiting"
    if trial.state == TrialState.RUNNING:
        return "running"
    if trial.state == TrialState.COMPLETE:
        return "done"
    if trial.state == TrialState.PRUNED:
        return "pruned"
    status = str(trial.user_attrs.get(STATUS, "interrupted"))
    return status if status in NOT_COUNTING else "failed"


def counts(trial: FrozenTrial, retry_below: int = -1) -> bool:
    """Whether a trial holds its slot (see the module docstring)."""
    status = status_of(trial)
    if status in NOT_COUNTING:
        return False
    return not (status == "failed" and trial.number < retry_below)


def retry_below(study: optuna.Study) -> int:
    return int(study.user_attrs.get(RETRY_BELOW, -1))


def within_budget(study: optuna.Study, trial_id: int, budget: int = 1) -> bool:
    """Whether claimed trial ``trial_id`` may run: fewer than ``budget`` counting slot-mates before it."""
    trials = study._storage.get_all_trials(study._study_id, deepcopy=False)
    mine = next(t for t in trials if t._trial_id == trial_id)
    slot = mine.user_attrs.get(SLOT)
    below = retry_below(study)
    earlier = [t for t in trials if t.user_attrs.get(SLOT) == slot and t.number < mine.number]
    return sum(counts(t, below) for t in earlier) < budget


def host() -> str:
    return socket.gethostname()


def _pid_alive(pid: int) -> bool:
    """Whether process ``pid`` on this host still runs; a zombie counts as dead.

    An orphaned worker that exited stays a zombie until PID 1 reaps it, and some container
    inits never do, so ``kill(pid, 0)`` alone would call it alive forever.
    """
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:  # reaped meanwhile, or no procfs (not Linux: trust kill(pid, 0))
        return not Path("/proc/self/stat").exists()
    state = stat[stat.rfind(")") + 2 :][:1]  # the field after "(comm)"; comm may hold spaces or ")"
    return state not in ("Z", "X")


def is_stale(trial: FrozenTrial, now: float | None = None) -> bool:
    """A RUNNING trial whose worker is gone (dead pid on this host, or no heartbeat for GRACE_S)."""
    if trial.state != TrialState.RUNNING:
        return False
    attrs = trial.user_attrs
    same_host = attrs.get(HOST) == host() and PID in attrs and attrs.get(PID) != os.getpid()
    if same_host and not _pid_alive(int(attrs[PID])):
        return True
    if PID not in attrs:  # killed between taking the trial and recording its pid
        named = claimants(trial)
        here = [pid for h, pid in named if h == host()]
        if named and len(here) == len(named) and os.getpid() not in here and not any(map(_pid_alive, here)):
            return True
    beat = attrs.get(HEARTBEAT)
    if beat is None:
        start = trial.datetime_start
        beat = start.timestamp() if start is not None else time.time()
    return (now or time.time()) - float(beat) > GRACE_S


def finish(
    storage: optuna.storages.BaseStorage,
    trial_id: int,
    state: TrialState,
    status: str,
    reason: str | None = None,
    value: float | None = None,
) -> bool:
    """End a trial with a workbench status (and reason); False when it was already finished elsewhere.

    A trial that already holds ``state`` and ``status`` counts as ended here: the write committed but
    its acknowledgement was lost to an outage, and the retry found it done."""
    try:
        storage.set_trial_user_attr(trial_id, STATUS, status)
        if reason is not None:
            storage.set_trial_user_attr(trial_id, REASON, reason[:2000])
        storage.set_trial_state_values(trial_id, state, None if value is None else [value])
    except UpdateFinishedTrialError:
        trial = storage.get_trial(trial_id)
        mine = trial.user_attrs.get(PID) == os.getpid() and trial.user_attrs.get(HOST) == host()
        return mine and trial.state == state and trial.user_attrs.get(STATUS) == status
    return True


def fail_stale(study: optuna.Study) -> list[FrozenTrial]:
    """Mark stale RUNNING trials ``interrupted`` and return them (as they were)."""
    stale = [t for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)) if is_stale(t)]
    for t in stale:
        finish(study._storage, t._trial_id, TrialState.FAIL, "interrupted", "the worker stopped (stale)")
    return stale


def claimants(trial: FrozenTrial) -> list[tuple[str, int]]:
    """(host, pid) of every worker that named itself on ``trial`` before trying to take it."""
    named = []
    for key in trial.user_attrs:
        if key.startswith(CLAIMANT):
            where, _, pid = key[len(CLAIMANT) :].rpartition(":")
            named.append((where, int(pid)))
    return named


def mark_claimed(storage: optuna.storages.BaseStorage, trial_id: int) -> None:
    """Record who runs a trial (host, pid) and a first heartbeat."""
    storage.set_trial_user_attr(trial_id, HOST, host())
    storage.set_trial_user_attr(trial_id, PID, os.getpid())
    storage.set_trial_user_attr(trial_id, HEARTBEAT, time.time())


def claim_waiting(
    study: optuna.Study,
    budget: int = 1,
    prefer: Callable[[FrozenTrial], int | None] | None = None,
) -> int | None:
    """Claim the lowest WAITING trial that may run (see the protocol); None when none is left.

    ``prefer(trial)`` ranks the WAITING trials (lower first, then by number; None: not now), so a
    scheduler can take runnable work before work that would wait for another worker."""
    storage = study._storage
    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    if prefer is not None:
        ranks = [(rank, t.number, t) for t in waiting if (rank := prefer(t)) is not None]
        waiting = [t for _, _, t in sorted(ranks, key=lambda x: (x[0], x[1]))]
    for t in waiting:
        try:
            storage.set_trial_user_attr(t._trial_id, claimant_attr(host(), os.getpid()), time.time())
            if not storage.set_trial_state_values(t._trial_id, TrialState.RUNNING):
                continue
        except UpdateFinishedTrialError:
            continue
        mark_claimed(storage, t._trial_id)
        if within_budget(study, t._trial_id, budget):
            return int(t._trial_id)
        finish(storage, t._trial_id, TrialState.FAIL, "duplicate", "another trial holds this slot")
    return None


def create_running(study: optuna.Study, slot: str | None, user_attrs: dict[str, Any] | None = None) -> int:
    """Create a RUNNING trial of ``slot`` owned by this process (slot fixed at creation; None: no slot,
    as a TPE trial). Owner and slot are in the one creating write, so no kill leaves it ownerless."""
    owner = {HOST: host(), PID: os.getpid(), HEARTBEAT: time.time()}
    attrs = {**({} if slot is None else {SLOT: slot}), **owner, **(user_attrs or {})}
    template = optuna.trial.create_trial(state=TrialState.RUNNING, user_attrs=attrs)
    return int(study._storage.create_new_trial(study._study_id, template_trial=template))


@contextlib.contextmanager
def every(interval_s: float, task: Callable[[], None], name: str) -> Iterator[None]:
    """Run ``task`` every ``interval_s`` seconds in a daemon thread while the block runs; an exception
    in ``task`` skips that round (a storage hiccup must not end a study)."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(interval_s):
            with contextlib.suppress(Exception):
                task()

    thread = threading.Thread(target=loop, name=name, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=5)


def heartbeat(
    storage: optuna.storages.BaseStorage, trial_ids: Sequence[int]
) -> contextlib.AbstractContextManager[None]:
    """Record a heartbeat on ``trial_ids`` every HEARTBEAT_S seconds while the block runs."""

    def beat() -> None:
        for tid in trial_ids:
            with contextlib.suppress(Exception):  # a finished trial or a storage hiccup: the next one
                storage.set_trial_user_attr(tid, HEARTBEAT, time.time())

    return every(HEARTBEAT_S, beat, "workbench-heartbeat")
