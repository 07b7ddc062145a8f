"""The expert cache: an expert that several trials need is trained once, by whichever worker gets it first.

The registry is an Optuna study (``workbench-experts``) in the same storage as the studies, so it is
shared by all studies in that storage and by workers on every machine that uses it. An expert's key
hashes everything that decides it: the split id, seed, budget, the ``ppo`` and ``env`` config (and
``agent`` and ``offpolicy`` with SAC or TD3), the vehicle's content hash, the dataset and its hash, and
the MLflow store. Claims
follow :mod:`workbench.studies.storage` (budget 1 per key): the first worker trains it, the others wait
for its run id. A computation lost to an unreachable service ends ``outage``, which holds no key: the
next worker that needs it (in this run or the next) computes it again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import time
from collections.abc import Callable
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from workbench import outage
from workbench.config import WorkbenchConfig, result_sections
from workbench.data.vehicles import vehicle_identity
from workbench.redact import mask_text
from workbench.studies import storage as st
from workbench.tags import REASON, REGISTRY_RESULT, REGISTRY_RUN_ID, SLOT

REGISTRY_STUDY = "workbench-experts"
POLL_S = 0.5


class SharedFailedError(RuntimeError):
    """A shared computation of a registry key failed; every trial that needs it fails with its reason."""


class ExpertFailedError(SharedFailedError):
    """The shared expert of a key failed (diverged or raised); every trial that needs it fails too."""


def expert_key(
    cfg: WorkbenchConfig,
    split_id: str,
    seed: int,
    steps: int | None,
    episodes: int | None,
    data_hash: str,
    tracking_uri: str,
) -> str:
    """Hash of what decides an expert (see the module docstring)."""
    fields = {"split_id": split_id, "seed": seed, "steps": steps, "episodes": episodes}
    return config_key(cfg, data_hash, tracking_uri, fields)


def config_key(cfg: WorkbenchConfig, data_hash: str, tracking_uri: str, fields: dict[str, Any]) -> str:
    """Hash of ``fields`` plus what decides any trained result: the ``ppo`` and ``env`` config, with SAC
    or TD3 also ``agent`` and ``offpolicy`` (:func:`~workbench.config.result_sections`), the vehicle's
    content (:func:`~workbench.data.vehicles.vehicle_identity`: the env section names it only), the
    dataset and its hash, and the MLflow store (shared by the expert and the student registries)."""
    payload: dict[str, Any] = {
        **fields,
        **result_sections(cfg),
        **vehicle_identity(cfg.env.vehicle),
        "dataset": cfg.data.dataset,
        "data_hash": data_hash,
        "tracking": [tracking_uri, cfg.tracking.experiment],
    }
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]


def registry_study(storage: optuna.storages.BaseStorage, name: str) -> optuna.Study:
    """A registry study ``name`` in ``storage`` (created on first use)."""
    return optuna.create_study(storage=storage, study_name=name, direction="maximize", load_if_exists=True)


def registry(storage: optuna.storages.BaseStorage) -> optuna.Study:
    """The expert registry study (created on first use)."""
    return registry_study(storage, REGISTRY_STUDY)


def holders(reg: optuna.Study) -> dict[str, FrozenTrial]:
    """The first counting trial of every key of registry ``reg``, after marking stale claims
    ``interrupted`` (so that their keys are free to claim again)."""
    storage = reg._storage
    for t in reg.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):
        if st.is_stale(t):
            st.finish(storage, t._trial_id, TrialState.FAIL, "interrupted", "the worker stopped (stale)")
    below = st.retry_below(reg)
    first: dict[str, FrozenTrial] = {}
    for t in sorted(reg.get_trials(deepcopy=False), key=lambda t: t.number):
        slot = t.user_attrs.get(SLOT)
        if slot is not None and st.counts(t, below):
            first.setdefault(str(slot), t)
    return first


def holder(reg: optuna.Study, key: str) -> FrozenTrial | None:
    """The trial that holds registry ``key`` (see :func:`holders`); None when the key is free."""
    return holders(reg).get(key)


def claim(reg: optuna.Study, key: str, describe: dict[str, str] | None = None) -> int | None:
    """Claim free registry ``key`` for this worker: the claim's trial id, or None when another worker
    holds it (the claim is then marked ``duplicate``); see :mod:`workbench.studies.storage`."""
    tid = st.create_running(reg, key, dict(describe or {}))
    if not st.within_budget(reg, tid, 1):
        st.finish(reg._storage, tid, TrialState.FAIL, "duplicate", "another worker claimed this key")
        return None
    return tid


def complete(reg: optuna.Study, tid: int, run_id: str, result: dict[str, Any] | None = None) -> None:
    """End claim ``tid`` COMPLETE with its run id (and shared result): what every later caller gets."""
    storage = reg._storage
    storage.set_trial_user_attr(tid, REGISTRY_RUN_ID, run_id)
    if result:
        storage.set_trial_user_attr(tid, REGISTRY_RESULT, result)
    st.finish(storage, tid, TrialState.COMPLETE, "done", value=0.0)


def get_or_run(
    reg: optuna.Study,
    key: str,
    compute: Callable[[int], tuple[str, dict[str, Any]]],
    describe: dict[str, str] | None = None,
    error: type[SharedFailedError] = ExpertFailedError,
) -> tuple[str, dict[str, Any], bool]:
    """The result of registry slot ``key``: cached, awaited from another worker, or computed here.

    ``compute(claim)`` receives the registry trial id it holds and returns ``(run_id, result)`` (the
    result a JSON-able dict stored with the run id), or raises :class:`SharedFailedError` with the
    reason. A recorded failure is raised as ``error`` to every caller. Claims follow
    :mod:`workbench.studies.storage` (budget 1 per key; stale claims are taken over, so a kill -9
    resumes). Returns ``(run_id, result, computed_here)``.
    """
    storage = reg._storage
    while True:
        first = holder(reg, key)
        if first is not None:
            if first.state == TrialState.COMPLETE:
                return (
                    str(first.user_attrs[REGISTRY_RUN_ID]),
                    dict(first.user_attrs.get(REGISTRY_RESULT) or {}),
                    False,
                )
            if st.status_of(first) == "failed":
                raise error(str(first.user_attrs.get(REASON, "the shared computation failed")))
            time.sleep(POLL_S)  # another worker computes it
            continue
        tid = claim(reg, key, describe)
        if tid is None:
            continue
        try:
            with st.heartbeat(storage, [tid]):
                run_id, result = compute(tid)
        except SharedFailedError as exc:
            st.finish(storage, tid, TrialState.FAIL, "failed", str(exc))
            raise
        except BaseException as exc:
            lost = outage.unavailable(exc)
            if lost is not None:  # no recorded failure: the key is free for the next worker
                with contextlib.suppress(outage.ServiceUnavailableError):  # the storage may be the one gone
                    st.finish(storage, tid, TrialState.FAIL, "outage", str(lost))
                raise
            status = "failed" if isinstance(exc, Exception) else "interrupted"
            st.finish(storage, tid, TrialState.FAIL, status, mask_text(f"{type(exc).__name__}: {exc}"))
            raise
        complete(reg, tid, run_id, result)
        return run_id, result, True


def get_or_train(
    reg: optuna.Study,
    key: str,
    train: Callable[[int], str],
    describe: dict[str, str] | None = None,
) -> tuple[str, bool]:
    """The run id of expert ``key``: cached, awaited from another worker, or trained by ``train(claim)``.

    ``train`` receives the registry trial id it holds and returns the expert's MLflow run id, or raises
    :class:`ExpertFailedError` with the reason. Returns ``(run_id, trained_here)``.
    """
    run_id, _result, trained = get_or_run(reg, key, lambda tid: (train(tid), {}), describe)
    return run_id, trained
