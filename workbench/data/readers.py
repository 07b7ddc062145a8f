"""The ingest's readers: TSDC trees and single-trip CSVs, parsed (errors located), cleaned into ``Ingested``.

Inputs
------
* A **TSDC tree** (the fetched CMAP subset, or a user's DVRPC download): one folder per vehicle
  ``<sampno>_<vehno>/`` holding ``trips.csv`` (one row per trip; ``start_ts``, ``end_ts`` required,
  ``distance_total`` in miles used for the catalog's ``reported_distance_m``) and day files
  ``YYYY-MM-DD.csv`` at 1 Hz (``timestamp`` and ``speed_mph`` required; the ``accel_meters_ps`` column is
  really mph/s and is ignored, ``timestep`` is re-derived from the timestamps). A trip is the day-file rows
  with ``start_ts <= timestamp <= end_ts``; a trip may span midnight.
* **Single-trip CSVs**: a time column (``time``, ``time_s``, ``t``, ``t_s``, ``secs``, ``seconds``,
  ``cycsecs``, ``cycle_sec``, ``timestamp``; whole seconds or datetimes) and one speed column whose unit is
  read from its header: ``mph``; ``kph``/``kmh``/``km/h``/``km_h``/``kmph``/``km_per_h``; ``mps``/``m/s``/
  ``m_s``/``m_per_s``. Columns mentioning ``acc`` or ``grade`` are never taken as speed.

Structurally broken files (missing columns, empty files, non-numeric speed, unparseable, duplicated or
out-of-order timestamps, ragged rows) stop the ingest with a :class:`DataError` naming file, line, column
and value, unless ``skip_bad`` is set: then the file is reported (action ``skipped``) and left out.

Cycle ids
---------
TSDC trips are ``<sampno>_<vehno>_<NNN>``, ``NNN`` the trip's rank by ``start_ts`` within its vehicle
(1-based, 3 digits); pieces of a split trip add ``a``, ``b``, ... Single-trip CSVs use the lower-cased
file stem; the certification cycles use the short ids of :mod:`workbench.data.cert`.
"""

from __future__ import annotations

import csv
import datetime as _dt
import functools
import hashlib
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl

from workbench.cycles import FloatArray
from workbench.data.cleaning import Ingested, IntArray, clean_trip
from workbench.data.errors import DataError

MPH_TO_M_PER_S = 0.44704  # exact: 1 mile = 1609.344 m, 1 h = 3600 s
KMH_TO_M_PER_S = 1.0 / 3.6
MILE_M = 1609.344

TIMESTAMP_FORMAT = "%Y-%m-%d %H:%M:%S"  # TSDC's; an ISO "T" separator is accepted too

_TIME_COLUMNS = ("time", "time_s", "t", "t_s", "secs", "seconds", "cycsecs", "cycle_sec", "timestamp")
_UNIT_PATTERNS: tuple[tuple[str, float, re.Pattern[str]], ...] = (
    ("mph", MPH_TO_M_PER_S, re.compile(r"mph")),
    ("km/h", KMH_TO_M_PER_S, re.compile(r"kph|kmh|km/h|km_h|kmph|km_per_h|kilometers?_per_hour")),
    ("m/s", 1.0, re.compile(r"mps|m/s|(?:^|[^a-z])m_s(?:$|[^a-z])|m_per_s|meters?_per_second")),
)


def _where(path: Path, line: int | None = None, column: str | None = None) -> str:
    out = str(path)
    if line is not None:
        out += f", line {line}"
    if column is not None:
        out += f", column {column!r}"
    return out


def _ragged_line(path: Path) -> str:
    """Locate the first row whose field count differs from the header's (for polars parse errors)."""
    with path.open(newline="", encoding="utf-8-sig", errors="replace") as fh:
        reader = csv.reader(fh)
        header = next(reader, None)
        if header is None:
            return _where(path, 1) + ": empty file"
        for row in reader:
            if row and len(row) != len(header):
                return (
                    _where(path, reader.line_num)
                    + f": {len(row)} fields where the header has {len(header)}: {','.join(row)[:80]!r}"
                )
    return str(path)


