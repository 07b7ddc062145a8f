"""The README's multi-machine set-up end to end: PostgreSQL for Optuna, an MLflow server for the runs.

Two "machines" are two copies of the project's tracked files in separate folders, each with its own
``data/`` (the processed pool copied; the DP references and numba's compiled kernel copied where this
checkout has them, which saves compile and DP time and holds nothing of a study), ``WORKBENCH_ROOT``
and ``PYTHONPATH`` at its own copy, both on this venv's python. They run ``workbench study run
source_count --profile quick`` at the same time against one PostgreSQL database (Optuna) and one
``mlflow server --serve-artifacts`` whose backend store is another database of the same PostgreSQL.
source_count is the quick study in which the two machines must use each other's experts whatever the
timing: its claim order gives the first two cells (5 and 10 SDC on TDC1) one expert each, and the
fourth and fifth cells (the same experts on TDC2) go to whichever machine is free, which is the other
one for at least one of them (the machine that would take both is busy training the 20-SDC expert of
the third cell).

Nothing is mocked: the experts and students are the real agents (the profile's budget, networks shrunk
by ``--set`` as in ``test_studies_e2e.py``), the artifacts go over HTTP to the server's artifact
folder, and neither copy has a local MLflow store.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import mlflow
import pytest
from _prereq import require
from conftest import free_port
from optuna.trial import TrialState
from test_studies_e2e import TINY
from test_studies_runner import _assert_grid_exactly_once

from workbench.baselines.dp import cache_dir as dp_cache_dir
from workbench.paths import processed_dir
from workbench.studies import RunSpec, load_definition, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.tags import REGISTRY_RUN_ID

SOURCE = Path(__file__).resolve().parents[1]
KERNEL_CACHE = SOURCE / "workbench" / "powertrain" / "__pycache__"  # numba's compiled kernel
STUDY = "source_count"
SERVER_START_S = 300.0  # the first start creates the MLflow schema (alembic migrations); slow under load
STUDY_TIMEOUT_S = 900.0
MLFLOW = Path(sys.executable).with_name("mlflow")

pytestmark = [
    pytest.mark.slow,
    pytest.mark.realdata,
    pytest.mark.usefixtures("_tools"),
]


@pytest.fixture
def _tools() -> None:
    """The machines run MLflow's server (installed with the venv) and copy git's tracked files."""
    require(MLFLOW.exists(), f"no mlflow executable next to {sys.executable}")
    require(shutil.which("git") is not None, "git is needed to list the tracked files")


def _machine(root: Path) -> Path:
    """A copy of the project's tracked files (as in the worktree) plus its own processed data."""
    listed = subprocess.run(
        ["git", "-C", str(SOURCE), "ls-files", "-z"], capture_output=True, check=True
    ).stdout.decode()
    for rel in filter(None, listed.split("\0")):
        src = SOURCE / rel
        if src.is_file():  # tracked files deleted in the worktree are not copied
            dst = root / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst)
    shutil.copytree(processed_dir(), root / "data" / "processed")
    for cache, rel in ((dp_cache_dir(), "data/cache/dp"), (KERNEL_CACHE, "workbench/powertrain/__pycache__")):
        if cache.is_dir():  # compile and DP time only: copy2 keeps the mtimes numba's cache checks
            shutil.copytree(cache, root / rel, dirs_exist_ok=True)
    return root


def _create_databases(postgres_url: str, *names: str) -> dict[str, str]:
    """Create databases ``names`` on the fixture's server; their URLs by name (``postgresql+psycopg2``:
    MLflow's server would pick the ``psycopg`` 3 driver for a bare ``postgresql://``)."""
    import psycopg2  # a dev dependency (pyproject.toml)
    from sqlalchemy.engine import make_url

    url = make_url(postgres_url)
    conn = psycopg2.connect(host=url.host, port=url.port, user=url.username, dbname=url.database)
    conn.autocommit = True  # CREATE DATABASE cannot run inside a transaction
    with conn.cursor() as cur:
        for name in names:
            cur.execute(f"CREATE DATABASE {name}")
    conn.close()
    return {name: str(url.set(database=name)) for name in names}


