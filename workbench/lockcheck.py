"""Keep ``requirements.lock`` in step with ``pyproject.toml`` (standard library only).

``make lock`` resolves every dependency with ``uv pip compile --generate-hashes`` and then stamps the
lock with a digest of what it was resolved from: ``requires-python``, ``[project] dependencies`` and the
``dev`` extra. ``make setup`` and the test suite run :func:`problems`, so an edited dependency list
with a stale lock fails at once with what to do, instead of installing something else than declared.

Run as a file (``python3 workbench/lockcheck.py check|stamp``), so that it needs neither the project
nor its dependencies installed: it runs before they are.
"""

from __future__ import annotations

import hashlib
import json
import re
import sys
import tomllib
from pathlib import Path

DIGEST_PREFIX = "# pyproject-dependencies-sha256: "
_NAME = re.compile(r"^\s*([A-Za-z0-9][A-Za-z0-9._-]*)")
_PIN = re.compile(r"^([A-Za-z0-9][A-Za-z0-9._-]*)==(\S+)")


def _normalise(name: str) -> str:
    """PEP 503 normalised project name."""
    return re.sub(r"[-_.]+", "-", name).lower()


def declared(pyproject: Path) -> dict[str, object]:
    """What the lock is resolved from: requires-python, the dependencies and the dev extra."""
    project = tomllib.loads(pyproject.read_text())["project"]
    return {
        "requires-python": project.get("requires-python", ""),
        "dependencies": list(project.get("dependencies", [])),
        "dev": list(project.get("optional-dependencies", {}).get("dev", [])),
    }


def digest(pyproject: Path) -> str:
    blob = json.dumps(declared(pyproject), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def pins(lock: Path) -> dict[str, str]:
    """``{normalised name: version}`` of every ``name==version`` line of the lock."""
    out = {}
    for line in lock.read_text().splitlines():
        m = _PIN.match(line)
        if m:
            out[_normalise(m.group(1))] = m.group(2)
    return out


def problems(pyproject: Path, lock: Path) -> list[str]:
    """Every way the lock disagrees with pyproject.toml (empty when they agree)."""
    if not lock.exists():
        return [f"{lock}: missing; run `make lock`"]
    text = lock.read_text()
    out = []
    stamped = [
        line[len(DIGEST_PREFIX) :].strip() for line in text.splitlines() if line.startswith(DIGEST_PREFIX)
    ]
    want = digest(pyproject)
    if stamped != [want]:
        got = stamped[0] if stamped else "none"
        out.append(
            f"{lock}: resolved from other dependencies than {pyproject} declares "
            f"(stamp {got}, pyproject {want}); run `make lock`"
        )
    locked = pins(lock)
    spec = declared(pyproject)
    for field in ("dependencies", "dev"):
        for requirement in spec[field]:  # type: ignore[attr-defined]
            m = _NAME.match(requirement)
            name = _normalise(m.group(1)) if m else requirement
            if name not in locked:
                out.append(
                    f"{lock}: {pyproject} {field} requirement {requirement!r} has no pin; run `make lock`"
                )
    out.extend(f"{lock}: pin without a hash: {pin!r}; run `make lock`" for pin in _unhashed(text))
    return out


def _unhashed(text: str) -> list[str]:
    """The pins not followed by at least one ``--hash=`` continuation line."""
    out, current, hashed = [], None, False
    for line in [*text.splitlines(), ""]:
        if line.strip().startswith("--hash="):
            hashed = True
            continue
        if current is not None and not hashed:
            out.append(current)
        m = _PIN.match(line)
        current, hashed = (m.group(0) if m else None), False
    return out


def stamp(pyproject: Path, lock: Path) -> None:
    """Write (or replace) the digest line under the lock's header comment."""
    lines = [line for line in lock.read_text().splitlines() if not line.startswith(DIGEST_PREFIX)]
    header = 0
    while header < len(lines) and lines[header].startswith("#"):
        header += 1
    lines.insert(header, DIGEST_PREFIX + digest(pyproject))
    lock.write_text("\n".join(lines) + "\n")


def main(argv: list[str]) -> int:
    root = Path(__file__).resolve().parent.parent
    pyproject, lock = root / "pyproject.toml", root / "requirements.lock"
    if argv == ["stamp"]:
        stamp(pyproject, lock)
        return 0
    if argv == ["check"]:
        found = problems(pyproject, lock)
        for line in found:
            print(f"lockcheck: {line}", file=sys.stderr)
        return 1 if found else 0
    print("usage: python3 workbench/lockcheck.py check|stamp", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
