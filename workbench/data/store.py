"""Read side of the processed datasets: cycles, catalogs, quality reports and the content hash.

A dataset is a folder ``data/processed/<name>/`` written by :mod:`workbench.data.writer`. Loaded stores
are cached per (path, modification time), so repeated :func:`load_cycle` calls are dictionary look-ups and
a re-ingest is picked up without restarting.
"""

from __future__ import annotations

import dataclasses
import difflib
import functools
import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from workbench.cycles import Cycle
from workbench.data.cert import CERT_DATASET, CERT_IDS
from workbench.data.errors import DataError
from workbench.data.writer import (
    CATALOG_FILE,
    PROVENANCE_FILE,
    QUALITY_FILE,
    STORE_FILE,
    content_hash,
)
from workbench.paths import processed_dir

_HOW_TO_BUILD = "run `make data` (or `workbench data fetch && workbench data ingest`)"


def dataset_dir(name: str) -> Path:
    """``data/processed/<name>``."""
    return processed_dir() / name


def list_datasets() -> list[str]:
    """Names of the processed datasets present."""
    root = processed_dir()
    return sorted(p.parent.name for p in root.glob(f"*/{STORE_FILE}")) if root.is_dir() else []


def _file(name: str, filename: str) -> Path:
    path = dataset_dir(name) / filename
    if not path.is_file():
        present = ", ".join(list_datasets()) or "none"
        raise DataError(
            f"dataset {name!r} is not ingested ({path} is missing; datasets present: {present}); "
            + _HOW_TO_BUILD
        )
    return path


@dataclasses.dataclass(frozen=True)
class _Store:
    cycles: dict[str, Cycle]
    content_hash: str


@functools.lru_cache(maxsize=16)
def _read_store(path: Path, mtime_ns: int, size: int) -> _Store:
    """Read and check one store file; the cache key includes its mtime and size (re-ingest invalidates)."""
    del mtime_ns, size  # cache key only
    df = pl.read_parquet(path, columns=["cycle_id", "t_s", "speed_m_per_s", "accel_m_per_s2"])
    runs = df["cycle_id"].rle()
    ids: list[str] = runs.struct.field("value").to_list()
    lengths = runs.struct.field("len").to_numpy().astype(np.int64)
    if len(set(ids)) != len(ids):
        raise DataError(f"{path}: rows are not grouped by cycle_id; re-run `workbench data ingest`")
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    expected_t = np.arange(df.height) - np.repeat(starts, lengths)
    if not np.array_equal(df["t_s"].to_numpy(), expected_t):
        raise DataError(f"{path}: t_s is not 0, 1, 2, ... within every cycle; re-run `workbench data ingest`")
    v = df["speed_m_per_s"].to_numpy()
    a = df["accel_m_per_s2"].to_numpy()
    cycles = {
        cid: Cycle(cid, v[s : s + n].copy(), a[s : s + n].copy())
        for cid, s, n in zip(ids, starts.tolist(), lengths.tolist(), strict=True)
    }
    return _Store(cycles, content_hash(df))


def _store(dataset: str) -> _Store:
    path = _file(dataset, STORE_FILE)
    st = path.stat()
    return _read_store(path.resolve(), st.st_mtime_ns, st.st_size)


def resolve_dataset(cycle_id: str, dataset: str) -> str:
    """The dataset a cycle id lives in: certification ids always resolve to ``cert``."""
    return CERT_DATASET if cycle_id in CERT_IDS else dataset


def load_cycle(cycle_id: str, dataset: str = "cmap") -> Cycle:
    """One cycle by id. Certification ids (``udds``, ``hwfet``, ``us06``, ``wltc3b``, ...) come from ``cert``.

    Raises DataError naming the id and how to list the valid ones, or how to build a missing store.
    """
    ds = resolve_dataset(cycle_id, dataset)
    store = _store(ds)
    try:
        return store.cycles[cycle_id]
    except KeyError:
        close = difflib.get_close_matches(cycle_id, list(store.cycles), n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise DataError(
            f"unknown cycle id {cycle_id!r} in dataset {ds!r} ({len(store.cycles)} cycles{hint}); "
            f"list them with `workbench data list --dataset {ds}` (certification cycles: "
            f"{', '.join(sorted(CERT_IDS))})"
        ) from None


def load_cycles(ids: Iterable[str], dataset: str = "cmap") -> list[Cycle]:
    """Several cycles by id, in the order given."""
    return [load_cycle(cid, dataset) for cid in ids]


def list_cycles(dataset: str = "cmap") -> list[str]:
    """All cycle ids of a dataset, sorted."""
    return sorted(_store(dataset).cycles)


def dataset_hash(name: str = "cmap") -> str:
    """Short sha256 of the store's content (ids, times, speeds, accelerations), for provenance."""
    return _store(name).content_hash


def load_catalog(dataset: str = "cmap") -> pl.DataFrame:
    """The catalog: one row per cycle (see :data:`workbench.data.writer.CATALOG_COLUMNS`)."""
    return pl.read_parquet(_file(dataset, CATALOG_FILE))


def load_quality(dataset: str = "cmap") -> pl.DataFrame:
    """The quality report: one row per rejected trip, split, repaired sample, violation or skipped file."""
    return pl.read_parquet(_file(dataset, QUALITY_FILE))


def load_provenance(dataset: str = "cmap") -> dict[str, Any]:
    """The provenance record written by the ingest."""
    record: dict[str, Any] = json.loads(_file(dataset, PROVENANCE_FILE).read_text())
    return record


def catalog_row(cycle_id: str, dataset: str = "cmap") -> dict[str, Any]:
    """The catalog row of one cycle (certification ids resolve to ``cert``)."""
    ds = resolve_dataset(cycle_id, dataset)
    load_cycle(cycle_id, ds)  # the uniform unknown-id error
    rows = load_catalog(ds).filter(pl.col("cycle_id") == cycle_id).to_dicts()
    if not rows:
        raise DataError(f"cycle {cycle_id!r} has no catalog row in dataset {ds!r}; re-run the ingest")
    return rows[0]