def _stop(proc: subprocess.Popen[Any]) -> None:
    """SIGTERM the process group this test started (the server and its workers), SIGKILL if it lingers."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@contextmanager
def _mlflow_server(backend_uri: str, artifacts: Path, log: Path) -> Iterator[str]:
    """``mlflow server --serve-artifacts`` on 127.0.0.1 and a free port; yields its URL once healthy."""
    port = free_port()
    cmd = [
        str(MLFLOW),
        "server",
        "--backend-store-uri",
        backend_uri,
        "--serve-artifacts",
        "--artifacts-destination",
        str(artifacts),
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--workers",
        "1",
    ]
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}  # no GenAI job workers
    with log.open("wb") as out:
        proc = subprocess.Popen(
            cmd, cwd=log.parent, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + SERVER_START_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"mlflow server exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"{url}/health", timeout=2) as resp:
                    if resp.status == 200:
                        break
            except (urllib.error.URLError, OSError):
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"mlflow server not healthy after {SERVER_START_S} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.5)
        yield url
    finally:
        _stop(proc)


def _overrides(tracking_uri: str) -> tuple[str, ...]:
    return (f"tracking.mlflow_uri={tracking_uri}", *TINY)


def _study_command(storage_url: str, tracking_uri: str) -> list[str]:
    """The README's per-machine command (one worker per machine here: two machines on two cores)."""
    sets = [arg for o in _overrides(tracking_uri) for arg in ("--set", o)]
    return [
        sys.executable,
        "-m",
        "workbench",
        "study",
        "run",
        STUDY,
        "--profile",
        "quick",
        "--storage",
        storage_url,
        *sets,
        "--workers",
        "1",
        "--no-progress",
    ]


def _holding_a_cell(storage: Any, pids: set[int], procs: list[subprocess.Popen[bytes]], until: float) -> int:
    """Wait until one of ``pids`` has a RUNNING trial with its pid recorded (it took a cell); that pid."""
    while True:
        for study in storage.get_all_studies():
            running = storage.get_all_trials(study._study_id, deepcopy=False, states=(TrialState.RUNNING,))
            held = [int(t.user_attrs[st.PID]) for t in running if st.PID in t.user_attrs]
            if found := [pid for pid in held if pid in pids]:
                return found[0]
        for proc in procs:
            assert proc.poll() is None, f"machine {proc.pid} exited ({proc.returncode}) early"
        assert time.monotonic() < until, f"none of {sorted(pids)} took a cell in time"
        time.sleep(0.2)


def _both_take_a_cell(storage_url: str, procs: list[subprocess.Popen[bytes]], deadline: float) -> None:
    """Force both machines to run cells: the first to hold one is stopped (SIGSTOP) until the other
    holds one too, then continued. The machines start together, so the stop is short; it must stay
    below ``st.GRACE_S``, after which the other machine would take the silent one for dead."""
    storage = st.open_storage(storage_url)
    pids = {proc.pid for proc in procs}
    first = _holding_a_cell(storage, pids, procs, deadline)
    os.kill(first, signal.SIGSTOP)
    try:
        _holding_a_cell(storage, pids - {first}, procs, min(deadline, time.monotonic() + st.GRACE_S / 2))
    finally:
        os.kill(first, signal.SIGCONT)


def _run_machines(machines: list[Path], cmd: list[str], storage_url: str) -> list[int]:
    """Start ``cmd`` in every machine's copy at once, make both take a cell, wait for all; their pids."""
    st.open_storage(storage_url)  # the schema exists before the machines and this test read it
    procs: list[subprocess.Popen[bytes]] = []
    for root in machines:
        env = {k: v for k, v in os.environ.items() if not k.startswith("MLFLOW_")}
        env.update(PYTHONPATH=str(root), WORKBENCH_ROOT=str(root))
        with (root / "study.log").open("wb") as out:
            procs.append(subprocess.Popen(cmd, cwd=root, env=env, stdout=out, stderr=subprocess.STDOUT))
    try:
        deadline = time.monotonic() + STUDY_TIMEOUT_S
        _both_take_a_cell(storage_url, procs, deadline)
        for proc in procs:
            proc.wait(timeout=max(1.0, deadline - time.monotonic()))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    summarised = 0
    for root, proc in zip(machines, procs, strict=True):
        log = (root / "study.log").read_text()
        assert proc.returncode == 0, f"{root.name} exited with {proc.returncode}:\n{log[-4000:]}"
        # the last machine to finish summarises; one that ran out of cells first says who still runs
        summarised += "6/6 done (0 failed)" in log and "results in" in log
        assert "results in" in log or "1 still running on other workers" in log, log[-2000:]
    assert summarised >= 1
    return [proc.pid for proc in procs]


