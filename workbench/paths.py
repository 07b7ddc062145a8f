"""Project paths, resolved from the repository root (overridable with ``WORKBENCH_ROOT``)."""

from __future__ import annotations

import os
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