def read_csv_strings(
    path: Path, columns: Sequence[str] | None = None, *, project: bool = False
) -> pl.DataFrame:
    """Read a CSV with every column as text, keeping ``columns``, or raise a located DataError.

    Empty files, missing columns and ragged rows are structural errors. ``project=True`` lets the lazy
    scan parse only ``columns`` (fast on TSDC's 300-column ``trips.csv``), which also stops it from
    noticing extra fields in other columns, so day files and single-trip CSVs are read whole.
    """
    if not path.is_file() or path.stat().st_size == 0:
        raise DataError(_where(path, 1) + ": empty file (no header)")
    try:
        lf = pl.scan_csv(path, infer_schema=False, encoding="utf8-lossy")
        header = lf.collect_schema().names()
        header = [h.lstrip("\ufeff") for h in header]
        lf = lf.rename(dict(zip(lf.collect_schema().names(), header, strict=True)))
        if columns is not None:
            missing = [c for c in columns if c not in header]
            if missing:
                raise DataError(
                    _where(path, 1, missing[0])
                    + f": missing column (header has: {', '.join(header)}; needs: {', '.join(columns)})"
                )
            lf = lf.select(columns) if project else lf
        df = lf.collect()
        if columns is not None and not project:
            df = df.select(columns)
    except pl.exceptions.PolarsError as exc:
        raise DataError(f"{_ragged_line(path)} ({type(exc).__name__}: {str(exc).splitlines()[0]})") from exc
    if df.height == 0:
        raise DataError(_where(path, 2) + ": empty file (a header but no data rows)")
    return df


def parse_float(path: Path, df: pl.DataFrame, column: str) -> FloatArray:
    """The text column as float64; a missing or non-numeric value is a located DataError."""
    raw = df[column]
    num = raw.str.strip_chars().cast(pl.Float64, strict=False)
    bad = num.is_null() | num.is_nan() | num.is_infinite()
    if bad.any():
        i = int(bad.arg_max() or 0)
        value = raw[i]
        what = "missing value" if value is None or not str(value).strip() else f"non-numeric value {value!r}"
        raise DataError(_where(path, i + 2, column) + f": {what}, expected a number")
    return num.to_numpy().astype(np.float64, copy=False)


def parse_timestamps_s(path: Path, df: pl.DataFrame, column: str) -> IntArray:
    """Datetime text as int64 epoch seconds; unparseable or fractional values are a located DataError."""
    raw = df[column]
    parsed = (
        raw.str.strip_chars()
        .str.replace("T", " ", literal=True)
        .str.to_datetime(TIMESTAMP_FORMAT, time_unit="us", strict=False)
    )
    bad = parsed.is_null()
    if bad.any():
        i = int(bad.arg_max() or 0)
        value = raw[i]
        what = (
            "missing timestamp" if value is None or not value.strip() else f"unparseable timestamp {value!r}"
        )
        raise DataError(_where(path, i + 2, column) + f": {what}, expected YYYY-MM-DD HH:MM:SS")
    us = parsed.dt.epoch("us").to_numpy().astype(np.int64)
    frac = us % 1_000_000 != 0
    if frac.any():
        i = int(np.argmax(frac))
        raise DataError(_where(path, i + 2, column) + f": timestamp {raw[i]!r} is not a whole second (1 Hz)")
    return us // 1_000_000


def check_increasing(path: Path, t: IntArray, column: str, raw: pl.Series | None = None) -> None:
    """Timestamps must strictly increase; a duplicate or a step back is a located DataError."""
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size == 0:
        return
    i = int(bad[0]) + 1
    shown = raw[i] if raw is not None else int(t[i])
    if d[i - 1] == 0:
        raise DataError(
            _where(path, i + 2, column) + f": duplicated timestamp {shown!r} (same as line {i + 1})"
        )
    prev = raw[i - 1] if raw is not None else int(t[i - 1])
    raise DataError(
        _where(path, i + 2, column) + f": timestamp {shown!r} is earlier than {prev!r} on line {i + 1}"
    )


def _rel(path: Path, root: Path) -> str:
    try:
        return path.relative_to(root).as_posix()
    except ValueError:
        return path.as_posix()


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def ingest_tsdc(root: Path, *, skip_bad: bool = False, out: Ingested | None = None) -> Ingested:
    """Ingest a TSDC tree: ``root`` is a folder of vehicle folders, or one vehicle folder."""
    out = out if out is not None else Ingested()
    vehicles = (
        [root] if (root / "trips.csv").is_file() else sorted(p.parent for p in root.glob("*/trips.csv"))
    )
    if not vehicles:
        raise DataError(f"{root}: no TSDC vehicle folder (<sampno>_<vehno>/trips.csv) found")
    base = root.parent if vehicles == [root] else root
    for vdir in vehicles:
        try:
            _ingest_vehicle(vdir, base, skip_bad=skip_bad, out=out)
        except DataError as exc:
            if not skip_bad:
                raise
            out.log.add("skipped", "broken_file", source_file=_rel(vdir, base), detail=str(exc))
    return out


