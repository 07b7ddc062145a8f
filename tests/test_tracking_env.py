"""MLflow conventions on real SQLite stores: ``MLFLOW_TRACKING_URI`` / ``MLFLOW_EXPERIMENT_NAME`` as a
config layer (defaults < environment < --config < --set), and no credential in any param, tag or artifact.

Every store is a copy of one empty MLflow SQLite database made once per module (creating the schema is
the slow part of a fresh store); the copies are real stores written and read by MLflow.
"""

from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

import mlflow
import numpy as np
import pytest
from mlflow import MlflowClient
from mlflow.entities import Run
from typer.testing import CliRunner

from workbench.baselines import dp as dp_module
from workbench.cli import app
from workbench.config import load_config, to_dict
from workbench.paths import data_dir
from workbench.tracking import log_provenance, provenance, setup_mlflow

SECRET = "s3cret"
STORAGE = f"postgresql://user:{SECRET}@127.0.0.1/optuna"


@pytest.fixture(scope="module")
def empty_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An MLflow SQLite database with its schema and nothing else, to copy from."""
    db = tmp_path_factory.mktemp("template") / "empty.db"
    MlflowClient(f"sqlite:///{db}").search_experiments()
    return db


def _new_store(empty_store: Path, db: Path) -> str:
    shutil.copyfile(empty_store, db)
    return f"sqlite:///{db}"


def _runs(db: Path) -> list[Run]:
    """Every run of every experiment in the SQLite store ``db`` (which must exist: MLflow would create it)."""
    assert db.exists(), db
    client = MlflowClient(f"sqlite:///{db}")
    return list(client.search_runs([e.experiment_id for e in client.search_experiments()]))


def _experiment_of(db: Path, run: Run) -> str:
    return str(MlflowClient(f"sqlite:///{db}").get_experiment(run.info.experiment_id).name)


def test_setup_mlflow_leaves_the_environment_as_the_user_set_it(
    empty_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # mlflow.set_tracking_uri exports MLFLOW_TRACKING_URI; read as a config layer, that would make the
    # store of one config the "environment" store of every later config of the process.
    uri = _new_store(empty_store, tmp_path / "a.db")
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    setup_mlflow(uri, "t")
    assert "MLFLOW_TRACKING_URI" not in os.environ
    assert mlflow.get_tracking_uri() == uri  # the fluent API still points at the store
    monkeypatch.setenv("MLFLOW_TRACKING_URI", "sqlite:////elsewhere.db")
    setup_mlflow(_new_store(empty_store, tmp_path / "b.db"), "t")
    assert os.environ["MLFLOW_TRACKING_URI"] == "sqlite:////elsewhere.db"


@pytest.mark.realdata
def test_tracking_uri_and_experiment_precedence_on_real_stores(
    empty_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path / "dp-cache")
    root = tmp_path / "root"  # the project root of the runs: its default store is root/mlflow.db
    root.mkdir()
    (root / "data").symlink_to(data_dir())
    a, b, c = tmp_path / "a.db", tmp_path / "b.db", tmp_path / "c.db"
    env = {
        "WORKBENCH_ROOT": str(root),
        "MLFLOW_TRACKING_URI": _new_store(empty_store, a),
        "MLFLOW_EXPERIMENT_NAME": "env-exp",
    }
    config = tmp_path / "c.toml"
    config.write_text(f'[tracking]\nmlflow_uri = "{_new_store(empty_store, b)}"\nexperiment = "file-exp"\n')
    cheap = ["baseline", "all", "--cycles", "us06", "--baselines", "rule", "--json"]
    cheap += ["--soc-step", "0.02", "--torque-step", "23"]

    def log(*args: str) -> None:
        result = CliRunner().invoke(app, [*cheap, *args], env=env)
        assert result.exit_code == 0, result.output

    log()  # the environment beats the default
    assert not (root / "mlflow.db").exists()
    (run,) = _runs(a)
    assert _experiment_of(a, run) == "env-exp"
    assert run.data.params["cfg.tracking.mlflow_uri"] == env["MLFLOW_TRACKING_URI"]
    assert run.data.params["cfg.tracking.experiment"] == "env-exp"

    log("--config", str(config))  # the file beats the environment
    assert len(_runs(a)) == 1
    (run,) = _runs(b)
    assert _experiment_of(b, run) == "file-exp"

    log("--config", str(config), "--set", f"tracking.mlflow_uri={_new_store(empty_store, c)}")  # --set wins
    assert len(_runs(a)) == 1 and len(_runs(b)) == 1
    (run,) = _runs(c)
    assert _experiment_of(c, run) == "file-exp"  # --set named only the store
    assert not (root / "mlflow.db").exists()


def _everything_written(client: MlflowClient, run: Run, into: Path) -> bytes:
    """A run's params, tags and the bytes of every artifact, as one blob to search."""
    parts = [f"{k}={v}".encode() for k, v in {**run.data.params, **run.data.tags}.items()]
    pending = [""]
    while pending:
        for item in client.list_artifacts(run.info.run_id, pending.pop() or None):
            if item.is_dir:
                pending.append(item.path)
            else:
                local = client.download_artifacts(run.info.run_id, item.path, str(into))
                parts.append(Path(local).read_bytes())
    return b"\n".join(parts)


def test_no_credential_reaches_params_tags_or_artifacts(
    empty_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from workbench.baselines.dp import DpGrid
    from workbench.baselines.suite import log_run, run_baseline
    from workbench.cycles import Cycle
    from workbench.studies import mlruns
    from workbench.studies import storage as st

    # Runs are logged to a real SQLite store; the credentials come where a user puts them: the config's
    # tracking URI (a PostgreSQL store, as written into each run's config) and the command line.
    uri = _new_store(empty_store, tmp_path / "store.db")
    cfg = load_config(
        None,
        [f"tracking.mlflow_uri=postgresql://user:{SECRET}@127.0.0.1/x", "data.dataset=no-such-dataset"],
        environ={},
    )
    command = ["workbench", "study", "run", "source_count", "--storage", STORAGE]
    command += ["--set", f"tracking.mlflow_uri=http://user:{SECRET}@mlflow-host:5000"]
    monkeypatch.setattr(sys, "argv", command)
    exp_id = setup_mlflow(uri, "redact")
    speed = np.r_[np.linspace(0.0, 15.0, 30), np.full(30, 15.0), np.linspace(15.0, 0.0, 30)]
    log_run(run_baseline("rule", Cycle.from_speed("synthetic", speed), cfg.env), cfg, DpGrid(), exp_id)
    client = MlflowClient(uri)
    record = mlruns.study_record({"config": to_dict(cfg)}, {"storage": st.storage_id(STORAGE)})
    mlruns.create_parent_run(client, exp_id, "source_count", "quick", {}, record)
    with mlflow.start_run(experiment_id=exp_id):
        log_provenance(provenance(to_dict(cfg), seed=0))

    runs = client.search_runs([exp_id])
    assert len(runs) == 3
    for run in runs:
        written = _everything_written(client, run, tmp_path / run.info.run_id)
        assert SECRET.encode() not in written, run.info.run_name
        assert b"postgresql://user:***@127.0.0.1/x" in written  # the config, masked, not dropped
        assert b"--storage postgresql://user:***@127.0.0.1/optuna" in written  # provenance.json's command
        logged = {v for k, v in run.data.params.items() if k.endswith("tracking.mlflow_uri")}
        assert logged == {"postgresql://user:***@127.0.0.1/x"}  # cfg.tracking.* or a study's cfg.config.*
