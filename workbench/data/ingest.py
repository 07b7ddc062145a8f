"""``workbench data ingest``: turn TSDC downloads and single-trip CSVs into a validated cycle store.

The pipeline reads the inputs (:mod:`workbench.data.readers`: TSDC trees, single-trip CSVs, cycle ids),
cleans every trip by the rules of :mod:`workbench.data.cleaning` (gaps, rejection, eq. (8) bounds,
spikes, clipping, all reported in the quality log) and writes store, catalog, quality report and
provenance (:mod:`workbench.data.writer`). This module picks the reader for a path
(:func:`ingest_path`) and runs the default ingest of the fetched data (:func:`ingest_default`); it
re-exports the pipeline's entry points, so ``from workbench.data.ingest import ...`` is the one import a
caller needs.
"""

from __future__ import annotations

from pathlib import Path

from workbench.data.cert import CERT_DATASET, CERT_FILE_IDS
from workbench.data.cleaning import Ingested
from workbench.data.errors import DataError
from workbench.data.fetch import cert_dir, cmap_dir
from workbench.data.readers import ingest_csv_files, ingest_single_csv, ingest_tsdc
from workbench.data.writer import IngestSummary, write_dataset

__all__ = [
    "IngestSummary",
    "Ingested",
    "ingest_csv_files",
    "ingest_default",
    "ingest_path",
    "ingest_single_csv",
    "ingest_tsdc",
    "write_dataset",
]


def ingest_path(path: Path, *, skip_bad: bool = False) -> Ingested:
    """Ingest whatever ``path`` is: a TSDC tree, a folder of single-trip CSVs, or one CSV file."""
    if path.is_file():
        out = Ingested()
        try:
            return ingest_single_csv(path, out=out)
        except DataError as exc:
            if not skip_bad:
                raise
            out.log.add("skipped", "broken_file", source_file=path.name, detail=str(exc))
            return out
    if not path.is_dir():
        raise DataError(f"{path}: no such file or folder")
    if (path / "trips.csv").is_file() or any(path.glob("*/trips.csv")):
        return ingest_tsdc(path, skip_bad=skip_bad)
    csvs = sorted(path.glob("*.csv"))
    if not csvs:
        raise DataError(f"{path}: neither a TSDC tree (<vehicle>/trips.csv) nor a folder of CSV files")
    return ingest_csv_files(csvs, path, skip_bad=skip_bad)


def ingest_default(*, skip_bad: bool = False, out_root: Path | None = None) -> list[IngestSummary]:
    """Ingest the fetched CMAP subset as ``cmap`` and the certification cycles as ``cert``."""
    cmap, cert = cmap_dir(), cert_dir()
    if not cmap.is_dir() or not cert.is_dir():
        raise DataError(
            f"the fetched data is missing ({cmap.parent}); run `workbench data fetch` first (or `make data`)"
        )
    summaries = [
        write_dataset("cmap", ingest_tsdc(cmap, skip_bad=skip_bad), source=str(cmap), out_root=out_root)
    ]
    cert_files = sorted(p for p in cert.glob("*.csv") if p.stem in CERT_FILE_IDS)
    cert_result = ingest_csv_files(cert_files, cert, ids=CERT_FILE_IDS, skip_bad=skip_bad)
    summaries.append(write_dataset(CERT_DATASET, cert_result, source=str(cert), out_root=out_root))
    return summaries
