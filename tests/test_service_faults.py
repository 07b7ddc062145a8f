"""Faults of the shared services: a bounded, visible wait, one masked line past it, nothing left RUNNING,
and the lost work run again by the same command.

The services are real and started here (:mod:`_services`): a throw-away PostgreSQL for the Optuna
storage and ``mlflow server`` for the runs, stopped and killed at a deterministic point of a study (a
hook in the fake trial function, no sleeps). The study is the fake grid of ``test_studies_runner``
(8 cells, 4 shared experts, no training) run by ``tests/_services.py``, which goes through the CLI's
entry guard and ``study run``'s report, so the lines and exit codes are the command's. The unreachable
stores are tried with the real ``workbench study run``. Every byte of every output is read for the
password ``secretpw``; the wait windows are a few seconds (``tracking.service_wait_s``).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mlflow
import pytest
from _services import MlflowServer, Postgres, spec_from, wait_for_file, wait_for_text
from conftest import free_port
from optuna.trial import TrialState
from test_studies_runner import _assert_grid_exactly_once
from typer.testing import CliRunner

from workbench import outage
from workbench.cli import app
from workbench.studies import experts as ex
from workbench.studies import runner
from workbench.studies import storage as st

SECRET = "secretpw"
DRIVER = Path(__file__).resolve().parent / "_services.py"
ROOT = Path(__file__).resolve().parents[1]
RUN_TIMEOUT_S = 600.0

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def postgres() -> Iterator[Postgres]:
    server = Postgres()
    try:
        yield server
    finally:
        server.close()


@pytest.fixture(scope="module")
def mlflow_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[MlflowServer]:
    """One server for the module (a start takes a while); each test has its own experiment on it."""
    server = MlflowServer(tmp_path_factory.mktemp("server"))
    try:
        yield server
    finally:
        server.close()


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("MLFLOW_", "WB_FAULT"))}
    env.update(PYTHONPATH=str(ROOT), WORKBENCH_ROOT=str(ROOT), **extra)
    return env


class Driver:
    """The fake study of ``_services`` on given stores, run in a subprocess with its output in a file."""

    def __init__(self, tmp_path: Path, storage: str, tracking: str, wait_s: float) -> None:
        self.tmp = tmp_path
        self.description = {
            "storage": storage,
            "tracking": tracking,
            "wait_s": wait_s,
            "results": str(tmp_path / "results"),
            "experiment": tmp_path.name,
        }
        self.runs = 0
        self.flag, self.go = tmp_path / "fault.flag", tmp_path / "fault.go"

    def spec(self) -> Any:
        return spec_from(self.description)

    def start(self, hook: str | None = None, **options: Any) -> tuple[subprocess.Popen[bytes], Path]:
        self.runs += 1
        path = self.tmp / f"spec-{self.runs}.json"
        path.write_text(json.dumps({**self.description, **options}))
        log = self.tmp / f"run-{self.runs}.log"
        extra = {} if hook is None else {"WB_FAULT_HOOK": hook, "WB_FAULT_FLAG": str(self.flag)}
        extra.update({"WB_FAULT_GO": str(self.go)} if hook else {})
        extra.update({k: str(v) for k, v in options.pop("env", {}).items()})
        with log.open("wb") as out:
            proc = subprocess.Popen(
                [sys.executable, str(DRIVER), str(path)],
                cwd=self.tmp,
                env=_env(**extra),
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        return proc, log

    def run(self, **options: Any) -> tuple[int, str]:
        proc, log = self.start(**options)
        return finish(proc, log)


def finish(proc: subprocess.Popen[bytes], log: Path) -> tuple[int, str]:
    """Wait for ``proc``; its exit code and output, after checking no byte of it holds the password."""
    try:
        proc.wait(timeout=RUN_TIMEOUT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    raw = log.read_bytes()
    assert SECRET.encode() not in raw, raw.decode(errors="replace")[-3000:]
    return proc.returncode, raw.decode(errors="replace")


def _nothing_running(spec: Any) -> None:
    """No RUNNING trial in the study or the expert registry (the runs are checked by the grid check)."""
    storage = st.open_storage(spec.storage_url)
    study = runner.load_study(spec, storage)
    assert not study.get_trials(states=(TrialState.RUNNING,))
    assert not ex.registry(storage).get_trials(states=(TrialState.RUNNING,))


def _running_runs(tracking: str) -> list[str]:
    client = mlflow.MlflowClient(tracking)
    exps = [e.experiment_id for e in client.search_experiments()]
    return [r.info.run_id for r in client.search_runs(exps, max_results=5000) if r.info.status == "RUNNING"]


def _one_error_line(output: str, starts: str) -> str:
    errors = [line for line in output.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, output[-3000:]
    assert errors[0].startswith(f"error: {starts}"), errors[0]
    assert "Traceback" not in output and "invalid data" not in output, output[-3000:]
    return errors[0]


def test_a_server_back_within_the_window_is_waited_for_visibly(
    mlflow_server: MlflowServer, tmp_path: Path
) -> None:
    tracking = mlflow_server.url(password=SECRET)
    driver = Driver(tmp_path, str(tmp_path / "journal.log"), tracking, wait_s=240)
    proc, log = driver.start(hook="cell")
    wait_for_file(driver.flag, proc=proc)
    mlflow_server.kill()
    driver.go.write_text("go")
    masked = f"http://u:***@127.0.0.1:{mlflow_server.port}"
    wait_for_text(log, f"waiting for the tracking server at {masked}", proc)
    mlflow_server.start()
    code, output = finish(proc, log)
    assert code == 0, output[-3000:]
    assert f"the tracking server at {masked} is back after" in output
    assert output.count("waiting for the tracking server") == 1  # one line per outage, not per call
    assert "8/8 done (0 failed)" in output
    _assert_grid_exactly_once(driver.spec())
    _nothing_running(driver.spec())


def test_a_server_gone_past_the_window_stops_with_one_line_and_the_rerun_completes(
    mlflow_server: MlflowServer, tmp_path: Path
) -> None:
    tracking = mlflow_server.url(password=SECRET)
    driver = Driver(tmp_path, str(tmp_path / "journal.log"), tracking, wait_s=2)
    proc, log = driver.start(hook="cell")
    wait_for_file(driver.flag, proc=proc)
    mlflow_server.kill()
    driver.go.write_text("go")
    code, output = finish(proc, log)
    assert code == outage.EXIT_CODE, output[-3000:]
    line = _one_error_line(
        output, f"tracking server unreachable at http://u:***@127.0.0.1:{mlflow_server.port}"
    )
    assert "check that the MLflow server runs" in line and "run the same command again" in line
    # the storage answered: the lost cell is closed as an outage (not a failure), so it is no held slot
    study = runner.load_study(driver.spec())
    lost = [t for t in study.get_trials() if t.user_attrs.get(st.STATUS) == "outage"]
    assert len(lost) == 1 and lost[0].state == TrialState.FAIL
    assert not study.get_trials(states=(TrialState.RUNNING,))

    mlflow_server.start()
    code, output = driver.run()  # the same command, no flag
    assert code == 0, output[-3000:]
    assert "8/8 done (0 failed)" in output
    _assert_grid_exactly_once(driver.spec())  # the lost cell ran again; its run left RUNNING was closed
    _nothing_running(driver.spec())


def test_postgresql_stopped_at_a_registry_write_leaves_nothing_it_could_close_running(
    postgres: Postgres, tmp_path: Path
) -> None:
    postgres.create("registry_write")
    storage = postgres.url("registry_write", password=SECRET)
    tracking = f"sqlite:///{tmp_path / 'mlflow.db'}"
    driver = Driver(tmp_path, storage, tracking, wait_s=2)
    proc, log = driver.start(hook="expert")
    wait_for_file(driver.flag, proc=proc)
    postgres.stop()
    try:
        driver.go.write_text("go")
        code, output = finish(proc, log)
    finally:
        postgres.start()
    assert code == outage.EXIT_CODE, output[-3000:]
    masked = f"postgresql+psycopg2://postgres:***@127.0.0.1:{postgres.port}/registry_write"
    assert f"waiting for the study storage at {masked}" in output
    _one_error_line(output, f"study storage unreachable at {masked}")
    # the tracking store answered: the cell's run, the expert's run and the study's run are all ended
    assert _running_runs(tracking) == []

    code, output = driver.run()  # the same command repairs the trial and the registry entry
    assert code == 0, output[-3000:]
    assert "8/8 done (0 failed)" in output
    _assert_grid_exactly_once(driver.spec())
    _nothing_running(driver.spec())
    experts = ex.registry(st.open_storage(storage)).get_trials(states=(TrialState.COMPLETE,))
    assert len(experts) == 4 and len({t.user_attrs[st.SLOT] for t in experts}) == 4


def test_a_failed_cell_exits_non_zero_and_says_how_to_retry_it(tmp_path: Path) -> None:
    tracking = f"sqlite:///{tmp_path / 'mlflow.db'}"
    driver = Driver(tmp_path, str(tmp_path / "journal.log"), tracking, wait_s=2)
    bad = "n_source=5,include_targets=true,init=expert,target=TDC1,seed=0"
    spec = driver.spec()
    assert bad in {c.key for c in runner.cells(spec.definition, spec.budget)}
    code, output = driver.run(env={"WB_FAULT_FAIL": bad})
    assert code == 1, output[-3000:]
    assert "8/8 done (1 failed)" in output and "--retry-failed" in output
    code, output = driver.run()  # a training failure stays failed without the flag
    assert code == 1 and "(1 failed)" in output, output[-3000:]
    code, output = driver.run(retry_failed=True)
    assert code == 0 and "8/8 done (0 failed)" in output, output[-3000:]
    _assert_grid_exactly_once(driver.spec())


def test_an_expert_lost_to_an_outage_is_trained_again_by_the_next_cell_that_needs_it(tmp_path: Path) -> None:
    """A registry key whose computation ended ``outage`` holds nothing: the next caller trains it, where a
    recorded failure is raised to every caller."""
    reg = ex.registry(st.open_storage(str(tmp_path / "journal.log")))
    tid = ex.claim(reg, "k-outage")
    assert tid is not None
    st.finish(reg._storage, tid, TrialState.FAIL, "outage", "tracking server unreachable at http://h")
    run_id, trained = ex.get_or_train(reg, "k-outage", lambda claim: "run-2")
    assert (run_id, trained) == ("run-2", True)
    tid = ex.claim(reg, "k-failed")
    assert tid is not None
    st.finish(reg._storage, tid, TrialState.FAIL, "failed", "diverged")
    with pytest.raises(ex.ExpertFailedError, match="diverged"):
        ex.get_or_train(reg, "k-failed", lambda claim: "run-3")


def _cli(*args: str) -> tuple[int, str]:
    """``workbench ARGS`` in a subprocess (the console script's guard), its exit code and every byte it
    printed (checked for the password)."""
    proc = subprocess.run(
        [sys.executable, "-m", "workbench", *args],
        cwd=ROOT,
        env=_env(),
        capture_output=True,
        timeout=RUN_TIMEOUT_S,
    )
    for raw in (proc.stdout, proc.stderr):
        assert SECRET.encode() not in raw, raw.decode(errors="replace")[-3000:]
    return proc.returncode, (proc.stdout + proc.stderr).decode(errors="replace")


def test_an_unreachable_storage_with_credentials_is_one_masked_line(tmp_path: Path) -> None:
    port = free_port()  # nothing listens there
    storage = f"postgresql+psycopg2://u:{SECRET}@127.0.0.1:{port}/x"
    sets = [
        "--set",
        "tracking.service_wait_s=1",
        "--set",
        f"tracking.mlflow_uri=sqlite:///{tmp_path / 'm.db'}",
    ]
    code, output = _cli("study", "run", "source_count", "--profile", "quick", "--storage", storage, *sets)
    assert code == outage.EXIT_CODE, output[-3000:]
    line = _one_error_line(
        output, f"study storage unreachable at postgresql+psycopg2://u:***@127.0.0.1:{port}/x"
    )
    assert "Connection refused" in line and "check that the database server runs" in line
    assert len(output.splitlines()) <= 3, output  # the wait's line, the error (and nothing else)


def test_an_unreachable_tracking_uri_with_credentials_is_one_masked_line(tmp_path: Path) -> None:
    port = free_port()
    tracking = f"http://u:{SECRET}@127.0.0.1:{port}"
    sets = ["--set", "tracking.service_wait_s=1", "--set", f"tracking.mlflow_uri={tracking}"]
    storage = str(tmp_path / "journal.log")
    code, output = _cli("study", "run", "source_count", "--profile", "quick", "--storage", storage, *sets)
    assert code == outage.EXIT_CODE, output[-3000:]
    line = _one_error_line(output, f"tracking server unreachable at http://u:***@127.0.0.1:{port}")
    assert "Connection refused" in line


def test_a_library_traceback_is_printed_masked(capsys: pytest.CaptureFixture[str]) -> None:
    """What the entry guard prints for an error that is no outage: the traceback, chain included, masked."""
    try:
        try:
            raise ConnectionRefusedError(f"cannot reach postgresql://u:{SECRET}@db/x")
        except ConnectionRefusedError as inner:
            raise RuntimeError(f"API request to http://u:{SECRET}@h:5000/api failed") from inner
    except RuntimeError as exc:
        outage.report(exc)
    err = capsys.readouterr().err
    assert "Traceback" in err and "ConnectionRefusedError" in err and "RuntimeError" in err
    assert SECRET not in err and "postgresql://u:***@db/x" in err and "http://u:***@h:5000/api" in err


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("ppo.learning_rate=abc", "--set ppo.learning_rate: expected a number, got 'abc'"),
        ("nosuch.key=1", "--set nosuch.key: unknown key 'nosuch'; valid keys are: agent, clone"),
        ("tracking.service_wait_s=-1", "--set tracking.service_wait_s: must be >= 0 seconds, got -1.0"),
    ],
)
def test_a_bad_set_value_is_named_as_coming_from_set(override: str, message: str) -> None:
    for args in (["config", "show"], ["study", "status", "source_count", "--profile", "quick"]):
        result = CliRunner().invoke(app, [*args, "--set", override])
        assert result.exit_code == 2, result.output
        assert message in " ".join(result.output.split()), result.output
        assert "ppo_tuned.toml" not in result.output


def test_a_bad_environment_or_file_value_names_its_source(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[tracking]\nservice_wait_s = 'long'\n")
    result = CliRunner().invoke(app, ["config", "show", "--config", str(path)])
    assert result.exit_code == 2
    assert f"{path}: tracking.service_wait_s: expected a number, got 'long'" in " ".join(
        result.output.split()
    )
