"""The user-facing commands and options not exercised elsewhere, each run as the user runs it (tiny
budgets, real stores): the servers (``ui``, ``figures serve``) are started on a free port, asked for a
page over HTTP and stopped; ``data fetch`` runs against the fetched data (nothing is downloaded).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import mlflow
import optuna
import pytest
from conftest import free_port
from optuna.trial import TrialState
from test_studies_e2e import TINY
from typer.testing import CliRunner

from workbench.cli import app
from workbench.data.fetch import MARKER, fetched_root
from workbench.paths import project_root
from workbench.studies import storage as st

ROOT = project_root()
SERVER_START_S = 300.0  # bounds a hang only: a server answers in seconds, in a minute or two under load
cli = CliRunner()


@contextmanager
def _serving(argv: list[str], port: int, path: str, log: Path) -> Iterator[str]:
    """Start ``python -m workbench <argv>`` in its own session, wait until ``GET path`` answers 200 and
    yield the body; SIGINT (Ctrl-C) the session afterwards, SIGKILL if it lingers."""
    with log.open("wb") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "workbench", *argv],
            cwd=ROOT,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    try:
        deadline = time.monotonic() + SERVER_START_S
        while True:
            assert proc.poll() is None, f"{argv[0]} exited with {proc.returncode}:\n{log.read_text()[-3000:]}"
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=5) as resp:
                    if resp.status == 200:
                        yield resp.read().decode("utf-8", "replace")
                        break
            except OSError:
                pass
            assert time.monotonic() < deadline, f"nothing answered on port {port}:\n{log.read_text()[-3000:]}"
            time.sleep(0.5)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


def test_figures_serve_serves_the_dashboards_folder_and_stops_on_ctrl_c(tmp_path: Path) -> None:
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("<html><body>the workbench's dashboards</body></html>")
    port, log = free_port(), tmp_path / "serve.log"
    with _serving(["figures", "serve", "--port", str(port), "--root", str(site)], port, "/", log) as body:
        assert "the workbench's dashboards" in body
    text = log.read_text()
    assert f"dashboards at http://127.0.0.1:{port}/" in text and "stopped" in text


def test_figures_serve_without_an_index_names_what_to_run(tmp_path: Path) -> None:
    res = cli.invoke(app, ["figures", "serve", "--root", str(tmp_path)])
    assert res.exit_code != 0 and "index.html does not exist: run `make figures` first" in res.output


def test_ui_serves_the_configured_store(tmp_path: Path) -> None:
    """``workbench ui`` serves the MLflow UI of ``tracking.mlflow_uri``: its REST API lists the store's
    experiment."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    mlflow.MlflowClient(uri).create_experiment("ui-check")
    port, log = free_port(), tmp_path / "ui.log"
    argv = ["ui", "--port", str(port), "--set", f"tracking.mlflow_uri={uri}"]
    search = "/ajax-api/2.0/mlflow/experiments/search?max_results=10"
    with _serving(argv, port, search, log) as body:
        names = {e["name"] for e in json.loads(body)["experiments"]}
        assert "ui-check" in names, body
    assert f"at http://127.0.0.1:{port}" in log.read_text()


@pytest.mark.realdata
def test_figures_build_writes_the_study_pages_and_the_index(tmp_path: Path) -> None:
    from test_figures_tracked import make_store

    make_store(tmp_path)
    out = tmp_path / "dash"
    sets = [
        "--set",
        f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
        "--set",
        "tracking.experiment=fixture",
    ]
    res = cli.invoke(app, ["figures", "build", "--study", "source_count", "--out", str(out), *sets, "--json"])
    assert res.exit_code == 0, res.output
    report = json.loads(res.stdout)
    assert [s[0] for s in report["sections"]] == ["dataset", "source_count-quick"], report
    assert (out / "index.html").is_file() and (out / "source_count-quick" / "index.html").is_file()
    assert "source_count-quick/index.html" in (out / "index.html").read_text()
    res = cli.invoke(app, ["figures", "build", "--study", "nope", "--out", str(out), *sets])
    assert res.exit_code == 2 and "--study 'nope': no figures for it" in res.output


@pytest.mark.realdata
def test_data_fetch_on_fetched_data_downloads_nothing() -> None:
    """The fetched folder's marker still matches every file, so the command checks and downloads nothing
    (the download itself: tests/test_data_fetch.py, and the pin against the registry's wheel)."""
    assert (fetched_root() / MARKER).is_file(), f"no {MARKER} in {fetched_root()}: run `workbench data fetch`"
    before = (fetched_root() / MARKER).stat().st_mtime_ns
    res = cli.invoke(app, ["data", "fetch"])
    assert res.exit_code == 0, res.output
    assert "already present: " in res.output and "(hashes verified)" in res.output, res.output
    n_files = int(res.output.split("already present: ")[1].split()[0])
    files = json.loads((fetched_root() / MARKER).read_text())["files"]
    assert n_files == len(files) and "cert/udds.csv" in files
    assert (fetched_root() / MARKER).stat().st_mtime_ns == before


@pytest.mark.realdata
def test_data_select_size_sets_the_pool_size(tmp_path: Path) -> None:
    small, default = tmp_path / "small.json", tmp_path / "default.json"
    res = cli.invoke(app, ["data", "select", "--size", "8", "--out", str(small), "--json"])
    assert res.exit_code == 0, res.output
    assert len(json.loads(small.read_text())["cycle_ids"]) == 8
    assert cli.invoke(app, ["data", "select", "--out", str(default)]).exit_code == 0
    assert len(json.loads(default.read_text())["cycle_ids"]) == 22  # the default size
    committed = json.loads((ROOT / "data" / "pool.json").read_text())
    assert json.loads(default.read_text()) == committed  # the default selection is the committed pool
    res = cli.invoke(app, ["data", "select", "--size", "2", "--out", str(tmp_path / "tiny.json")])
    assert res.exit_code != 0 and "pool size 2 is too small" in res.output


