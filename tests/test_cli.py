"""The CLI entry points: help, version, config errors."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import typer.main
from typer import _click  # the click Typer vendors (workbench.cli's root group uses it too)
from typer.core import TyperGroup
from typer.testing import CliRunner

from workbench import __version__
from workbench.cli import COMMAND_MODULES, app

runner = CliRunner()


def test_version() -> None:
    result = runner.invoke(app, ["--version"])
    assert result.exit_code == 0
    assert result.output.strip() == f"workbench {__version__}"


def _listed_commands(help_text: str) -> list[str]:
    """The names in the "Commands" panel of a rich ``--help`` page, in order."""
    panel = help_text[help_text.index("─ Commands ") :]
    panel = panel[: panel.index("╰")]
    return re.findall(r"^│ (\S+)\s", panel, flags=re.MULTILINE)


def test_help_lists_every_command_of_every_group() -> None:
    """``--help`` of the root and of each group lists exactly the group's commands (every top-level one
    of :data:`COMMAND_MODULES`), recursively."""
    root = typer.main.get_command(app)
    assert isinstance(root, TyperGroup)
    pending: list[tuple[list[str], TyperGroup]] = [([], root)]
    seen = 0
    while pending:
        argv, group = pending.pop()
        result = runner.invoke(app, [*argv, "--help"], terminal_width=200)
        assert result.exit_code == 0, (argv, result.output)
        names = group.list_commands(_click.Context(group))
        assert _listed_commands(result.output) == names, argv
        seen += len(names)
        for name in names:
            sub = group.get_command(_click.Context(group), name)
            if isinstance(sub, TyperGroup):
                pending.append(([*argv, name], sub))
    top = _listed_commands(runner.invoke(app, ["--help"], terminal_width=200).output)
    assert top == list(COMMAND_MODULES)
    assert seen > len(COMMAND_MODULES)  # the groups' own commands were listed too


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
