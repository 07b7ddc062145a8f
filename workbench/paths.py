"""Project paths, resolved from the repository root (overridable with ``WORKBENCH_ROOT``), and the
checkout's git commit that provenance records name."""

from __future__ import annotations

import functools
import os
import subprocess
from pathlib import Path


def project_root() -> Path:
    """The workbench checkout: ``$WORKBENCH_ROOT`` if set, else the folder holding ``pyproject.toml``."""
    env = os.environ.get("WORKBENCH_ROOT")
    if env:
        return Path(env).resolve()
    here = Path(__file__).resolve().parent.parent
    return here if (here / "pyproject.toml").exists() else Path.cwd()


def data_dir() -> Path:
    """``data/``: committed manifests and maps, git-ignored ``raw/`` and ``processed/``."""
    return project_root() / "data"


def raw_dir() -> Path:
    return data_dir() / "raw"


def processed_dir() -> Path:
    return data_dir() / "processed"


def maps_dir() -> Path:
    return data_dir() / "maps"


def studies_dir() -> Path:
    return project_root() / "studies"


def dashboards_dir() -> Path:
    return project_root() / "dashboards"


def git_sha() -> str | None:
    """The checkout's HEAD sha, with ``-dirty`` when tracked files have uncommitted changes; None outside git.

    Cached per project root: a process records the commit it started from (the code it runs), even if a
    commit is made while it runs. Callers decide what "no git" looks like in their records.
    """
    return _git_sha_of(project_root())


@functools.cache
def _git_sha_of(root: Path) -> str | None:
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return f"{sha}-dirty" if dirty else sha
