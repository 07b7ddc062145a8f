"""Throw-away shared services for the fault tests, and the study driver they run in a subprocess.

* :class:`Postgres`: ``initdb`` + ``pg_ctl`` in a temporary folder (as ``conftest.postgres_url`` starts
  it), which a test can stop (``-m immediate``) and start again on the same port.
* :class:`MlflowServer`: ``mlflow server --serve-artifacts`` on a SQLite backend (as
  ``test_studies_multimachine`` starts it, on a database of its own), killed with SIGKILL and restarted
  on the same port.
* :func:`fault_trial`: the fake trial of ``test_studies_runner`` (real registry, real MLflow runs, no
  training) with a deterministic fault hook: at the point ``$WB_FAULT_HOOK`` names (``expert``: right
  after the first expert's run ended, before its registry entry is written; ``cell``: before the first
  cell logs its result to MLflow) it writes ``$WB_FAULT_FLAG`` and waits for ``$WB_FAULT_GO``, so the
  test stops a service exactly there.
* ``python tests/_services.py SPEC.json``: runs the study ``SPEC.json`` describes through the CLI's entry
  guard and ``study run``'s report (:func:`workbench.cli.guarded`, :func:`workbench.cli.study.report_run`):
  the same lines and exit codes as ``workbench study run``, with the fake trial function.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest

TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:
    sys.path.insert(0, str(TESTS))

from conftest import _pg_bin, free_port  # noqa: E402
from test_studies_multimachine import MLFLOW, SERVER_START_S, _create_databases, _stop  # noqa: E402

FAULT_TRIAL = "_services:fault_trial"
HOOK_WAIT_S = 300.0


def _missing(reason: str) -> None:
    """Skip, or fail under CI=true (a missing service there is a broken set-up, not a choice)."""
    if os.environ.get("CI", "").lower() == "true":
        pytest.fail(f"{reason} (CI=true: the fault tests need it)")
    pytest.skip(reason)


class Postgres:
    """A throw-away PostgreSQL server on 127.0.0.1 that can be stopped and started again."""

    def __init__(self) -> None:
        bindir = _pg_bin()
        if bindir is None:
            _missing("PostgreSQL is not installed (no initdb); `.ci/run` installs Debian's postgresql")
        assert bindir is not None
        self.bindir = bindir
        self.as_user: list[str] = []
        self.root = Path(tempfile.mkdtemp(prefix="wb-pg-faults-"))
        self.root.chmod(0o755)
        if os.geteuid() == 0:
            if shutil.which("runuser") is None:
                _missing("tests run as root but runuser is missing, so initdb cannot run as postgres")
            shutil.chown(self.root, user="postgres")
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self.data, self.sock = self.root / "data", self.root / "sock"
        subprocess.run([*self.as_user, "mkdir", "-p", str(self.sock)], check=True)
        subprocess.run(
            [*self.as_user, str(bindir / "initdb"), "-D", str(self.data), "-A", "trust", "-U", "postgres"],
            check=True,
            capture_output=True,
        )
        self.port = free_port()
        self.start()

    def _ctl(self, *args: str) -> None:
        subprocess.run(
            [*self.as_user, str(self.bindir / "pg_ctl"), "-D", str(self.data), *args],
            check=True,
            capture_output=True,
        )

    def start(self) -> None:
        opts = f"-p {self.port} -k {self.sock} -c listen_addresses=127.0.0.1 -c max_connections=50"
        self._ctl("-o", opts, "-w", "-l", str(self.root / "log"), "start")

    def stop(self) -> None:
        """As a crash: ``-m immediate`` (open connections are cut)."""
        self._ctl("-m", "immediate", "-w", "stop")

    def url(self, database: str = "postgres", password: str | None = None) -> str:
        """The database's URL; with ``password`` (trust authentication ignores it) for masking tests."""
        user = "postgres" if password is None else f"postgres:{password}"
        return f"postgresql+psycopg2://{user}@127.0.0.1:{self.port}/{database}"

    def create(self, *names: str) -> None:
        _create_databases(self.url(), *names)

    def close(self) -> None:
        subprocess.run(
            [*self.as_user, str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "stop"],
            capture_output=True,
        )
        shutil.rmtree(self.root, ignore_errors=True)


class MlflowServer:
    """``mlflow server`` on 127.0.0.1 over a SQLite store in ``folder``, killed and restarted at will."""

    def __init__(self, folder: Path) -> None:
        if not MLFLOW.exists():
            _missing(f"no mlflow executable next to {sys.executable}")
        self.folder = folder
        folder.mkdir(parents=True, exist_ok=True)
        self.port = free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.start()

    def url(self, password: str | None = None) -> str:
        """The server's URL; with ``password`` (the server has no auth and ignores it) for masking tests."""
        user = "" if password is None else f"u:{password}@"
        return f"http://{user}127.0.0.1:{self.port}"

    def start(self) -> None:
        cmd = [
            str(MLFLOW),
            "server",
            "--backend-store-uri",
            f"sqlite:///{self.folder / 'mlflow.db'}",
            "--serve-artifacts",
            "--artifacts-destination",
            str(self.folder / "artifacts"),
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--workers",
            "1",
        ]
        env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
        self.starts += 1
        log = self.folder / f"server-{self.starts}.log"
        with log.open("wb") as out:
            self.proc = subprocess.Popen(
                cmd, cwd=self.folder, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
            )
        deadline = time.monotonic() + SERVER_START_S
        while True:
            if self.proc.poll() is not None:
                pytest.fail(f"mlflow server exited with {self.proc.returncode}:\n{log.read_text()[-3000:]}")
            try:
                with urllib.request.urlopen(f"{self.url()}/health", timeout=2) as resp:
                    if resp.status == 200:
                        return
            except (urllib.error.URLError, OSError):
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"mlflow server not healthy after {SERVER_START_S} s:\n{log.read_text()[-3000:]}")
            time.sleep(0.3)

    def kill(self) -> None:
        """SIGKILL the server's process group (a crash: no goodbye to its clients)."""
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()

    def close(self) -> None:
        if self.proc is not None:
            _stop(self.proc)