def _project_copy(root: Path) -> Path:
    """A project root with the committed data manifests and the ingested datasets (linked)."""
    (root / "data").mkdir(parents=True)
    for name in ("pool.json", "leaderboard_held_out.json"):
        (root / "data" / name).write_text((ROOT / "data" / name).read_text())
    (root / "data" / "processed").symlink_to((ROOT / "data" / "processed").resolve())
    return root


@pytest.mark.realdata
def test_leaderboard_select_held_out_writes_the_committed_manifest(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = _project_copy(tmp_path / "project")
    written = root / "data" / "leaderboard_held_out.json"
    written.write_text("{}")
    monkeypatch.setenv("WORKBENCH_ROOT", str(root))
    res = cli.invoke(app, ["leaderboard", "--select-held-out"])
    assert res.exit_code == 0, res.output
    assert "wrote" in res.output and json.loads(written.read_text()) == json.loads(
        (ROOT / "data" / "leaderboard_held_out.json").read_text()
    )


@pytest.mark.realdata
def test_leaderboard_no_page_writes_no_page_and_workers_are_checked_against_the_cores(tmp_path: Path) -> None:
    """Read-only (``--no-train``): ``--page DIR`` is where the page goes, ``--no-page`` writes none;
    ``--workers`` above the core count is warned about."""
    journal = str(tmp_path / "journal.log")
    sets = ["--set", f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}"]
    common = ["leaderboard", "--profile", "quick", "--storage", journal, "--no-train", "--no-png", *sets]
    common += ["--results-dir", str(tmp_path / "results")]
    page, none = tmp_path / "page", tmp_path / "no-page"
    cores = os.cpu_count() or 1
    res = cli.invoke(app, [*common, "--page", str(page), "--workers", str(cores + 1)])
    assert res.exit_code == 0, res.output
    assert (page / "index.html").is_file()
    assert f"warning: {cores + 1} workers on {cores} cores" in res.output
    res = cli.invoke(app, [*common, "--page", str(none), "--no-page", "--workers", "1"])
    assert res.exit_code == 0, res.output
    assert not none.exists() and "warning" not in res.output


TINY_STUDY = """
name = "cli_tiny"
title = "one scratch cell on {target}"
kind = "transfer"
metric = "total_reward"

[design]
n_source = [5]
include_targets = [true]
init = ["scratch"]
target = ["{target}"]

[profiles.quick]
seeds = 1
expert_steps = 64
student_episodes = 1

[profiles.paper]
seeds = 1
expert_steps = 64
student_episodes = 1
"""


def _study(tmp_path: Path, target: str) -> Path:
    path = tmp_path / f"cli_tiny_{target.replace('-', '_')}.toml"
    path.write_text(TINY_STUDY.format(target=target))
    return path


@pytest.mark.slow
@pytest.mark.realdata
def test_study_run_study_name_and_config_reach_the_run(tmp_path: Path) -> None:
    """``--study-name`` names the Optuna study; ``--config`` is the config file the trial trains with."""
    config = tmp_path / "tiny.toml"
    config.write_text("[ppo]\ngamma = 0.95\n")
    storage = str(tmp_path / "journal.log")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sets = [x for s in (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=cli") for x in ("--set", s)]
    argv = ["study", "run", str(_study(tmp_path, "TDC2")), "--profile", "quick", "--storage", storage]
    argv += ["--config", str(config), "--study-name", "my-name", "--results-dir", str(tmp_path / "r"), *sets]
    res = cli.invoke(app, [*argv, "--no-progress"])
    assert res.exit_code == 0, res.output
    assert "my-name: 1/1 done (0 failed)" in res.output
    study = optuna.load_study(study_name="my-name", storage=st.open_storage(storage))
    (trial,) = study.get_trials(states=(TrialState.COMPLETE,))
    client = mlflow.MlflowClient(uri)
    student = client.get_run(trial.user_attrs["workbench.info"]["student_run_id"])
    assert float(student.data.params["cfg.ppo.gamma"]) == 0.95  # the file's value, not the default 0.9


@pytest.mark.realdata
def test_study_run_retry_failed_runs_a_failed_cell_again(tmp_path: Path) -> None:
    """A cell that fails (its target is no cycle) is recorded; a plain resume leaves it, and
    ``--retry-failed`` runs it again (a second failed trial of the slot)."""
    storage = str(tmp_path / "journal.log")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sets = [x for s in (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=cli") for x in ("--set", s)]
    argv = [
        "study",
        "run",
        str(_study(tmp_path, "no-such-cycle")),
        "--profile",
        "quick",
        "--storage",
        storage,
    ]
    argv += ["--results-dir", str(tmp_path / "r"), "--no-progress", *sets]

    def failed() -> int:
        study = optuna.load_study(study_name="cli_tiny-quick", storage=st.open_storage(storage))
        return sum(st.status_of(t) == "failed" for t in study.get_trials())

    first = cli.invoke(app, argv)
    assert "cli_tiny-quick: 1/1 done (1 failed)" in first.output, first.output
    assert "DataError: unknown cycle id 'no-such-cycle'" in first.output and failed() == 1
    resumed = cli.invoke(app, argv)
    assert "1/1 done (1 failed)" in resumed.output and failed() == 1  # a resume keeps the recorded failure
    again = cli.invoke(app, [*argv, "--retry-failed"])
    assert "1/1 done (1 failed)" in again.output and failed() == 2, again.output
