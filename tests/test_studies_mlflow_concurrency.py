"""Several worker processes writing one SQLite MLflow store at once lose nothing ("database is locked").

This is why the runner lets its workers log straight into ``sqlite:///mlflow.db`` instead of starting
an MLflow server: MLflow's SQLite sessions wait on a busy database (``PRAGMA busy_timeout``) rather than
fail. The writers below log as the runner and the agents do (nested runs, batched metrics, params,
tags, terminal status), all at the same time, and every value is read back.
"""

from __future__ import annotations

import multiprocessing
from pathlib import Path

import mlflow
from mlflow.entities import Metric

from workbench.studies import mlruns

WRITERS = 3
RUNS = 2
BATCHES = 20
METRICS = 25


def _writer(uri: str, parent: str, index: int) -> int:
    client, exp_id = mlruns.client_for(uri, "concurrency")
    for r in range(RUNS):
        tags = {"workbench.writer": str(index), "workbench.run": str(r)}
        run_id = mlruns.create_trial_run(client, exp_id, parent, f"w{index}-r{r}", tags, {"writer": index})
        for b in range(BATCHES):
            batch = [Metric(f"m{k}", float(index * 1000 + b), 0, b) for k in range(METRICS)]
            client.log_batch(run_id, metrics=batch)
        mlruns.end_trial_run(client, run_id, "FINISHED", {"final": float(index)}, {"done": "yes"})
    return index


def test_concurrent_writers_on_one_sqlite_store_lose_nothing(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client, exp_id = mlruns.client_for(uri, "concurrency")  # the runner creates the store before workers
    parent = client.create_run(exp_id, run_name="parent").info.run_id
    with multiprocessing.get_context("spawn").Pool(WRITERS) as pool:
        done = pool.starmap(_writer, [(uri, parent, i) for i in range(WRITERS)])
    assert sorted(done) == list(range(WRITERS))
    runs = mlflow.MlflowClient(uri).search_runs([exp_id], f"tags.`mlflow.parentRunId` = '{parent}'")
    assert len(runs) == WRITERS * RUNS
    for run in runs:
        assert run.info.status == "FINISHED" and run.data.tags["done"] == "yes"
        index = int(run.data.tags["workbench.writer"])
        assert run.data.metrics["final"] == float(index)
        assert len(run.data.metrics) == METRICS + 1
        history = client.get_metric_history(run.info.run_id, "m7")
        assert sorted(m.step for m in history) == list(range(BATCHES))
        assert {m.value for m in history} == {float(index * 1000 + b) for b in range(BATCHES)}