def wait_for_file(
    path: Path, timeout_s: float = HOOK_WAIT_S, proc: subprocess.Popen[bytes] | None = None
) -> None:
    """Until ``path`` exists (a driver reached its hook), or fail when ``proc`` ends first."""
    deadline = time.monotonic() + timeout_s
    while not path.exists():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the driver exited with {proc.returncode} before {path.name}")
        if time.monotonic() > deadline:
            pytest.fail(f"{path} did not appear in {timeout_s} s")
        time.sleep(0.05)


def wait_for_text(
    path: Path, text: str, proc: subprocess.Popen[bytes], timeout_s: float = HOOK_WAIT_S
) -> None:
    """Until the log ``path`` holds ``text`` (the driver printed it), or fail when ``proc`` ends first."""
    deadline = time.monotonic() + timeout_s
    while text not in (path.read_text(errors="replace") if path.exists() else ""):
        if proc.poll() is not None:
            pytest.fail(f"the driver exited with {proc.returncode} before printing {text!r}")
        if time.monotonic() > deadline:
            pytest.fail(f"{text!r} not printed in {timeout_s} s")
        time.sleep(0.05)


# --- the trial function and the driver (run in the subprocess) ----------------------------------------


def _hook(point: str) -> None:
    """At ``point`` the first time in this process: announce it and wait for the test's go."""
    if os.environ.get("WB_FAULT_HOOK") != point or os.environ.get("_WB_FAULT_FIRED"):
        return
    os.environ["_WB_FAULT_FIRED"] = "1"
    Path(os.environ["WB_FAULT_FLAG"]).write_text(point)
    go = Path(os.environ["WB_FAULT_GO"])
    deadline = time.monotonic() + HOOK_WAIT_S
    while not go.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


def fault_trial(ctx: Any) -> Any:
    """A fake transfer cell (see the module docstring): one fake expert per (n_source, seed) through the
    registry, a metric logged to the cell's run, a deterministic reward; ``$WB_FAULT_FAIL`` names a
    cell whose "training" fails (a failure that is not an outage)."""
    import mlflow

    from workbench.studies import TrialOutcome
    from workbench.studies import experts as ex

    assert ctx.cell is not None
    lv = ctx.cell.params
    if os.environ.get("WB_FAULT_FAIL") == ctx.cell.key:
        raise RuntimeError("diverged: NaN in the value loss (fake)")
    client = mlflow.MlflowClient(mlflow.get_tracking_uri())

    def train_expert(claim_tid: int) -> str:
        number = ctx.experts._storage.get_trial(claim_tid).number
        tags = {**ctx.tags, "workbench.role": "expert", "workbench.claim": f"{ex.REGISTRY_STUDY}#{number}"}
        tags["mlflow.parentRunId"] = ctx.run_id
        exp_id = client.get_run(ctx.run_id).info.experiment_id
        run = client.create_run(exp_id, run_name="fake-expert", tags=tags)
        client.set_terminated(run.info.run_id)
        _hook("expert")  # the expert's run is ended; its registry entry is written next
        return str(run.info.run_id)

    key = f"fault-{lv['n_source']}-{lv['include_targets']}-{ctx.cell.seed}"
    run_id, _ = ex.get_or_train(ctx.experts, key, train_expert)
    ctx.info["expert_run_id"] = run_id
    _hook("cell")
    reward = -100.0 + float(lv["n_source"]) + 0.5 * ctx.cell.seed
    client.log_metric(ctx.run_id, "probe", reward)  # reaches the tracking server after the hook
    metrics = {
        "total_reward": reward,
        "fuel_l_per_100km": 5.0 - reward / 100.0,
        "soc_corrected_fuel_l_per_100km": 5.1 - reward / 100.0,
        "final_soc": 0.6,
        "gap_to_dp_pct": 2.0 - 0.05 * float(lv["n_source"]) + 0.1 * ctx.cell.seed,
        "expert_gap_to_dp_pct": math.nan,
        "jumpstart_reward": reward - 10.0,
    }
    return TrialOutcome(reward, metrics)


def spec_from(description: dict[str, Any]) -> Any:
    """The RunSpec of the fake grid study of ``test_studies_runner`` on the given stores."""
    from test_studies_runner import BASELINE_FAKE, GRID

    from workbench.studies import RunSpec, parse_definition

    return RunSpec(
        definition=parse_definition(dict(GRID), "test"),
        profile="quick",
        storage_url=description["storage"],
        overrides=(
            f"tracking.mlflow_uri={description['tracking']}",
            f"tracking.experiment={description.get('experiment', 't')}",
            f"tracking.service_wait_s={description['wait_s']}",
        ),
        trial_fn=FAULT_TRIAL,
        baseline_fn=BASELINE_FAKE,
        results_dir=description["results"],
        retry_failed=bool(description.get("retry_failed", False)),
    )


def _drive(path: str) -> None:
    from workbench import outage
    from workbench.cli import guarded
    from workbench.cli.study import report_run
    from workbench.studies import runner

    spec = spec_from(json.loads(Path(path).read_text()))

    def study_run() -> None:
        outage.set_window(spec.config().tracking.service_wait_s)
        report_run(spec, runner.run(spec, workers=1, progress=True))

    guarded(study_run)


if __name__ == "__main__":
    _drive(sys.argv[1])
