"""The ingest's writer: an :class:`~workbench.data.cleaning.Ingested` result to a dataset folder.

Catalog columns
---------------
``source_file`` (the day file holding the first sample; ``first_line``/``last_line`` are lines of the
files holding the first and last samples, which differ for a trip that spans midnight), ``speed_unit``
of the input, ``vehicle``, ``date``, ``start_ts``, ``duration_s``, ``distance_m`` (trapezoid rule),
``reported_distance_m`` (``trips.csv`` ``distance_total``; null for split pieces and CSVs),
``max_speed_m_per_s``, ``mean_speed_m_per_s`` (idle included), ``idle_share`` (share of samples slower
than ``STOPPED_SPEED_M_PER_S``), ``n_stops`` and ``stops_per_km``, ``pke_m_per_s2`` (positive kinetic
energy), ``time_above_25_m_per_s_s``, ``largest_gap_filled_s``, ``n_repaired_samples``,
``n_speed_out_of_bounds`` and ``n_accel_out_of_bounds`` (eq. (8), before clipping), ``quality_flags``.

Outputs in ``data/processed/<name>/``
-------------------------------------
``cycles.parquet`` (``cycle_id, t_s, speed_m_per_s, accel_m_per_s2``, one row per second, sorted),
``catalog.parquet`` (one row per cycle, :data:`CATALOG_COLUMNS`), ``quality.parquet`` (one row per
event, :data:`~workbench.data.cleaning.QUALITY_COLUMNS`) and ``provenance.json`` (input sha256, code
version and git sha, rules).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import os
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import polars as pl

from workbench._version import __version__
from workbench.cycles import FloatArray, accel_from_speed
from workbench.data.cleaning import RULES, Ingested
from workbench.data.errors import DataError
from workbench.paths import git_sha, processed_dir

STORE_FILE = "cycles.parquet"
CATALOG_FILE = "catalog.parquet"
QUALITY_FILE = "quality.parquet"
PROVENANCE_FILE = "provenance.json"

STORE_SCHEMA: dict[str, pl.DataType] = {
    "cycle_id": pl.String(),
    "t_s": pl.Int32(),
    "speed_m_per_s": pl.Float64(),
    "accel_m_per_s2": pl.Float64(),
}

CATALOG_SCHEMA: dict[str, pl.DataType] = {
    "cycle_id": pl.String(),
    "source_file": pl.String(),
    "speed_unit": pl.String(),
    "first_line": pl.Int64(),
    "last_line": pl.Int64(),
    "vehicle": pl.String(),
    "date": pl.String(),
    "start_ts": pl.String(),
    "duration_s": pl.Int64(),
    "distance_m": pl.Float64(),
    "reported_distance_m": pl.Float64(),
    "max_speed_m_per_s": pl.Float64(),
    "mean_speed_m_per_s": pl.Float64(),
    "idle_share": pl.Float64(),
    "n_stops": pl.Int64(),
    "stops_per_km": pl.Float64(),
    "pke_m_per_s2": pl.Float64(),
    "time_above_25_m_per_s_s": pl.Int64(),
    "largest_gap_filled_s": pl.Int64(),
    "n_repaired_samples": pl.Int64(),
    "n_speed_out_of_bounds": pl.Int64(),
    "n_accel_out_of_bounds": pl.Int64(),
    "quality_flags": pl.List(pl.String()),
}
CATALOG_COLUMNS = tuple(CATALOG_SCHEMA)


def store_frame(cycles: dict[str, FloatArray]) -> pl.DataFrame:
    """The Parquet store's rows, sorted by ``cycle_id`` and ``t_s``; acceleration by the shared rule."""
    ids = sorted(cycles)
    if not ids:
        return pl.DataFrame(schema=STORE_SCHEMA)
    speeds = [cycles[c] for c in ids]
    lengths = [s.size for s in speeds]
    return pl.DataFrame(
        {
            "cycle_id": np.repeat(np.array(ids, dtype=object), lengths),
            "t_s": np.concatenate([np.arange(n, dtype=np.int32) for n in lengths]),
            "speed_m_per_s": np.concatenate(speeds),
            "accel_m_per_s2": np.concatenate([accel_from_speed(s) for s in speeds]),
        },
        schema=STORE_SCHEMA,
    )


