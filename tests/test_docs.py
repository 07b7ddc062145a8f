"""The docs site: the committed reference pages are what the code generates, the site builds with
``mkdocs build --strict`` (the real mkdocs-material, offline), and every configuration field carries its
unit, meaning and status."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from workbench.cli import app
from workbench.cli._reference import (
    REFERENCE_DIR,
    _cell,
    _escape,
    make_targets,
    render,
    stale,
    tag_groups,
)
from workbench.config_fields import FIELDS, STATUSES, FieldDoc, problems
from workbench.paths import project_root

runner = CliRunner()


@pytest.fixture(scope="module")
def pages() -> dict[str, str]:
    return render()


def test_the_committed_reference_pages_are_what_the_code_generates(pages: dict[str, str]) -> None:
    folder = project_root() / REFERENCE_DIR
    assert stale(folder, pages) == [], "stale pages: run `workbench docs reference` (or `make docs`)"
    assert sorted(p.name for p in folder.glob("*.md")) == sorted(pages)


def test_check_names_a_stale_page_and_writing_fixes_it(tmp_path: Path, pages: dict[str, str]) -> None:
    for name, text in pages.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "tags.md").write_text(pages["tags.md"].replace("workbench.role", "workbench.rôle"))
    (tmp_path / "make.md").unlink()
    result = runner.invoke(app, ["docs", "reference", "--check", "--out", str(tmp_path)])
    assert result.exit_code == 1
    assert str(tmp_path / "tags.md") in result.output and str(tmp_path / "make.md") in result.output
    assert str(tmp_path / "cli.md") not in result.output
    result = runner.invoke(app, ["docs", "reference", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert f"{tmp_path / 'tags.md'}: written" in result.output
    assert f"{tmp_path / 'cli.md'}: unchanged" in result.output
    assert runner.invoke(app, ["docs", "reference", "--check", "--out", str(tmp_path)]).exit_code == 0


def test_the_cli_page_has_every_command_with_its_options(pages: dict[str, str]) -> None:
    cli = pages["cli.md"]
    for path in ("workbench", "workbench study run", "workbench docs reference", "workbench config show"):
        assert f"\n## `{path}`\n" in cli, path
    # an option's type and default, a flag pair, and a required argument
    assert "| `-w, --workers` | `int` | `1` |" in cli
    assert "| `--progress / --no-progress` | flag | `--progress` |" in cli
    assert "| `NAME` | `str` | required |" in cli
    # the pipes of a help text do not split its cell
    row = next(line for line in cli.splitlines() if line.startswith("| `--split` |"))
    assert row.count(" | ") == 3, row


def test_the_config_page_has_every_field(pages: dict[str, str]) -> None:
    config = pages["config.md"]
    for key, doc in FIELDS.items():
        section, name = key.split(".")
        rows = [line for line in config.split(f"## `[{section}]`")[1].split("\n## ")[0].splitlines()]
        assert any(line.startswith(f"| `{name}` |") and f"| `{doc.status}` |" in line for line in rows), key
    assert "| `net_arch` | list of integer | `[64, 64]` | units per layer | `paper` |" in config


def test_the_tags_page_has_every_tag(pages: dict[str, str]) -> None:
    source = (project_root() / "workbench" / "tags.py").read_text()
    tags = [t for _, groups in tag_groups(source, "tags.py") for _, found in groups for t in found]
    assert len(tags) == len({t.name for t in tags}) > 50
    for tag in tags:
        assert f"| `{tag.name}` |" in pages["tags.md"], tag.name


def test_the_make_page_lists_every_help_target(pages: dict[str, str]) -> None:
    targets = make_targets((project_root() / "Makefile").read_text())
    names = [name for name, _, _ in targets]
    assert {"setup", "test", "docs", "docs-serve"} <= set(names)
    for name in names:
        assert f"| `make {name}` |" in pages["make.md"], name
    assert dict((n, p) for n, p, _ in targets)["setup"] == [".venv/.setup-stamp"]  # $(STAMP) expanded


def test_the_env_page_is_the_env_docstring(pages: dict[str, str]) -> None:
    env = pages["env.md"]
    for heading in ("## Observation", "## Action", "## Reward", "## Episode", "## Info"):
        assert f"\n{heading}" in env, heading
    assert ":class:" not in env and "``" not in env


def test_a_tag_without_a_meaning_is_an_error() -> None:
    source = '# --- Part ---\n\n# A group.\nA = "workbench.a"  # what a is\nB = "workbench.b"\n'
    with pytest.raises(ValueError, match=r"x.py:5: B has no comment"):
        tag_groups(source, "x.py")
    source = source.replace('B = "workbench.b"\n', '# what b is, above it\nB = "workbench.b"\n')
    [(title, [(caption, found)])] = tag_groups(source, "x.py")
    assert (title, caption) == ("Part", "A group.")
    assert [(t.name, t.meaning) for t in found] == [("A", "what a is"), ("B", "what b is, above it")]


def test_markdown_escaping_keeps_code_and_cells() -> None:
    assert _escape("``a|b`` and :class:`~x.y.Z` <c> *d*", cell=False) == "`a|b` and `Z` &lt;c&gt; \\*d\\*"
    assert _cell("a | b\n c") == "a \\| b c"


def test_every_config_field_has_unit_meaning_and_status() -> None:
    assert problems() == []
    assert {doc.status for doc in FIELDS.values()} == set(STATUSES)


def test_the_metadata_check_catches_a_gap() -> None:
    broken = dict(FIELDS)
    del broken["ppo.gamma"]
    broken["clone.epochs"] = dataclasses.replace(FIELDS["clone.epochs"], status="experimental")  # type: ignore[arg-type]
    broken["env.vehicle"] = FieldDoc("", "two\nlines", "paper")
    broken["ppo.no_such_field"] = FIELDS["ppo.n_steps"]
    assert problems(broken) == [
        "ppo.gamma: no entry in FIELDS",
        "ppo.no_such_field: in FIELDS but not a field of the schema",
        "env.vehicle: the meaning must be one non-empty line, got 'two\\nlines'",
        "env.vehicle: the unit is empty; use None for a field without a unit",
        "clone.epochs: status 'experimental' is not one of paper, recommended, research, infrastructure",
    ]


def test_config_show_prints_the_status_of_every_field() -> None:
    result = runner.invoke(app, ["config", "show", "--set", "ppo.gamma=0.98"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0] == "# status: paper" and lines[1] == "env.vehicle = 'paper'  # default"
    status = None
    for line in lines:
        if line.startswith("# status: "):
            status = line.removeprefix("# status: ")
        else:
            assert FIELDS[line.split(" = ")[0]].status == status, line
    assert "ppo.gamma = 0.98  # --set" in lines
    payload = json.loads(runner.invoke(app, ["config", "show", "--json"]).output)
    assert payload["status"] == {key: doc.status for key, doc in FIELDS.items()}


def test_mkdocs_builds_the_site_strictly_offline(tmp_path: Path) -> None:
    """The committed mkdocs.yml over docs/: every nav page exists, no link or anchor is broken."""
    root = project_root()
    config = yaml.safe_load((root / "mkdocs.yml").read_text())
    assert config["theme"]["font"] is False  # no web fonts: the site works offline
    assert [p if isinstance(p, str) else next(iter(p)) for p in config.get("plugins", [])] == ["search"]
    site = tmp_path / "site"
    command = [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", str(root / "mkdocs.yml")]
    done = subprocess.run(
        [*command, "--site-dir", str(site)],
        capture_output=True,
        text=True,
        cwd=root,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    for name in ("cli", "config", "tags", "make", "env"):
        assert (site / "reference" / name / "index.html").is_file(), name
    assert "fonts.googleapis" not in (site / "reference" / "config" / "index.html").read_text()
