"""Provenance records and the MLflow set-up, on a real temporary SQLite store."""

from __future__ import annotations

import json
from pathlib import Path

import mlflow

from workbench.tracking import log_provenance, provenance, provenance_params, setup_mlflow


def test_provenance_has_the_required_fields() -> None:
    rec = provenance({"ppo": {"gamma": 0.9}}, seed=3, data_hash="abc", split={"source_ids": ["a", "b"]})
    assert rec["seed"] == 3 and rec["data_hash"] == "abc"
    assert rec["git_sha"]
    assert {"torch", "stable-baselines3", "numpy", "python"} <= set(rec["versions"])
    params = provenance_params(rec)
    assert params["cfg.ppo.gamma"] == "0.9"
    assert params["split.source_ids"] == "a,b"
    assert params["seed"] == "3"


def test_log_provenance_to_a_real_store(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp_id = setup_mlflow(uri, "t")
    assert setup_mlflow(uri, "t") == exp_id  # idempotent
    with mlflow.start_run() as run:
        log_provenance(provenance({"env": {"vehicle": "paper"}}, seed=1, data_hash="h"))
    client = mlflow.MlflowClient(uri)
    got = client.get_run(run.info.run_id)
    assert got.data.params["cfg.env.vehicle"] == "paper"
    assert got.info.artifact_uri.startswith((tmp_path / "mlartifacts").as_uri())
    local = client.download_artifacts(run.info.run_id, "provenance.json", str(tmp_path))
    assert json.loads(Path(local).read_text())["data_hash"] == "h"


def test_the_recorded_command_names_no_path_of_this_machine() -> None:
    from workbench.paths import project_root
    from workbench.tracking import command_line

    root = project_root()
    bench = str(root / "workbench" / "bench" / "__main__.py")
    assert (
        command_line(
            [bench, "leaderboard", "--dir", "/x"], ["/v/bin/python", "-m", "workbench.bench", "leaderboard"]
        )
        == "python -m workbench.bench leaderboard --dir /x"
    )
    assert command_line(["/v/bin/workbench", "report"], ["/v/bin/python", "/v/bin/workbench", "report"]) == (
        "workbench report"
    )
    script = str(root / "studies" / "x.py")
    assert command_line([script, "a"], ["python", script, "a"]) == "studies/x.py a"
    assert command_line(["/elsewhere/x.py", "a"], ["python", "/elsewhere/x.py", "a"]) == "x.py a"
