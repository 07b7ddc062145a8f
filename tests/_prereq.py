"""What a test needs from the machine (the ingested data, Chromium, PostgreSQL) and what happens when it
is missing: outside CI the test skips with the reason (``-rs`` prints it); under ``CI=true`` it fails
with the reason, since ``.ci/run`` installs Chromium and PostgreSQL and ``make test`` ingests the data,
so there a missing prerequisite can only be a defect.

Tests declare a prerequisite with the ``realdata`` or ``chromium`` mark (checked by ``conftest.py``
before the test runs) or call :func:`require` where the check needs the test's own state.
"""

from __future__ import annotations

import os
from typing import NoReturn

import pytest

from workbench.data.store import dataset_dir
from workbench.data.writer import STORE_FILE
from workbench.figures.pages import browser_path

DATASETS = ("cmap", "cert")  # what `make data` ingests: the TSDC CMAP subset and the certification cycles


def in_ci() -> bool:
    """``CI=true`` is set (``.ci/run`` runs ``make test`` with it)."""
    return os.environ.get("CI") == "true"


def missing(reason: str) -> NoReturn:
    """A prerequisite is missing: skip the test, or fail it under ``CI=true``."""
    if in_ci():
        pytest.fail(f"prerequisite missing under CI=true: {reason}", pytrace=False)
    pytest.skip(reason)


def require(ok: bool, reason: str) -> None:
    """Go on if ``ok``; otherwise :func:`missing` with ``reason``."""
    if not ok:
        missing(reason)


def data_missing() -> str | None:
    """Why the ``realdata`` prerequisite fails, or None: a dataset of ``make data`` without its store file.
    Only the "not ingested" case counts; a store that is present but unreadable raises in the test."""
    absent = [name for name in DATASETS if not (dataset_dir(name) / STORE_FILE).is_file()]
    return f"datasets {absent} are not ingested (no {STORE_FILE}): run `make data`" if absent else None


def chromium_missing() -> str | None:
    """Why the ``chromium`` prerequisite fails, or None: Debian's chromium, which ``.ci/run`` installs."""
    if browser_path() is None:
        return "Debian's chromium is not installed (`.ci/run` installs it with apt)"
    return None


def require_data() -> None:
    """The ``realdata`` prerequisite, checked inside a test."""
    why = data_missing()
    require(why is None, why or "")


def require_chromium() -> None:
    """The ``chromium`` prerequisite, checked inside a test (after the checks that do not need it)."""
    why = chromium_missing()
    require(why is None, why or "")
