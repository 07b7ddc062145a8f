"""``workbench optuna-dashboard`` serves a real study storage on 127.0.0.1."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import optuna
import pytest

from workbench.studies.storage import open_storage


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_dashboard_lists_the_studies_of_a_journal(tmp_path: Path) -> None:
    journal = tmp_path / "studies.journal"
    study = optuna.create_study(study_name="tiny", storage=open_storage(str(journal)))
    study.optimize(lambda t: t.suggest_float("x", 0.0, 1.0) ** 2, n_trials=2)
    port = _free_port()
    cmd = [
        sys.executable,
        "-m",
        "workbench.cli",
        "optuna-dashboard",
        "--storage",
        str(journal),
        "--port",
        str(port),
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline, body = time.monotonic() + 60.0, None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies", timeout=2) as r:
                    body = json.loads(r.read())
                break
            except OSError:
                time.sleep(0.3)
        if body is None:
            proc.kill()
            pytest.fail(f"dashboard did not answer on port {port}: {proc.communicate()[0]}")
        assert [s["study_name"] for s in body["study_summaries"]] == ["tiny"]
        study_id = body["study_summaries"][0]["study_id"]
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/studies/{study_id}", timeout=5) as r:
            detail = json.loads(r.read())
        assert [t["state"] for t in detail["trials"]] == ["Complete", "Complete"]
    finally:
        proc.terminate()
        out = proc.communicate(timeout=20)[0]
    assert f"at http://127.0.0.1:{port}" in out


def test_missing_default_storage_is_a_clear_error(tmp_path: Path) -> None:
    env = {"WORKBENCH_ROOT": str(tmp_path), "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-m", "workbench.cli", "optuna-dashboard"], capture_output=True, text=True, env=env
    )
    assert done.returncode != 0
    assert "no study storage at" in done.stderr and str(tmp_path) in done.stderr
