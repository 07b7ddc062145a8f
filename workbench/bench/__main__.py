"""``python -m workbench.bench NAME``: run benchmark module ``workbench.bench.NAME``."""

from __future__ import annotations

import importlib
import sys


def _run() -> None:
    names = (
        "data",
        "env",
        "dp",
        "yardstick",
        "train",
        "offpolicy",
        "activations",
        "equivalence",
        "studies",
        "controller",
        "leaderboard",
    )
    if len(sys.argv) < 2 or sys.argv[1] not in names:
        sys.exit(f"usage: python -m workbench.bench {{{'|'.join(names)}}} [args...]")
    module = importlib.import_module(f"workbench.bench.{sys.argv[1]}")
    module.main(sys.argv[2:])


_run()