_DAY_FILE = re.compile(r"^\d{4}-\d{2}-\d{2}\.csv$")


def _ingest_vehicle(vdir: Path, base: Path, *, skip_bad: bool, out: Ingested) -> None:
    trips_path = vdir / "trips.csv"
    out.inputs[_rel(trips_path, base)] = _sha256(trips_path)
    with trips_path.open(newline="", encoding="utf-8-sig", errors="replace") as fh:
        header = next(csv.reader(fh), [])
    wanted = ["start_ts", "end_ts"] + [c for c in ("sampno", "vehno", "distance_total") if c in header]
    trips = read_csv_strings(trips_path, wanted, project=True)
    start = parse_timestamps_s(trips_path, trips, "start_ts")
    end = parse_timestamps_s(trips_path, trips, "end_ts")
    back = np.flatnonzero(end < start)
    if back.size:
        i = int(back[0])
        raise DataError(
            _where(trips_path, i + 2, "end_ts")
            + f": end_ts {trips['end_ts'][i]!r} is earlier than start_ts {trips['start_ts'][i]!r}"
        )
    dist_mi = parse_float(trips_path, trips, "distance_total") if "distance_total" in wanted else None
    if "sampno" in wanted and "vehno" in wanted:
        vehicle = f"{trips['sampno'][0].strip()}_{trips['vehno'][0].strip()}"
    else:
        vehicle = vdir.name

    ts_parts: list[IntArray] = []
    v_parts: list[FloatArray] = []
    line_parts: list[IntArray] = []
    file_parts: list[IntArray] = []
    day_files = sorted(p for p in vdir.iterdir() if _DAY_FILE.match(p.name))
    skipped_days: set[str] = set()
    prev_last: tuple[Path, int] | None = None
    for fi, day in enumerate(day_files):
        rel = _rel(day, base)
        out.inputs[rel] = _sha256(day)
        try:
            df = read_csv_strings(day, ["timestamp", "speed_mph"])
            ts = parse_timestamps_s(day, df, "timestamp")
            check_increasing(day, ts, "timestamp", df["timestamp"])
            v = parse_float(day, df, "speed_mph") * MPH_TO_M_PER_S
            if prev_last is not None and ts[0] <= prev_last[1]:
                raise DataError(
                    _where(day, 2, "timestamp")
                    + f": timestamp {df['timestamp'][0]!r} overlaps the previous day file {prev_last[0].name}"
                )
        except DataError as exc:
            if not skip_bad:
                raise
            out.log.add("skipped", "broken_file", source_file=rel, detail=str(exc))
            skipped_days.add(day.stem)
            continue
        prev_last = (day, int(ts[-1]))
        ts_parts.append(ts)
        v_parts.append(v)
        line_parts.append(np.arange(2, ts.size + 2, dtype=np.int64))
        file_parts.append(np.full(ts.size, fi, dtype=np.int64))
    ts_all = np.concatenate(ts_parts) if ts_parts else np.zeros(0, dtype=np.int64)
    v_all = np.concatenate(v_parts) if v_parts else np.zeros(0)
    lines_all = np.concatenate(line_parts) if line_parts else np.zeros(0, dtype=np.int64)
    files_all = np.concatenate(file_parts) if file_parts else np.zeros(0, dtype=np.int64)

    order = np.argsort(start, kind="stable")
    starts_txt = trips["start_ts"]
    for rank, k in enumerate(order, start=1):
        trip_id = f"{vehicle}_{rank:03d}"
        s, e = int(start[k]), int(end[k])
        start_txt = str(starts_txt[int(k)]).strip()
        trips_rel = _rel(trips_path, base)
        days = {
            _dt.datetime.fromtimestamp(s, _dt.UTC).date().isoformat(),
            _dt.datetime.fromtimestamp(e, _dt.UTC).date().isoformat(),
        }

        reject = functools.partial(
            out.log.add, "rejected", source_file=trips_rel, line=int(k) + 2, trip=trip_id
        )
        if days & skipped_days:
            skipped = ", ".join(sorted(days & skipped_days))
            reject("source_file_skipped", detail=f"its day file ({skipped}.csv) was skipped as broken")
            continue
        lo, hi = np.searchsorted(ts_all, [s, e + 1])
        if hi <= lo:
            end_txt = str(trips["end_ts"][int(k)]).strip()
            reject("no_samples", detail=f"no day-file rows between {start_txt} and {end_txt}")
            continue
        fidx = int(files_all[lo])
        src = _rel(day_files[fidx], base)
        pieces = clean_trip(
            ts_all[lo:hi] - s,
            v_all[lo:hi],
            lines_all[lo:hi],
            trip=trip_id,
            source_file=src,
            log=out.log,
        )
        for piece in pieces:
            cid = piece.cycle_id(trip_id)
            meta = {
                "source_file": src,
                "speed_unit": "mph",
                "vehicle": vehicle,
                "date": start_txt[:10],
                "start_ts": start_txt,
                "reported_distance_m": (
                    float(dist_mi[k]) * MILE_M if dist_mi is not None and not piece.split else None
                ),
            }
            out.add_cycle(cid, piece, meta)


