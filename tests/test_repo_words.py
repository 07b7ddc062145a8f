"""The repository speaks of the software as it is: no text about how or when the code was written.

Scans every tracked text file for session and issue numbers, "the earlier behaviour"-style history,
commit hashes in prose and the development machine. History belongs in ``docs/changelog.md`` and
dated evidence (commands, dates, shas) in ``docs/evidence/``, so both are skipped, as are the lock, the
data files, whose hex strings are hashes and ids, and what ``workbench report`` renders from the
published snapshots (``docs/results/`` and the README's results block), whose provenance names shas.
A hit names file, line and the matched text.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from workbench.paths import project_root

# Where dates, shas and history belong, and files whose hex strings are data (hashes, ids): the lock and
# the data files (data/pool.json, data/maps/*.csv, ...; their provenance notes are scanned).
SKIPPED_PREFIXES = ("docs/evidence/", "docs/results/")
# This file is skipped too: its self-test quotes the very phrases it forbids.
SKIPPED_FILES = frozenset({"requirements.lock", "docs/changelog.md", "tests/test_repo_words.py"})
SKIPPED_SUFFIXES = (".csv", ".json", ".parquet", ".png", ".lock")

# One entry per kind of history text. Each is narrow enough for the words' ordinary senses: "session"
# of a database, "earlier" of a timestamp or a cycle, "no longer than", "used to" after a verb of being,
# hex-looking ids inside quotes or identifiers.
_HEX = r"(?=[0-9a-f]*[a-f])(?=[0-9a-f]*[0-9])[0-9a-f]{7,40}"
PATTERNS: dict[str, re.Pattern[str]] = {
    "session number": re.compile(r"(?:\b|_)sessions?[ _-]\d+\b", re.IGNORECASE),
    "a development session": re.compile(
        r"\b(?:this|that|previous|last|next|new this|earlier|later) session\b"
        r"|\bend of the session\b|\blonger than a session\b",
        re.IGNORECASE,
    ),
    "issue number": re.compile(r"(?:\b|_)issues?[ _]#?\d+(?:\b|_)", re.IGNORECASE),
    "the code's past": re.compile(
        r"\bthe (?:earlier|previous|old) (?:behaviou?r|default|one|version|file|numpy|\d+-seed)\b"
        r"|\bearlier versions?\b|\bthe default before\b|\bpreviously\b|\bdid not survive\b"
        r"|\b(?:pinned|measured|recorded) before\b",
        re.IGNORECASE,
    ),
    "no longer": re.compile(r"\bno longer\b(?! than)", re.IGNORECASE),
    "used to": re.compile(
        r"(?<!\bis )(?<!\bare )(?<!\bbe )(?<!\bwas )(?<!\bwere )(?<!\bbeen )(?<!\bbeing )\bused to\b",
        re.IGNORECASE,
    ),
    "now, of the code": re.compile(
        r"\b(?:is|are) now (?:a|an|the|part|in)\b|\bboard now\b|\bnow (?:defaults?|says)\b",
        re.IGNORECASE,
    ),
    "development machine": re.compile(
        r"\b(?:2|two)-core machine\b|\bdevelopment machine\b|\bthe (?:shared|loaded) machine\b"
        r"|\bthis machine\b",
        re.IGNORECASE,
    ),
    # Lower-case hex with a letter and a digit, standing alone: not inside quotes, a path, a URL,
    # an identifier or a number (ids and hashes in code are quoted or part of a name), and not an
    # MLflow run id ("run 0123abcd": the name of a stored run, not of a version of the code).
    "commit hash in prose": re.compile(rf"(?<![\w\"'`/.:=#@$%-])(?<!\brun ){_HEX}(?![\w\"'`/.:=@-])"),
}


def history_hits(text: str) -> list[tuple[int, str, str]]:
    """Every (line number, pattern name, matched text) of ``text``."""
    hits = []
    for number, line in enumerate(text.splitlines(), start=1):
        for name, pattern in PATTERNS.items():
            for match in pattern.finditer(line):
                hits.append((number, name, match.group(0)))
    return hits


def tracked_text_files(root: Path) -> list[str]:
    """The tracked files to scan: text (no NUL byte), outside the skipped paths."""
    out = subprocess.run(["git", "ls-files", "-z"], cwd=root, capture_output=True, check=True).stdout
    names = [n for n in out.decode().split("\0") if n]
    scanned = []
    for name in names:
        if name in SKIPPED_FILES or name.startswith(SKIPPED_PREFIXES) or name.endswith(SKIPPED_SUFFIXES):
            continue
        path = root / name
        if not path.is_file():  # deleted in the work tree, or a symlink to a folder
            continue
        if b"\0" in path.read_bytes()[:8192]:
            continue
        scanned.append(name)
    return scanned


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ("the session-6 check", "session number"),
        ("measured in session 7", "session number"),
        ("new this session: the goal verdicts", "a development session"),
        ("issue 17's goal", "issue number"),
        ("(issues 4 and 6)", "issue number"),
        ("def test_the_options_of_issue_17_default() -> None:", "issue number"),
        ('"mse" (the earlier behaviour) fits the mean', "the code's past"),
        ("with SB3 PPO (the default before)", "the code's past"),
        ("keys stored by earlier versions", "the code's past"),
        ("exploration no longer runs the engine", "no longer"),
        ("the stores did not survive to this machine", "the code's past"),
        ("it used to drain the battery", "used to"),
        ("TD3 is now a leaderboard row", "now, of the code"),
        ("on the loaded 2-core machine", "development machine"),
        ("measured at 7e3b707 on fresh stores", "commit hash in prose"),
        ("(commit 77f0db4, students shared)", "commit hash in prose"),
    ],
)
def test_patterns_match_history(text: str, expected: str) -> None:
    assert expected in {name for _, name, _ in history_hits(text)}, text


@pytest.mark.parametrize(
    "text",
    [
        "from sqlalchemy.orm import sessionmaker",
        "MLflow's SQLite sessions wait on a busy database",
        "a timestamp earlier than the previous sample",
        "the state of an earlier cycle of the battery",
        "the value is used to scale the reward",
        "now = time.time()",
        "rank what the stores hold now, read-only",
        'split_id == "fe916e9ac9d7"',
        "sha256 " + "ab12" * 16,
        'key = ("1640a0edec6d4779", "1fd1c77ab21b45b9")',
        "the expert run 310e511d of the study",
        "run_id=0123abcd45",
        "the 2024 model year, 1e-12 relative, 0.0033",
        "deadbeef",
        "a worker on another machine",
        "tissue 4",
    ],
)
def test_patterns_spare_ordinary_words(text: str) -> None:
    assert history_hits(text) == [], text


def test_tracked_files_speak_of_the_code_as_it_is() -> None:
    root = project_root()
    found = []
    for name in tracked_text_files(root):
        text = (root / name).read_text(encoding="utf-8", errors="replace")
        if name == "README.md":  # the results block is rendered provenance (workbench.studies.report)
            block = r"<!-- results:start -->.*?<!-- results:end -->"
            text = re.sub(block, lambda m: "\n" * m.group().count("\n"), text, flags=re.S)
        found += [f"{name}:{line}: {kind}: {matched!r}" for line, kind, matched in history_hits(text)]
    assert not found, "history in tracked files (say what the code does and why):\n" + "\n".join(found)
