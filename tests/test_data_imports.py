"""Start-up weight: the dataset layer and `workbench data` load without numba, torch, SB3 or MLflow.

Each check runs in a fresh interpreter, since this test process has long imported everything.
"""

from __future__ import annotations

import importlib
import os
import pkgutil
import subprocess
import sys
from pathlib import Path

import typer

import workbench.cli
from workbench.cli import COMMAND_MODULES
from workbench.data.ingest import ingest_path, write_dataset

HEAVY = ("numba", "torch", "stable_baselines3", "mlflow")


def _python(code: str, env: dict[str, str] | None = None) -> list[str]:
    """Run ``code`` in a fresh interpreter; its stdout lines."""
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env, timeout=300
    )
    return out.stdout.strip().splitlines()


def _loaded(names: tuple[str, ...]) -> str:
    return f"print(sorted(m for m in {names!r} if m in sys.modules))"


def test_dataset_layer_imports_without_numba_torch_sb3() -> None:
    code = "import sys, workbench.data.ingest\n" + _loaded(("numba", "torch", "stable_baselines3"))
    assert _python(code) == ["[]"]
    modules = "workbench.data, workbench.data.pool, workbench.cycles, workbench.paths, workbench.config"
    code = f"import sys, {modules}\n" + _loaded(HEAVY)
    assert _python(code) == ["[]"]


def test_import_workbench_registers_the_env_and_make_loads_it() -> None:
    code = (
        "import sys, gymnasium, workbench\n"
        "print('numba' in sys.modules)\n"
        "env = gymnasium.make('workbench/HEV-v0')\n"
        "obs, info = env.reset(seed=0)\n"
        "print(obs.shape, env.spec.id, 'numba' in sys.modules)\n"
    )
    assert _python(code) == ["False", "(3,) workbench/HEV-v0 True"]


def test_data_cli_help_and_list_load_no_heavy_module(tmp_path: Path) -> None:
    trip = tmp_path / "fx.csv"
    speeds_kmh = [0.0, 9.0, 18.0, 27.0, 36.0] + [36.0] * 30 + [27.0, 18.0, 9.0, 0.0]
    trip.write_text("time_s,speed_kmh\n" + "".join(f"{k},{v}\n" for k, v in enumerate(speeds_kmh)))
    write_dataset("fx", ingest_path(trip), source="test", out_root=tmp_path / "data" / "processed")
    code = (
        "import sys\n"
        "from typer.testing import CliRunner\n"
        "from workbench.cli import app\n"
        "for args, shows in ((['data', '--help'], 'ingest'), (['data', 'list', '--dataset', 'fx'], 'fx')):\n"
        "    result = CliRunner().invoke(app, args)\n"
        "    print(result.exit_code, shows in result.output)\n" + _loaded(HEAVY)
    )
    env = {**os.environ, "WORKBENCH_ROOT": str(tmp_path)}
    assert _python(code, env) == ["0 True", "0 True", "[]"]


def test_every_registered_command_is_in_the_lazy_table() -> None:
    """A command missing from COMMAND_MODULES would load every group module before it runs."""
    registered: dict[str, str] = {}
    for info in pkgutil.iter_modules(workbench.cli.__path__):
        module = importlib.import_module(f"workbench.cli.{info.name}")
        if info.name.startswith("_") or not hasattr(module, "register"):
            continue
        group_app = typer.Typer()
        module.register(group_app)
        registered.update(dict.fromkeys(typer.main.get_group(group_app).commands, info.name))
    assert registered == COMMAND_MODULES