def _speed_column(path: Path, header: Sequence[str]) -> tuple[str, str, float]:
    found: list[tuple[str, str, float]] = []
    for col in header:
        name = col.strip().lower()
        if "acc" in name or "grade" in name:
            continue
        for unit, factor, pattern in _UNIT_PATTERNS:
            if pattern.search(name):
                found.append((col, unit, factor))
                break
    if not found:
        raise DataError(
            _where(path, 1) + f": no speed column with a unit in its name (header has: {', '.join(header)}); "
            "name it e.g. speed_mph, speed_kmh or speed_mps"
        )
    if len(found) > 1:
        raise DataError(
            _where(path, 1, found[1][0])
            + f": more than one speed column ({', '.join(c for c, _, _ in found)}); keep exactly one"
        )
    return found[0]


def _time_column(path: Path, header: Sequence[str]) -> str:
    for col in header:
        if col.strip().lower() in _TIME_COLUMNS:
            return col
    raise DataError(
        _where(path, 1)
        + f": no time column (header has: {', '.join(header)}; expected one of {', '.join(_TIME_COLUMNS)})"
    )


def _trip_id_from_stem(stem: str) -> str:
    return re.sub(r"[^a-z0-9_]+", "_", stem.lower()).strip("_") or "cycle"


def ingest_single_csv(
    path: Path, *, cycle_id: str | None = None, base: Path | None = None, out: Ingested | None = None
) -> Ingested:
    """Ingest one single-trip CSV (time column + speed column with its unit in the header)."""
    out = out if out is not None else Ingested()
    base = base if base is not None else path.parent
    rel = _rel(path, base)
    out.inputs[rel] = _sha256(path)
    df = read_csv_strings(path)
    time_col = _time_column(path, df.columns)
    speed_col, unit, factor = _speed_column(path, df.columns)
    raw_t = df[time_col]
    as_num = raw_t.str.strip_chars().cast(pl.Float64, strict=False)
    if as_num.is_not_null().all():
        t_float = parse_float(path, df, time_col)
        frac = np.abs(t_float - np.round(t_float)) > 1e-6
        if frac.any():
            i = int(np.argmax(frac))
            raise DataError(
                _where(path, i + 2, time_col) + f": time {raw_t[i]!r} is not a whole second (1 Hz)"
            )
        t = np.round(t_float).astype(np.int64)
    else:
        t = parse_timestamps_s(path, df, time_col)
    check_increasing(path, t, time_col, raw_t)
    v = parse_float(path, df, speed_col) * factor
    trip = cycle_id or _trip_id_from_stem(path.stem)
    pieces = clean_trip(
        t - t[0], v, np.arange(2, t.size + 2, dtype=np.int64), trip=trip, source_file=rel, log=out.log
    )
    for piece in pieces:
        cid = piece.cycle_id(trip)
        out.add_cycle(cid, piece, {"source_file": rel, "speed_unit": unit})
    return out


def ingest_csv_files(
    paths: Sequence[Path], base: Path, *, ids: dict[str, str] | None = None, skip_bad: bool = False
) -> Ingested:
    """Ingest several single-trip CSVs (``ids`` maps a file stem to its cycle id)."""
    out = Ingested()
    for path in paths:
        cid = (ids or {}).get(path.stem)
        try:
            ingest_single_csv(path, cycle_id=cid, base=base, out=out)
        except DataError as exc:
            if not skip_bad:
                raise
            out.log.add("skipped", "broken_file", source_file=_rel(path, base), detail=str(exc))
    return out
