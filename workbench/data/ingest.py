"""``workbench data ingest``: turn TSDC downloads and single-trip CSVs into a validated cycle store.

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

Cleaning rules (applied in this order to every trip)
---------------------------------------------------
1. **Gaps.** A step of ``dt > 1`` s between two samples is a gap. A gap whose two end samples are both
   slower than ``STOPPED_SPEED_M_PER_S`` is a *stop gap* (TSDC compresses stops): it is filled with zeros if
   ``dt <= MAX_STOP_GAP_S``. Any other gap is a *moving gap*: it is linearly interpolated if
   ``dt <= MAX_MOVING_GAP_S``. Longer gaps **split** the trip; each piece becomes its own cycle (ids get a
   suffix ``a``, ``b``, ...). Filling reproduces TSDC's own ``distance_total`` (trapezoid rule over the
   gap), so clean trips agree with ``trips.csv`` to rounding.
2. **Rejection.** A trip or piece with fewer than ``MIN_CYCLE_S`` samples, or never faster than
   ``STOPPED_SPEED_M_PER_S``, is rejected. A trip whose time window touches a day file that ``--skip-bad``
   skipped is rejected, and a trip without samples in its window is rejected.
3. **Bounds of eq. (8)** (``v in [0, 45] m/s``, ``a in [-5, 5] m/s2``) are *counted* on the gap-filled
   trace before anything is clipped (catalog columns ``n_speed_out_of_bounds``, ``n_accel_out_of_bounds``).
4. **Negative speeds** are set to 0.
5. **GPS spikes**: a sample whose backward and forward accelerations both exceed
   ``SPIKE_ACCEL_M_PER_S2`` in magnitude with opposite signs (a jump away and straight back) is replaced
   by the mean of its two neighbours (up to ``SPIKE_PASSES`` passes).
6. **Clipping**: speed above 45 m/s is set to 45 m/s; then a forward pass limits every speed change to
   5 m/s per 1 s step (``v[k+1]`` clamped to ``v[k] +- 5``), so the recomputed acceleration lies in eq. (8).
7. Acceleration is recomputed from the cleaned speed with :func:`workbench.cycles.accel_from_speed`.

Nothing is dropped silently: every rejected trip, split, repaired sample and counted violation is a row
of the quality report (``quality.parquet``), with its source file and line.

Structurally broken files (missing columns, empty files, non-numeric speed, unparseable, duplicated or
out-of-order timestamps, ragged rows) stop the ingest with a :class:`DataError` naming file, line, column
and value, unless ``skip_bad`` is set: then the file is reported (action ``skipped``) and left out.

Cycle ids
---------
TSDC trips are ``<sampno>_<vehno>_<NNN>``, ``NNN`` the trip's rank by ``start_ts`` within its vehicle
(1-based, 3 digits); pieces of a split trip add ``a``, ``b``, ... Single-trip CSVs use the lower-cased
file stem; the certification cycles use the short ids of :mod:`workbench.data.cert`.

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
event, :data:`QUALITY_COLUMNS`) and ``provenance.json`` (input sha256, code version and git sha, rules).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as _dt
import hashlib
import itertools
import json
import os
import re
import subprocess
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl

from workbench import __version__
from workbench.cycles import DT_S, FloatArray, accel_from_speed
from workbench.data.cert import CERT_DATASET, CERT_FILE_IDS
from workbench.data.errors import DataError
from workbench.data.fetch import cert_dir, cmap_dir
from workbench.paths import processed_dir, project_root

IntArray = npt.NDArray[np.int64]

MPH_TO_M_PER_S = 0.44704  # exact: 1 mile = 1609.344 m, 1 h = 3600 s
KMH_TO_M_PER_S = 1.0 / 3.6
MILE_M = 1609.344

SPEED_MAX_M_PER_S = 45.0  # eq. (8)
ACCEL_MAX_M_PER_S2 = 5.0  # eq. (8)
STOPPED_SPEED_M_PER_S = 0.1  # slower than this counts as standing still
MAX_STOP_GAP_S = 600  # stop gaps up to 10 min are filled with zeros
MAX_MOVING_GAP_S = 20  # moving gaps up to 20 s are interpolated (TSDC's moving gaps are 15 s)
SPIKE_ACCEL_M_PER_S2 = 4.0  # a jump this large away and straight back within 2 s is a GPS spike
SPIKE_PASSES = 3
MIN_CYCLE_S = 30  # shorter trips or pieces are rejected

TIMESTAMP_FORMAT = "%Y-%m-%d %H:%M:%S"  # TSDC's; an ISO "T" separator is accepted too
STORE_FILE = "cycles.parquet"
CATALOG_FILE = "catalog.parquet"
QUALITY_FILE = "quality.parquet"
PROVENANCE_FILE = "provenance.json"

RULES: dict[str, float | int] = {
    "speed_max_m_per_s": SPEED_MAX_M_PER_S,
    "accel_max_m_per_s2": ACCEL_MAX_M_PER_S2,
    "stopped_speed_m_per_s": STOPPED_SPEED_M_PER_S,
    "max_stop_gap_s": MAX_STOP_GAP_S,
    "max_moving_gap_s": MAX_MOVING_GAP_S,
    "spike_accel_m_per_s2": SPIKE_ACCEL_M_PER_S2,
    "spike_passes": SPIKE_PASSES,
    "min_cycle_s": MIN_CYCLE_S,
}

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

QUALITY_SCHEMA: dict[str, pl.DataType] = {
    "action": pl.String(),  # rejected | split | repaired | violation | skipped
    "reason": pl.String(),
    "source_file": pl.String(),
    "line": pl.Int64(),
    "trip": pl.String(),
    "cycle_id": pl.String(),
    "t_s": pl.Int64(),
    "value_before": pl.Float64(),
    "value_after": pl.Float64(),
    "detail": pl.String(),
}
QUALITY_COLUMNS = tuple(QUALITY_SCHEMA)

_TIME_COLUMNS = ("time", "time_s", "t", "t_s", "secs", "seconds", "cycsecs", "cycle_sec", "timestamp")
_UNIT_PATTERNS: tuple[tuple[str, float, re.Pattern[str]], ...] = (
    ("mph", MPH_TO_M_PER_S, re.compile(r"mph")),
    ("km/h", KMH_TO_M_PER_S, re.compile(r"kph|kmh|km/h|km_h|kmph|km_per_h|kilometers?_per_hour")),
    ("m/s", 1.0, re.compile(r"mps|m/s|(?:^|[^a-z])m_s(?:$|[^a-z])|m_per_s|meters?_per_second")),
)


# --------------------------------------------------------------------------------------------------------
# quality report


class QualityLog:
    """Collects quality-report rows; vectorised adds keep per-sample rows cheap."""

    def __init__(self) -> None:
        self._chunks: list[dict[str, Any]] = []

    def add(
        self,
        action: str,
        reason: str,
        *,
        source_file: str,
        line: int | None = None,
        trip: str | None = None,
        cycle_id: str | None = None,
        t_s: int | None = None,
        value_before: float | None = None,
        value_after: float | None = None,
        detail: str = "",
    ) -> None:
        """Add one row."""
        self._chunks.append(
            {
                "action": [action],
                "reason": [reason],
                "source_file": [source_file],
                "line": [line],
                "trip": [trip],
                "cycle_id": [cycle_id],
                "t_s": [t_s],
                "value_before": [value_before],
                "value_after": [value_after],
                "detail": [detail],
            }
        )

    def add_samples(
        self,
        action: str,
        reason: str,
        *,
        source_file: str,
        lines: IntArray,
        trip: str,
        t_s: IntArray,
        value_before: FloatArray | None,
        value_after: FloatArray,
        detail: str = "",
    ) -> None:
        """Add one row per sample (arrays of equal length)."""
        n = int(t_s.size)
        if n == 0:
            return
        before: list[float | None] = [None] * n if value_before is None else value_before.tolist()
        self._chunks.append(
            {
                "action": [action] * n,
                "reason": [reason] * n,
                "source_file": [source_file] * n,
                "line": lines.tolist(),
                "trip": [trip] * n,
                "cycle_id": [None] * n,
                "t_s": t_s.tolist(),
                "value_before": before,
                "value_after": value_after.tolist(),
                "detail": [detail] * n,
                "_pending_id": True,
            }
        )

    def assign_cycle_id(self, span: tuple[int, int], cycle_id: str) -> None:
        """Set ``cycle_id`` on the rows of chunks ``span[0]:span[1]`` that have none yet."""
        for chunk in self._chunks[span[0] : span[1]]:
            if chunk.get("_pending_id"):
                chunk["cycle_id"] = [cycle_id] * len(chunk["action"])
                chunk.pop("_pending_id")

    def mark(self) -> int:
        """The current position; two marks make the ``span`` of :meth:`assign_cycle_id`."""
        return len(self._chunks)

    def to_frame(self) -> pl.DataFrame:
        """All rows as a DataFrame with :data:`QUALITY_SCHEMA`."""
        if not self._chunks:
            return pl.DataFrame(schema=QUALITY_SCHEMA)
        frames = [
            pl.DataFrame({k: v for k, v in c.items() if k in QUALITY_SCHEMA}, schema=QUALITY_SCHEMA)
            for c in self._chunks
        ]
        return pl.concat(frames, how="vertical")


# --------------------------------------------------------------------------------------------------------
# cleaning of one trip


@dataclasses.dataclass(frozen=True)
class CleanCycle:
    """One cleaned 1 Hz cycle plus what the catalog needs to know about its cleaning."""

    speed_m_per_s: FloatArray
    first_line: int
    last_line: int
    largest_gap_filled_s: int
    n_repaired_samples: int
    n_speed_out_of_bounds: int
    n_accel_out_of_bounds: int
    flags: tuple[str, ...]
    split: bool
    log_span: tuple[int, int] = (0, 0)  # chunks of the quality log that belong to this cycle
    piece: int = 0  # position of the piece in its (split) trip, 0-based; rejected pieces keep their place

    def cycle_id(self, trip_id: str) -> str:
        """``trip_id``, plus ``a``, ``b``, ... by piece position when the trip was split."""
        return trip_id + (chr(ord("a") + self.piece) if self.split else "")


def _is_stopped(v: FloatArray) -> npt.NDArray[np.bool_]:
    return np.asarray(np.abs(v) < STOPPED_SPEED_M_PER_S)


def clean_trip(
    t_s: IntArray,
    speed_m_per_s: FloatArray,
    lines: IntArray,
    *,
    trip: str,
    source_file: str,
    log: QualityLog,
) -> list[CleanCycle]:
    """Apply the module's cleaning rules to one trip; return the surviving pieces (see module docstring).

    ``t_s`` are whole seconds, strictly increasing; ``lines`` the source line of every sample.
    Every rejection, split and repair is written to ``log`` (repairs without a cycle id yet: the
    caller assigns it with :meth:`QualityLog.assign_cycle_id`).
    """
    t = np.asarray(t_s, dtype=np.int64)
    v = np.asarray(speed_m_per_s, dtype=np.float64)
    if t.size == 0:
        log.add("rejected", "no_samples", source_file=source_file, trip=trip, detail="no rows in the window")
        return []
    dt = np.diff(t)
    gap_idx = np.flatnonzero(dt > 1)  # gap between sample i and i+1
    stop_gap = _is_stopped(v[gap_idx]) & _is_stopped(v[gap_idx + 1])
    too_long = np.where(stop_gap, dt[gap_idx] > MAX_STOP_GAP_S, dt[gap_idx] > MAX_MOVING_GAP_S)
    cut_after = gap_idx[too_long]
    bounds = [0, *(int(i) + 1 for i in cut_after), int(t.size)]
    split = len(bounds) > 2
    for i in cut_after:
        kind = "stop" if _is_stopped(v[i : i + 2]).all() else "moving"
        limit = MAX_STOP_GAP_S if kind == "stop" else MAX_MOVING_GAP_S
        log.add(
            "split",
            f"long_{kind}_gap",
            source_file=source_file,
            line=int(lines[i + 1]),
            trip=trip,
            t_s=int(t[i] - t[0]),
            value_before=float(v[i]),
            value_after=float(v[i + 1]),
            detail=f"{kind} gap of {int(dt[i])} s > {limit} s between t={int(t[i] - t[0])} s and "
            f"t={int(t[i + 1] - t[0])} s",
        )
    pieces: list[CleanCycle] = []
    for p, (lo, hi) in enumerate(itertools.pairwise(bounds)):
        label = f"{trip} piece {p + 1}" if split else trip
        piece = _clean_piece(
            t[lo:hi], v[lo:hi], lines[lo:hi], trip=label, source_file=source_file, log=log, split=split
        )
        if piece is not None:
            pieces.append(dataclasses.replace(piece, piece=p))
    return pieces


def _clean_piece(
    t: IntArray,
    v_raw: FloatArray,
    lines: IntArray,
    *,
    trip: str,
    source_file: str,
    log: QualityLog,
    split: bool,
) -> CleanCycle | None:
    t_rel = t - t[0]
    n = int(t_rel[-1]) + 1
    if n < MIN_CYCLE_S:
        log.add(
            "rejected",
            "too_short",
            source_file=source_file,
            line=int(lines[0]),
            trip=trip,
            detail=f"{n} s < {MIN_CYCLE_S} s",
        )
        return None
    if _is_stopped(v_raw).all():
        log.add(
            "rejected",
            "never_moves",
            source_file=source_file,
            line=int(lines[0]),
            trip=trip,
            detail=f"speed never reaches {STOPPED_SPEED_M_PER_S} m/s",
        )
        return None
    log_start = log.mark()
    grid = np.arange(n, dtype=np.int64)
    v = np.interp(grid, t_rel, v_raw)
    # the source line of every grid sample: a filled sample inherits the line of the sample after the gap
    pos = np.searchsorted(t_rel, grid, side="left")
    grid_lines = lines[np.minimum(pos, lines.size - 1)]
    largest_gap = 0
    n_repaired = 0
    flags: list[str] = []
    dt = np.diff(t_rel)
    for i in np.flatnonzero(dt > 1):
        a, b = int(t_rel[i]) + 1, int(t_rel[i + 1])  # filled grid samples a..b-1
        largest_gap = max(largest_gap, int(dt[i]))
        stop = bool(_is_stopped(v_raw[i : i + 2]).all())
        if stop:
            v[a:b] = 0.0
        reason = "stop_gap_zero_filled" if stop else "moving_gap_interpolated"
        if reason not in flags:
            flags.append(reason)
        log.add_samples(
            "repaired",
            reason,
            source_file=source_file,
            lines=grid_lines[a:b],
            trip=trip,
            t_s=grid[a:b],
            value_before=None,
            value_after=v[a:b],
            detail=f"gap of {int(dt[i])} s",
        )
        n_repaired += b - a

    # eq. (8) bounds, counted before any clipping
    a_raw = accel_from_speed(v)
    n_speed_oob = int(np.count_nonzero((v < 0.0) | (v > SPEED_MAX_M_PER_S)))
    accel_oob = np.flatnonzero(np.abs(a_raw) > ACCEL_MAX_M_PER_S2)
    for idx, what, bad in (
        (np.flatnonzero((v < 0.0) | (v > SPEED_MAX_M_PER_S)), "speed_out_of_eq8_bounds", v),
        (accel_oob, "accel_out_of_eq8_bounds", a_raw),
    ):
        log.add_samples(
            "violation",
            what,
            source_file=source_file,
            lines=grid_lines[idx],
            trip=trip,
            t_s=grid[idx],
            value_before=bad[idx],
            value_after=bad[idx],
            detail="counted before clipping",
        )
    n_accel_oob = int(accel_oob.size)

    def repair(idx: IntArray, reason: str, new: Callable[[IntArray], FloatArray], detail: str) -> None:
        nonlocal n_repaired
        if idx.size == 0:
            return
        before = v[idx].copy()
        v[idx] = new(idx)
        log.add_samples(
            "repaired",
            reason,
            source_file=source_file,
            lines=grid_lines[idx],
            trip=trip,
            t_s=grid[idx],
            value_before=before,
            value_after=v[idx].copy(),
            detail=detail,
        )
        n_repaired += int(idx.size)
        if reason not in flags:
            flags.append(reason)

    repair(np.flatnonzero(v < 0.0), "negative_speed", lambda i: np.zeros(i.size), "set to 0 m/s")
    for _ in range(SPIKE_PASSES):
        d = np.diff(v)
        back, fwd = d[:-1], d[1:]  # around interior samples 1..n-2
        th = SPIKE_ACCEL_M_PER_S2 * DT_S
        hit = ((back > th) & (fwd < -th)) | ((back < -th) & (fwd > th))
        idx = np.flatnonzero(hit) + 1
        if idx.size == 0:
            break
        idx = idx[np.concatenate(([True], np.diff(idx) > 1))]  # never repair two neighbours in one pass
        repair(
            idx,
            "gps_spike",
            lambda i: 0.5 * (v[i - 1] + v[i + 1]),
            f"jump > {SPIKE_ACCEL_M_PER_S2} m/s2 and back; set to the mean of its neighbours",
        )
    repair(
        np.flatnonzero(v > SPEED_MAX_M_PER_S),
        "speed_clipped",
        lambda i: np.full(i.size, SPEED_MAX_M_PER_S),
        f"clipped to the eq. (8) bound {SPEED_MAX_M_PER_S} m/s",
    )
    step = ACCEL_MAX_M_PER_S2 * DT_S
    if np.any(np.abs(np.diff(v)) > step + 1e-12):
        limited = v.copy()
        for k in range(1, n):
            limited[k] = min(max(limited[k], limited[k - 1] - step), limited[k - 1] + step)
        changed = np.flatnonzero(limited != v)
        repair(
            changed,
            "accel_limited",
            lambda i: limited[i],
            f"speed change limited to {ACCEL_MAX_M_PER_S2} m/s per 1 s step (eq. (8))",
        )
    if split:
        flags.append("split")
    return CleanCycle(
        speed_m_per_s=v,
        first_line=int(lines[0]),
        last_line=int(lines[-1]),
        largest_gap_filled_s=largest_gap,
        n_repaired_samples=n_repaired,
        n_speed_out_of_bounds=n_speed_oob,
        n_accel_out_of_bounds=n_accel_oob,
        flags=tuple(flags),
        split=split,
        log_span=(log_start, log.mark()),
    )


# --------------------------------------------------------------------------------------------------------
# catalog statistics


def cycle_stats(speed_m_per_s: FloatArray) -> dict[str, float | int]:
    """Summary statistics of a cleaned 1 Hz speed trace (the catalog's numeric columns).

    ``pke_m_per_s2`` is the positive kinetic energy per unit mass and distance,
    ``sum(max(0, v[k+1]^2 - v[k]^2)) / distance``; a *stop* is a run of standstill samples entered from
    motion (the initial idle is not a stop).
    """
    v = speed_m_per_s
    distance_m = float(np.sum(0.5 * (v[1:] + v[:-1])) * DT_S)
    stopped = _is_stopped(v)
    n_stops = int(np.count_nonzero(stopped[1:] & ~stopped[:-1]))
    dke = np.diff(v**2)
    pke = float(np.sum(dke[dke > 0]) / distance_m) if distance_m > 0 else 0.0
    return {
        "duration_s": int(v.size),
        "distance_m": distance_m,
        "max_speed_m_per_s": float(v.max()),
        "mean_speed_m_per_s": float(v.mean()),
        "idle_share": float(stopped.mean()),
        "n_stops": n_stops,
        "stops_per_km": n_stops / (distance_m / 1000.0) if distance_m > 0 else 0.0,
        "pke_m_per_s2": pke,
        "time_above_25_m_per_s_s": int(np.count_nonzero(v > 25.0)),
    }


# --------------------------------------------------------------------------------------------------------
# reading files


@dataclasses.dataclass
class Ingested:
    """The cycles, catalog rows and quality log of one ingest, before they are written."""

    cycles: dict[str, FloatArray] = dataclasses.field(default_factory=dict)
    catalog: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    log: QualityLog = dataclasses.field(default_factory=QualityLog)
    inputs: dict[str, str] = dataclasses.field(default_factory=dict)  # relative path -> sha256

    def add_cycle(self, cycle_id: str, piece: CleanCycle, meta: dict[str, Any]) -> None:
        """Store one cleaned cycle and its catalog row; tag its pending quality rows with its id."""
        if cycle_id in self.cycles:
            raise DataError(f"duplicate cycle id {cycle_id!r} (from {meta.get('source_file')})")
        self.cycles[cycle_id] = piece.speed_m_per_s
        self.log.assign_cycle_id(piece.log_span, cycle_id)
        row: dict[str, Any] = {
            "cycle_id": cycle_id,
            "vehicle": None,
            "date": None,
            "start_ts": None,
            "reported_distance_m": None,
            **meta,
            "first_line": piece.first_line,
            "last_line": piece.last_line,
            **cycle_stats(piece.speed_m_per_s),
            "largest_gap_filled_s": piece.largest_gap_filled_s,
            "n_repaired_samples": piece.n_repaired_samples,
            "n_speed_out_of_bounds": piece.n_speed_out_of_bounds,
            "n_accel_out_of_bounds": piece.n_accel_out_of_bounds,
            "quality_flags": list(piece.flags),
        }
        self.catalog.append(row)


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
        if days & skipped_days:
            out.log.add(
                "rejected",
                "source_file_skipped",
                source_file=trips_rel,
                line=int(k) + 2,
                trip=trip_id,
                detail=f"its day file ({', '.join(sorted(days & skipped_days))}.csv) was skipped as broken",
            )
            continue
        lo, hi = np.searchsorted(ts_all, [s, e + 1])
        if hi <= lo:
            out.log.add(
                "rejected",
                "no_samples",
                source_file=trips_rel,
                line=int(k) + 2,
                trip=trip_id,
                detail=f"no day-file rows between {start_txt} and {str(trips['end_ts'][int(k)]).strip()}",
            )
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


# --------------------------------------------------------------------------------------------------------
# writing


def git_sha() -> str | None:
    """The checkout's commit (with ``-dirty`` when it has local changes), or None outside git."""
    try:
        sha = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=project_root()
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
            cwd=project_root(),
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return sha + ("-dirty" if dirty else "")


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
