"""Fixtures for every test (the shell's MLflow environment does not leak in) and a throw-away PostgreSQL
server shared by the RDB study tests (the multi-machine storage).

The server is started by the test: ``initdb`` + ``pg_ctl`` into a temporary folder, as the ``postgres``
user through ``runuser`` when the tests run as root. Debian's ``postgresql`` package provides the
binaries (``.ci/run`` installs it); where they are missing the tests that need them skip with the reason,
or fail under ``CI=true`` (see ``_prereq.py``, which also backs the ``realdata`` and ``chromium`` marks).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
from _prereq import chromium_missing, data_missing, in_ci, missing, require


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _pg_bin() -> Path | None:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))
    if found:
        return found[-1].parent
    initdb = shutil.which("initdb")
    return Path(initdb).parent if initdb else None


@pytest.fixture(scope="module")
def dp_cache(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A DP cache of the module's own (``WORKBENCH_DP_CACHE``), so that its DP solves neither read nor
    fill the checkout's; a module takes it with ``pytestmark = pytest.mark.usefixtures("dp_cache")``."""
    folder = tmp_path_factory.mktemp("dp-cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("WORKBENCH_DP_CACHE", str(folder))
        yield folder


@pytest.fixture(scope="module")
def postgres_url() -> Iterator[str]:
    """A throw-away PostgreSQL server on 127.0.0.1 (one per test module, so that their registries do not
    mix); yields the URL of its ``postgres`` database and stops it afterwards."""
    bindir = _pg_bin()
    if bindir is None:
        missing("PostgreSQL is not installed (no initdb); `.ci/run` installs Debian's postgresql")
    as_user: list[str] = []
    root = Path(tempfile.mkdtemp(prefix="wb-pg-"))
    root.chmod(0o755)
    if os.geteuid() == 0:
        require(
            shutil.which("runuser") is not None,
            "tests run as root but runuser is missing, so initdb cannot run as postgres",
        )
        shutil.chown(root, user="postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    data, sock = root / "data", root / "sock"
    subprocess.run([*as_user, "mkdir", "-p", str(sock)], check=True)
    subprocess.run(
        [*as_user, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres"],
        check=True,
        capture_output=True,
    )
    port = free_port()
    opts = f"-p {port} -k {sock} -c listen_addresses=127.0.0.1 -c max_connections=50"
    subprocess.run(
        [
            *as_user,
            str(bindir / "pg_ctl"),
            "-D",
            str(data),
            "-o",
            opts,
            "-w",
            "-l",
            str(root / "log"),
            "start",
        ],
        check=True,
        capture_output=True,
    )
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(
            [*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
            capture_output=True,
        )
        shutil.rmtree(root, ignore_errors=True)


@pytest.fixture(autouse=True)
def _no_mlflow_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """Clear ``MLFLOW_TRACKING_URI`` and ``MLFLOW_EXPERIMENT_NAME``: the config honours them (a layer
    between the defaults and a config file), so a value set in the shell would redirect a test's store."""
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.delenv("MLFLOW_EXPERIMENT_NAME", raising=False)


def _absent(item: pytest.Item) -> str | None:
    """What the test's ``realdata`` or ``chromium`` mark needs and the machine lacks, or None."""
    if item.get_closest_marker("realdata") is not None and (why := data_missing()) is not None:
        return why
    if item.get_closest_marker("chromium") is not None and (why := chromium_missing()) is not None:
        return why
    return None


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Outside CI, a test whose marked prerequisite is absent skips with the reason (listed by ``-rs``
    under the test's own name)."""
    if in_ci():
        return
    for item in items:
        if (why := _absent(item)) is not None:
            item.add_marker(pytest.mark.skip(reason=why))


def pytest_runtest_setup(item: pytest.Item) -> None:
    """Under ``CI=true``, a test whose marked prerequisite is absent fails with the reason."""
    if in_ci() and (why := _absent(item)) is not None:
        missing(why)