def test_two_machines_share_a_study_through_postgresql_and_an_mlflow_server(
    postgres_url: str, tmp_path: Path
) -> None:
    urls = _create_databases(postgres_url, "optuna", "mlflow")
    machines = [_machine(tmp_path / name) for name in ("a", "b")]
    (tmp_path / "server").mkdir()
    artifacts = tmp_path / "server" / "artifacts"
    with _mlflow_server(urls["mlflow"], artifacts, tmp_path / "server" / "server.log") as tracking:
        pids = _run_machines(machines, _study_command(urls["optuna"], tracking), urls["optuna"])
        copy_of = dict(zip(pids, machines, strict=True))
        spec = RunSpec(
            definition=load_definition(STUDY),
            profile="quick",
            storage_url=urls["optuna"],
            overrides=_overrides(tracking),
        )

        # every cell exactly once (one COMPLETE trial each, trial runs FINISHED, nothing RUNNING)
        _assert_grid_exactly_once(spec)
        study = runner.load_study(spec)
        done = study.get_trials(states=(TrialState.COMPLETE,))
        assert len(done) == 6 and len({t.user_attrs[st.SLOT] for t in done}) == 6
        assert {t.user_attrs[st.PID] for t in done} == set(pids)  # both machines ran cells

        # each expert trained once, by one machine, in one of its cells
        reg = ex.registry(st.open_storage(urls["optuna"]))
        experts = reg.get_trials(states=(TrialState.COMPLETE,))
        assert len(experts) == 3 and len({t.user_attrs[st.SLOT] for t in experts}) == 3
        trained_by = {str(t.user_attrs[REGISTRY_RUN_ID]): int(t.user_attrs[st.PID]) for t in experts}
        trained_in = [
            (t.user_attrs[runner.INFO]["expert_run_id"], t.user_attrs[st.PID])
            for t in done
            if t.user_attrs[runner.INFO]["expert_trained_here"]
        ]
        assert sorted(trained_in) == sorted(trained_by.items())

        # the cells whose expert the other machine trained: their students start from that expert's run
        client = mlflow.MlflowClient(tracking)
        crossed = []
        for t in done:
            info, pid = t.user_attrs[runner.INFO], t.user_attrs[st.PID]
            expert_id = info["expert_run_id"]
            student = client.get_run(info["student_run_id"])
            assert student.data.tags["workbench.expert_run_id"] == expert_id
            assert student.data.params["from_run_id"] == expert_id
            if trained_by[expert_id] != pid:
                crossed.append((pid, expert_id))
        assert crossed, "no machine used an expert trained by the other one"

        # the experts' models were served over HTTP: they live only in the server's artifact folder,
        # and the server's access log (uvicorn's) shows at least one download per cell that used one
        served = (tmp_path / "server" / "server.log").read_text()
        for pid, expert_id in crossed:
            run = client.get_run(expert_id)
            assert run.info.artifact_uri.startswith("mlflow-artifacts:"), run.info.artifact_uri
            stored = list(artifacts.rglob(f"{expert_id}/artifacts/model/model.zip"))
            assert len(stored) == 1, f"expert {expert_id}'s model is not in the server's artifact folder"
            user = copy_of[pid]
            assert not list(user.rglob(f"*{expert_id}*")), f"{user.name} holds a local copy of {expert_id}"
            path = f"/api/2.0/mlflow-artifacts/artifacts/{run.info.experiment_id}/{expert_id}/artifacts"
            gets = served.count(f'"GET {path}/model/model.zip HTTP')
            cells = sum(t.user_attrs[runner.INFO]["expert_run_id"] == expert_id for t in done)
            assert gets >= cells, f"expert {expert_id}: {gets} downloads through the server, {cells} cells"
        for root in machines:
            for local in ("mlflow.db", "mlartifacts", "mlruns"):
                assert not (root / local).exists(), f"{root.name} has a local {local}"

        # nothing left RUNNING anywhere in the server's store, and the study's parent run finished
        exps = [e.experiment_id for e in client.search_experiments()]
        runs = client.search_runs(exps, max_results=5000)
        assert runs and not [r.info.run_id for r in runs if r.info.status == "RUNNING"]
        parents = [r for r in runs if r.data.tags.get("workbench.role") == "study"]
        assert [r.info.status for r in parents] == ["FINISHED"]
        assert Counter(r.data.tags.get("workbench.role") for r in runs)["expert"] == 3
