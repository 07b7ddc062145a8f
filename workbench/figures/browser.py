"""Headless Chromium checks of generated pages: console errors and a screenshot.

Used by the page tests. Chromium runs with the flags a root account on a closed network needs (no
sandbox as root, no background networking) and a throw-away profile.
"""

from __future__ import annotations

import dataclasses
import re
import subprocess
import tempfile
from pathlib import Path

from workbench.figures.pages import browser_path

_CONSOLE = re.compile(r":(INFO|WARNING|ERROR):CONSOLE[^\]]*\] \"(?P<msg>.*)\", source: (?P<src>.*)$")


@dataclasses.dataclass(frozen=True)
class PageCheck:
    """What a headless load of one URL showed."""

    url: str
    console_messages: tuple[str, ...]
    screenshot: Path


def load_page(
    url: str, screenshot: Path, width: int = 1280, height: int = 900, wait_ms: int = 4000
) -> PageCheck:
    """Load ``url`` in headless Chromium, collect console messages and write a PNG screenshot."""
    binary = browser_path()
    if binary is None:
        raise RuntimeError("no Chromium found: install Debian's chromium (apt-get install chromium)")
    with tempfile.TemporaryDirectory(prefix="wb-chromium-") as profile:
        cmd = [
            binary,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={profile}",
            "--enable-logging=stderr",
            "--v=0",
            f"--virtual-time-budget={wait_ms}",
            # every compositor stage finishes before a frame is drawn, so the screenshot is a whole
            # frame: without it a loaded machine can capture a half-painted table
            "--run-all-compositor-stages-before-draw",
            f"--window-size={width},{height}",
            f"--screenshot={screenshot}",
            url,
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    messages = []
    for line in proc.stderr.splitlines():
        match = _CONSOLE.search(line)
        if match:
            messages.append(f"{match['msg']} ({match['src']})")
    if not screenshot.exists():
        raise RuntimeError(
            f"chromium wrote no screenshot for {url}: exit {proc.returncode}\n{proc.stderr[-2000:]}"
        )
    return PageCheck(url, tuple(messages), screenshot)
