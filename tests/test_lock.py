"""requirements.lock agrees with pyproject.toml, and the check catches a stale or hand-edited lock."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

from workbench import lockcheck
from workbench.paths import project_root


def test_committed_lock_agrees_with_pyproject() -> None:
    root = project_root()
    assert lockcheck.problems(root / "pyproject.toml", root / "requirements.lock") == []


def test_lock_pins_the_installed_versions() -> None:
    """The environment the suite runs in is the locked one (make setup installs from the lock)."""
    from importlib.metadata import version

    pins = lockcheck.pins(project_root() / "requirements.lock")
    for name in ("numpy", "scipy", "numba", "stable-baselines3", "mlflow", "optuna", "polars"):
        assert version(name) == pins[name], name
    assert version("torch").split("+")[0] == pins["torch"].split("+")[0]


def _copy(tmp_path: Path) -> tuple[Path, Path]:
    root = project_root()
    for name in ("pyproject.toml", "requirements.lock"):
        shutil.copy(root / name, tmp_path / name)
    return tmp_path / "pyproject.toml", tmp_path / "requirements.lock"


def test_a_new_dependency_makes_the_lock_stale(tmp_path: Path) -> None:
    pyproject, lock = _copy(tmp_path)
    pyproject.write_text(pyproject.read_text().replace('"rich>=13",', '"rich>=13",\n    "tabulate>=0.9",'))
    found = lockcheck.problems(pyproject, lock)
    assert any("resolved from other dependencies" in p for p in found), found
    assert any("'tabulate>=0.9' has no pin" in p for p in found), found


def test_a_changed_bound_makes_the_lock_stale(tmp_path: Path) -> None:
    pyproject, lock = _copy(tmp_path)
    pyproject.write_text(pyproject.read_text().replace('"scipy>=1.11"', '"scipy>=1.12"'))
    assert any("run `make lock`" in p for p in lockcheck.problems(pyproject, lock))
    lockcheck.stamp(pyproject, lock)  # what `make lock` does after uv resolved
    assert lockcheck.problems(pyproject, lock) == []


def test_an_unhashed_pin_is_reported(tmp_path: Path) -> None:
    pyproject, lock = _copy(tmp_path)
    lock.write_text(lock.read_text() + "extra-package==1.0\n")
    assert lockcheck.problems(pyproject, lock) == [
        f"{lock}: pin without a hash: 'extra-package==1.0'; run `make lock`"
    ]


def test_the_script_runs_without_the_project_installed() -> None:
    """make setup runs it with the system python before anything is installed: stdlib only."""
    script = project_root() / "workbench" / "lockcheck.py"
    done = subprocess.run([sys.executable, "-I", "-S", str(script), "check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
