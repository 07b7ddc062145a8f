"""``make bench-data``: time the full ingest of the fetched CMAP subset (read, clean, write) and a cold load.

Prints one line per repetition and a summary (best and median seconds, rows per second). The store is
written to a temporary folder, so the benchmark never replaces the ``data/processed/cmap`` that other
processes may be reading. Target: under 5 s on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from workbench.data.errors import DataError
from workbench.data.fetch import cmap_dir
from workbench.data.ingest import ingest_tsdc, write_dataset

TARGET_S = 5.0


def main(argv: list[str]) -> None:
    """Run the benchmark; ``argv`` are the arguments after ``python -m workbench.bench data``."""
    parser = argparse.ArgumentParser(prog="python -m workbench.bench data", description=__doc__)
    parser.add_argument("--repeat", type=int, default=5, help="number of timed ingests (default 5)")
    args = parser.parse_args(argv)
    src = cmap_dir()
    if not src.is_dir():
        sys.exit(f"error: {src} is missing; run `workbench data fetch` first (or `make data`)")
    n_bytes = sum(p.stat().st_size for p in src.rglob("*.csv"))
    n_files = sum(1 for _ in src.rglob("*.csv"))
    print(
        f"bench-data: full ingest of {src} ({n_files} CSV files, {n_bytes / 1e6:.1f} MB), {args.repeat} runs"
    )
    times: list[float] = []
    rows = cycles = 0
    with tempfile.TemporaryDirectory(prefix="bench-data-") as tmp:
        for k in range(args.repeat):
            t0 = time.perf_counter()
            try:
                summary = write_dataset("cmap", ingest_tsdc(src), source=str(src), out_root=Path(tmp))
            except DataError as exc:
                sys.exit(f"error: {exc}")
            dt = time.perf_counter() - t0
            times.append(dt)
            rows, cycles = summary.n_rows, summary.n_cycles
            print(f"  run {k + 1}: {dt:.3f} s  ({cycles} cycles, {rows} rows, {rows / dt:,.0f} rows/s)")
    best, median = min(times), statistics.median(times)
    verdict = "within" if median < TARGET_S else "ABOVE"
    print(
        f"ingest: best {best:.3f} s, median {median:.3f} s, {rows / median:,.0f} rows/s (median); "
        f"{verdict} the {TARGET_S:.0f} s target"
    )