def content_hash(store: pl.DataFrame) -> str:
    """Short sha256 of a store's content (ids, times, speeds, accelerations in store order)."""
    h = hashlib.sha256()
    h.update("\n".join(store["cycle_id"].to_list()).encode())
    h.update(store["t_s"].to_numpy().astype("<i4").tobytes())
    h.update(store["speed_m_per_s"].to_numpy().astype("<f8").tobytes())
    h.update(store["accel_m_per_s2"].to_numpy().astype("<f8").tobytes())
    return h.hexdigest()[:16]


def _atomic_write(path: Path, write: Callable[[Path], object]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    tmp.replace(path)


@dataclasses.dataclass(frozen=True)
class IngestSummary:
    """What an ingest wrote."""

    name: str
    out_dir: Path
    n_cycles: int
    n_rows: int
    n_rejected: int
    n_repaired_samples: int
    n_skipped_files: int
    dataset_hash: str


def write_dataset(name: str, result: Ingested, *, source: str, out_root: Path | None = None) -> IngestSummary:
    """Write store, catalog, quality report and provenance to ``<out_root or data/processed>/<name>/``."""
    if not re.fullmatch(r"[a-z0-9][a-z0-9_-]*", name):
        raise DataError(f"dataset name {name!r}: use lower-case letters, digits, '_' and '-'")
    if not result.cycles:
        raise DataError(f"dataset {name!r}: no cycle survived ingestion (see the quality report)")
    out_dir = (out_root if out_root is not None else processed_dir()) / name
    out_dir.mkdir(parents=True, exist_ok=True)
    store = store_frame(result.cycles)
    catalog = pl.DataFrame(
        [{k: row.get(k) for k in CATALOG_SCHEMA} for row in result.catalog], schema=CATALOG_SCHEMA
    ).sort("cycle_id")
    quality = result.log.to_frame()
    digest = content_hash(store)
    counts = {
        "cycles": len(result.cycles),
        "rows": store.height,
        "rejected": int((quality["action"] == "rejected").sum()),
        "splits": int((quality["action"] == "split").sum()),
        "repaired_samples": int((quality["action"] == "repaired").sum()),
        "speed_out_of_eq8_bounds": int((quality["reason"] == "speed_out_of_eq8_bounds").sum()),
        "accel_out_of_eq8_bounds": int((quality["reason"] == "accel_out_of_eq8_bounds").sum()),
        "skipped_files": int((quality["action"] == "skipped").sum()),
    }
    provenance = {
        "dataset": name,
        "source": source,
        "dataset_hash": digest,
        "created_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "code": {
            "workbench_version": __version__,
            "git_sha": git_sha(),
            "polars": pl.__version__,
            "numpy": np.__version__,
        },
        "rules": RULES,
        "counts": counts,
        "inputs": dict(sorted(result.inputs.items())),
    }
    _atomic_write(out_dir / STORE_FILE, lambda p: store.write_parquet(p, statistics=False))
    _atomic_write(out_dir / CATALOG_FILE, lambda p: catalog.write_parquet(p))
    _atomic_write(out_dir / QUALITY_FILE, lambda p: quality.write_parquet(p))
    _atomic_write(out_dir / PROVENANCE_FILE, lambda p: p.write_text(json.dumps(provenance, indent=1) + "\n"))
    return IngestSummary(
        name=name,
        out_dir=out_dir,
        n_cycles=counts["cycles"],
        n_rows=counts["rows"],
        n_rejected=counts["rejected"],
        n_repaired_samples=counts["repaired_samples"],
        n_skipped_files=counts["skipped_files"],
        dataset_hash=digest,
    )
