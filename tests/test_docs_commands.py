"""The cheap command examples of the docs run as written, with this checkout's code.

A page marks a fenced ``bash`` block as cheap with the HTML comment ``<!-- docs-test -->`` on the line
before it (invisible on the rendered site). Every line of such a block is one command, ``workbench ...``
or ``python -m workbench...``; each runs as a subprocess from the repository root and must exit 0. A
password in a command's URI must not appear in what it prints (the docs promise masking).
"""

from __future__ import annotations

import dataclasses
import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
MARKER = "<!-- docs-test -->"
PAGES = (
    "getting-started.md",
    "guides/data.md",
    "guides/vehicle-and-env.md",
    "guides/baselines.md",
    "guides/agents-and-transfer.md",
    "guides/dp-cloning.md",
    "guides/studies.md",
    "guides/leaderboard.md",
    "guides/tracking.md",
    "guides/dashboards.md",
    "guides/several-machines.md",
)
TIMEOUT_S = 600  # bounds a hang only; the slowest marked command (an env rollout) takes seconds
PASSWORD_IN_URI = re.compile(r"://[^:/@\s]+:([^@\s]+)@")


@dataclasses.dataclass(frozen=True)
class DocCommand:
    page: str
    line: int  # 1-based line of the command in the page
    text: str

    @property
    def argv(self) -> list[str]:
        """The command as a subprocess argv on this interpreter."""
        words = shlex.split(self.text)
        if words[0] == "workbench":
            return [sys.executable, "-m", "workbench", *words[1:]]
        return [sys.executable, *words[1:]]  # python -m workbench...


def marked_commands(page: str) -> list[DocCommand]:
    """The commands of the page's marked blocks; a malformed mark or a command of another kind is an
    error naming the page and line, so a mark can never be skipped silently."""
    lines = (DOCS / page).read_text(encoding="utf-8").splitlines()
    found: list[DocCommand] = []
    i = 0
    while i < len(lines):
        if lines[i].strip() != MARKER:
            i += 1
            continue
        fence = i + 1
        if fence >= len(lines) or lines[fence].strip() != "```bash":
            raise ValueError(f"docs/{page}:{i + 1}: {MARKER} must be followed by a ```bash fence")
        i = fence + 1
        while i < len(lines) and lines[i].strip() != "```":
            start, text = i, lines[i].strip()
            while text.endswith("\\") and i + 1 < len(lines):
                i += 1
                text = text[:-1].rstrip() + " " + lines[i].strip()
            i += 1
            if not text or text.startswith("#"):
                continue
            words = shlex.split(text, comments=True)
            module = len(words) >= 3 and words[:2] == ["python", "-m"]
            module = module and words[2].split(".")[0] == "workbench"
            if words[0] != "workbench" and not module:
                raise ValueError(
                    f"docs/{page}:{start + 1}: a marked block holds only `workbench ...` or "
                    f"`python -m workbench...` commands, got {text!r}"
                )
            found.append(DocCommand(page, start + 1, shlex.join(words)))
        if i >= len(lines):
            raise ValueError(f"docs/{page}:{fence + 1}: the marked block is never closed")
        i += 1
    return found


def all_commands() -> list[DocCommand]:
    return [cmd for page in PAGES for cmd in marked_commands(page)]


def test_pages_mark_commands() -> None:
    """Getting started and the guides mark their cheap examples; a lost mark would empty this test."""
    pages = {cmd.page for cmd in all_commands()}
    assert "getting-started.md" in pages
    assert len(pages) >= 6, f"marked commands on {sorted(pages)} only"


def test_marker_needs_a_bash_fence(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys.modules[__name__], "DOCS", tmp_path)
    (tmp_path / "page.md").write_text(f"{MARKER}\n```python\nprint(1)\n```\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"docs/page.md:1: .* must be followed by a ```bash fence"):
        marked_commands("page.md")
    (tmp_path / "page.md").write_text(f"{MARKER}\n```bash\nmake test\n```\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"docs/page.md:3: a marked block holds only"):
        marked_commands("page.md")


@pytest.mark.realdata
@pytest.mark.parametrize("cmd", all_commands(), ids=lambda c: f"{c.page}:{c.line}")
def test_marked_command_runs(cmd: DocCommand, tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env["WORKBENCH_ROOT"] = str(ROOT)
    env["MLFLOW_TRACKING_URI"] = f"sqlite:///{tmp_path / 'mlflow.db'}"  # never the checkout's store
    env["COLUMNS"] = "200"
    done = subprocess.run(
        cmd.argv, cwd=ROOT, env=env, capture_output=True, text=True, timeout=TIMEOUT_S, check=False
    )
    where = f"docs/{cmd.page}:{cmd.line}: `{cmd.text}`"
    output = f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    assert done.returncode == 0, f"{where} exited {done.returncode}\n{output}"
    for password in PASSWORD_IN_URI.findall(cmd.text):
        assert password not in done.stdout + done.stderr, f"{where} printed the password of its URI"
