"""The CLI entry points: help, version, config errors."""

from __future__ import annotations

import json
import subprocess
import sys

from typer.testing import CliRunner

from workbench import __version__
from workbench.cli import app

runner = CliRunner()


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"workbench {__version__}"


def test_help_lists_groups() -> None:
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for group in ("config", "ui"):
        assert group in result.output


def test_python_dash_m() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "workbench", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"workbench {__version__}"


def test_config_show_json_applies_override() -> None:
    result = runner.invoke(app, ["config", "show", "--json", "--set", "ppo.gamma=0.97"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["ppo"]["gamma"] == 0.97


def test_config_unknown_key_exits_2_naming_it() -> None:
    result = runner.invoke(app, ["config", "show", "--set", "env.lambda=5"])
    assert result.exit_code == 2
    assert "unknown key 'lambda'" in result.output
    assert "soc_penalty_weight" in result.output
