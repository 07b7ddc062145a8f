"""MLflow side of a study: one parent run per study, one nested run per trial, stale runs closed.

Runs are created with :class:`mlflow.MlflowClient` (never the fluent "active run"), so the agents'
own runs can nest under a trial run from the same process. Every run made for a study carries
``workbench.study``, ``workbench.storage`` (the Optuna storage id) and ``workbench.claim``
(``<optuna study>#<trial number>``, the Optuna trial that owns it); on resume,
:func:`workbench.studies.runner.close_stale_runs` ends RUNNING runs whose owning trial is not
RUNNING (FINISHED if it completed, else KILLED), so no run is left RUNNING by a killed worker.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any

import mlflow
from mlflow.entities import Metric, Param, RunTag

from workbench.tags import PARENT_RUN_ID, PROFILE, ROLE, STUDY
from workbench.tracking import provenance, provenance_params, resolve_tracking_uri, setup_mlflow


def client_for(uri: str, experiment: str) -> tuple[mlflow.MlflowClient, str]:
    """A client on the resolved store and the experiment id (created when missing)."""
    exp_id = setup_mlflow(uri, experiment)
    return mlflow.MlflowClient(resolve_tracking_uri(uri)), exp_id


def claim_tag(study_name: str, number: int) -> str:
    return f"{study_name}#{number}"


def run_exists(client: mlflow.MlflowClient, run_id: str) -> bool:
    try:
        client.get_run(run_id)
    except mlflow.exceptions.MlflowException:
        return False
    return True


def create_parent_run(
    client: mlflow.MlflowClient,
    exp_id: str,
    study: str,
    profile: str,
    tags: Mapping[str, str],
    record: Mapping[str, Any],
) -> str:
    """The study's parent run (RUNNING), with its provenance and definition."""
    run = client.create_run(
        exp_id,
        run_name=f"study-{study}-{profile}",
        tags={ROLE: "study", STUDY: study, PROFILE: profile, **tags},
    )
    run_id: str = run.info.run_id
    params = provenance_params(record)
    client.log_batch(run_id, params=[Param(k, v) for k, v in params.items()])
    client.log_text(run_id, json.dumps(dict(record), indent=2, default=str), "provenance.json")
    return run_id


def set_status(client: mlflow.MlflowClient, run_id: str, status: str) -> None:
    """RUNNING re-opens a run; FINISHED/FAILED/KILLED end it now."""
    if status == "RUNNING":
        client.update_run(run_id, status="RUNNING")
    else:
        client.set_terminated(run_id, status=status, end_time=int(time.time() * 1000))


def create_trial_run(
    client: mlflow.MlflowClient,
    exp_id: str,
    parent_run_id: str,
    run_name: str,
    tags: Mapping[str, str],
    params: Mapping[str, Any],
) -> str:
    """A RUNNING trial run nested under the study's parent run."""
    run = client.create_run(
        exp_id,
        run_name=run_name,
        tags={PARENT_RUN_ID: parent_run_id, ROLE: "trial", **tags},
    )
    run_id: str = run.info.run_id
    client.log_batch(run_id, params=[Param(k, str(v)[:6000]) for k, v in params.items()])
    return run_id


def end_trial_run(
    client: mlflow.MlflowClient,
    run_id: str,
    status: str,
    metrics: Mapping[str, float],
    tags: Mapping[str, str] | None = None,
) -> None:
    """Log a trial's final metrics and tags in one batch and end it with ``status``."""
    now = int(time.time() * 1000)
    finite = {k: float(v) for k, v in metrics.items() if v is not None and float(v) == float(v)}
    client.log_batch(
        run_id,
        metrics=[Metric(k, v, now, 0) for k, v in finite.items()],
        tags=[RunTag(k, str(v)[:5000]) for k, v in (tags or {}).items()],
    )
    set_status(client, run_id, status)


def log_results(client: mlflow.MlflowClient, run_id: str, files: Mapping[str, str], claims: Any) -> None:
    """Attach a study's result files and claim verdicts to its parent run."""
    for path in files.values():
        client.log_artifact(run_id, path, artifact_path="results")
    client.log_text(run_id, json.dumps(claims, indent=2, default=str), "results/claims.json")


def study_record(config: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """Provenance of a study's parent run."""
    return provenance(config=config, extra=extra)
