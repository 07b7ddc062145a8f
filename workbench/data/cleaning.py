"""The ingest's cleaning rules: one trip's samples in, validated 1 Hz cycles and quality-report rows out.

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

:class:`Ingested` holds what the readers (:mod:`workbench.data.readers`) make of the cleaned trips (cycles,
catalog rows with :func:`cycle_stats`, the quality log, the input hashes) until the writer
(:mod:`workbench.data.writer`) stores it.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl

from workbench.cycles import ACCEL_MAX_M_PER_S2, DT_S, SPEED_MAX_M_PER_S, FloatArray, accel_from_speed
from workbench.data.errors import DataError

IntArray = npt.NDArray[np.int64]

STOPPED_SPEED_M_PER_S = 0.1  # slower than this counts as standing still
MAX_STOP_GAP_S = 600  # stop gaps up to 10 min are filled with zeros
MAX_MOVING_GAP_S = 20  # moving gaps up to 20 s are interpolated (TSDC's moving gaps are 15 s)
SPIKE_ACCEL_M_PER_S2 = 4.0  # a jump this large away and straight back within 2 s is a GPS spike
SPIKE_PASSES = 3
MIN_CYCLE_S = 30  # shorter trips or pieces are rejected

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

    def reject(reason: str, detail: str) -> None:
        log.add("rejected", reason, source_file=source_file, line=int(lines[0]), trip=trip, detail=detail)

    if n < MIN_CYCLE_S:
        reject("too_short", f"{n} s < {MIN_CYCLE_S} s")
        return None
    if _is_stopped(v_raw).all():
        reject("never_moves", f"speed never reaches {STOPPED_SPEED_M_PER_S} m/s")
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
# the cleaned result of one ingest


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
