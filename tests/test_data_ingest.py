"""Ingest of TSDC-layout and single-trip CSV fixtures written here: exact outputs and exact error messages."""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from workbench.cycles import accel_from_speed
from workbench.data.cleaning import QUALITY_COLUMNS, QualityLog, clean_trip
from workbench.data.errors import DataError
from workbench.data.ingest import Ingested, ingest_path, ingest_tsdc, write_dataset
from workbench.data.readers import MPH_TO_M_PER_S
from workbench.data.writer import CATALOG_COLUMNS

DAY = "2007-01-01"
DAY_HEADER = "timestamp,cycle_sec,timestep,speed_mph,accel_meters_ps"


def _ramp(a: float, b: float, step: float) -> list[float]:
    return [float(x) for x in np.arange(a, b + step / 2, step)]


# trip name -> (start time, sample offsets in s, speeds in mph)
CLEAN = (
    "08:00:00",
    list(range(60)),
    [0.0] * 3 + _ramp(0, 28, 2) + [30.0] * 20 + _ramp(28, 0, -2) + [0.0] * 7,
)
STOP_GAP = ("09:00:00", [*range(30), *range(70, 100)], _ramp(0, 28, 2) + _ramp(28, 0, -2) + _ramp(0, 58, 2))
MOVING_GAP = ("10:00:00", [*range(20), *range(34, 54)], _ramp(1, 20, 1) + _ramp(35, 16, -1))
SPIKE = ("11:00:00", list(range(60)), _ramp(0, 20, 2) + [20.0] * 19 + [60.0] + [20.0] * 19 + _ramp(18, 0, -2))
SPLIT = ("12:00:00", [*range(40), *range(100, 140)], _ramp(0.5, 20, 0.5) + _ramp(20, 0.5, -0.5))
SHORT = ("13:00:00", list(range(10)), _ramp(0, 18, 2))
PARKED = ("14:00:00", list(range(40)), [0.0] * 40)
TRIPS = (CLEAN, STOP_GAP, MOVING_GAP, SPIKE, SPLIT, SHORT, PARKED)


def _ts(clock: str, offset: int) -> str:
    t = dt.datetime.fromisoformat(f"{DAY} {clock}") + dt.timedelta(seconds=offset)
    return t.strftime("%Y-%m-%d %H:%M:%S")


def _trapezoid_miles(offsets: Sequence[int], mph: Sequence[float]) -> float:
    return float(np.trapezoid(np.asarray(mph) / 3600.0, np.asarray(offsets, dtype=float)))


def write_vehicle(
    root: Path, name: str = "100_1", trips: Sequence[tuple[str, list[int], list[float]]] = TRIPS
) -> Path:
    """A TSDC vehicle folder: trips.csv plus one day file holding every trip (and idle rows between)."""
    vdir = root / name
    vdir.mkdir(parents=True)
    sampno, vehno = name.split("_")
    rows = [DAY_HEADER]
    trip_rows = ["sampno,vehno,day_id,trip_id,start_ts,end_ts,distance_total,max_speed"]
    prev: dt.datetime | None = None
    for k, (clock, offsets, mph) in enumerate(trips, start=1):
        assert len(offsets) == len(mph), (clock, len(offsets), len(mph))
        for off, v in zip(offsets, mph, strict=True):
            ts = dt.datetime.fromisoformat(_ts(clock, off))
            step = 1 if prev is None else int((ts - prev).total_seconds())
            rows.append(f"{ts:%Y-%m-%d %H:%M:%S},{off},{step},{v!r},0.0")
            prev = ts
        trip_rows.append(
            f"{sampno},{vehno},1,{k},{_ts(clock, offsets[0])},{_ts(clock, offsets[-1])},"
            f"{_trapezoid_miles(offsets, mph)!r},{max(mph)}"
        )
    (vdir / "trips.csv").write_text("\n".join(trip_rows) + "\n")
    (vdir / f"{DAY}.csv").write_text("\n".join(rows) + "\n")
    return vdir


def _line_of(trip: tuple[str, list[int], list[float]], offset: int) -> int:
    """Line in the day file of the sample of ``trip`` at ``offset`` (header is line 1)."""
    before = 0
    for t in TRIPS:
        if t is trip:
            return 2 + before + trip[1].index(offset)
        before += len(t[1])
    raise AssertionError


@pytest.fixture()
def tsdc(tmp_path: Path) -> Path:
    root = tmp_path / "tsdc"
    write_vehicle(root)
    return root


@pytest.fixture()
def ingested(tsdc: Path) -> Ingested:
    return ingest_tsdc(tsdc)


def test_trip_ids_durations_and_rejections(ingested: Ingested) -> None:
    durations = {cid: v.size for cid, v in ingested.cycles.items()}
    assert durations == {
        "100_1_001": 60,
        "100_1_002": 100,
        "100_1_003": 54,
        "100_1_004": 60,
        "100_1_005a": 40,
        "100_1_005b": 40,
    }
    q = ingested.log.to_frame()
    rejected = q.filter(pl.col("action") == "rejected").select("trip", "reason", "line", "detail").rows()
    assert rejected == [
        ("100_1_006", "too_short", _line_of(SHORT, 0), "10 s < 30 s"),
        ("100_1_007", "never_moves", _line_of(PARKED, 0), "speed never reaches 0.1 m/s"),
    ]


def test_clean_trip_is_unchanged_and_matches_trips_csv(ingested: Ingested) -> None:
    v = ingested.cycles["100_1_001"]
    np.testing.assert_array_equal(v, np.asarray(CLEAN[2]) * MPH_TO_M_PER_S)
    row = next(r for r in ingested.catalog if r["cycle_id"] == "100_1_001")
    assert row["quality_flags"] == []
    assert row["n_repaired_samples"] == 0
    assert row["largest_gap_filled_s"] == 0
    assert row["reported_distance_m"] == pytest.approx(row["distance_m"], rel=1e-12)
    assert row["vehicle"] == "100_1"
    assert row["date"] == DAY
    assert row["start_ts"] == f"{DAY} 08:00:00"
    assert (row["first_line"], row["last_line"]) == (2, 61)
    assert row["n_stops"] == 1  # the arrival stop; the initial idle is not a stop
    assert row["idle_share"] == pytest.approx(12 / 60)  # 3 + 1 (ramp starts at 0) + 1 (ramp ends at 0) + 7
    q = ingested.log.to_frame().filter(pl.col("cycle_id") == "100_1_001")
    assert q.height == 0


def test_stop_gap_is_zero_filled_and_reported_per_sample(ingested: Ingested) -> None:
    v = ingested.cycles["100_1_002"]
    np.testing.assert_array_equal(v[30:70], np.zeros(40))
    q = ingested.log.to_frame().filter(pl.col("cycle_id") == "100_1_002")
    assert q["reason"].unique().to_list() == ["stop_gap_zero_filled"]
    assert q["t_s"].to_list() == list(range(30, 70))
    assert set(q["line"].to_list()) == {_line_of(STOP_GAP, 70)}
    assert q["value_after"].to_list() == [0.0] * 40
    row = next(r for r in ingested.catalog if r["cycle_id"] == "100_1_002")
    assert row["largest_gap_filled_s"] == 41
    assert row["n_repaired_samples"] == 40
    assert row["quality_flags"] == ["stop_gap_zero_filled"]
    assert row["reported_distance_m"] == pytest.approx(row["distance_m"], rel=1e-12)


def test_moving_gap_is_interpolated_linearly(ingested: Ingested) -> None:
    v = ingested.cycles["100_1_003"]
    # samples at t=19 (20 mph) and t=34 (35 mph): the 14 filled seconds are (t + 1) mph
    np.testing.assert_allclose(v[20:34], (np.arange(20, 34) + 1.0) * MPH_TO_M_PER_S, rtol=1e-12)
    q = ingested.log.to_frame().filter(pl.col("cycle_id") == "100_1_003")
    assert q["reason"].unique().to_list() == ["moving_gap_interpolated"]
    assert q["t_s"].to_list() == list(range(20, 34))
    assert q["detail"].unique().to_list() == ["gap of 15 s"]


def test_gps_spike_is_repaired_and_violations_counted_before(ingested: Ingested) -> None:
    v = ingested.cycles["100_1_004"]
    assert v[30] == pytest.approx(20.0 * MPH_TO_M_PER_S)
    a = accel_from_speed(v)
    assert np.max(np.abs(a)) <= 5.0
    q = ingested.log.to_frame().filter(pl.col("cycle_id") == "100_1_004")
    spike = q.filter(pl.col("reason") == "gps_spike")
    assert spike.select("t_s", "line", "value_before", "value_after").rows() == [
        (30, _line_of(SPIKE, 30), 60.0 * MPH_TO_M_PER_S, 20.0 * MPH_TO_M_PER_S)
    ]
    viol = q.filter(pl.col("action") == "violation")
    assert viol.select("reason", "t_s").rows() == [
        ("accel_out_of_eq8_bounds", 29),
        ("accel_out_of_eq8_bounds", 30),
    ]
    assert viol["value_before"].to_list() == pytest.approx([40 * MPH_TO_M_PER_S, -40 * MPH_TO_M_PER_S])
    row = next(r for r in ingested.catalog if r["cycle_id"] == "100_1_004")
    assert (row["n_accel_out_of_bounds"], row["n_speed_out_of_bounds"], row["n_repaired_samples"]) == (
        2,
        0,
        1,
    )
    assert row["quality_flags"] == ["gps_spike"]


def test_long_moving_gap_splits_the_trip(ingested: Ingested) -> None:
    q = ingested.log.to_frame()
    split = q.filter(pl.col("action") == "split")
    assert split.select("trip", "reason", "line", "t_s", "detail").rows() == [
        (
            "100_1_005",
            "long_moving_gap",
            _line_of(SPLIT, 100),
            39,
            "moving gap of 61 s > 20 s between t=39 s and t=100 s",
        )
    ]
    np.testing.assert_array_equal(ingested.cycles["100_1_005a"], np.asarray(SPLIT[2][:40]) * MPH_TO_M_PER_S)
    np.testing.assert_array_equal(ingested.cycles["100_1_005b"], np.asarray(SPLIT[2][40:]) * MPH_TO_M_PER_S)
    rows = {r["cycle_id"]: r for r in ingested.catalog}
    assert rows["100_1_005a"]["quality_flags"] == ["split"]
    assert rows["100_1_005a"]["reported_distance_m"] is None  # trips.csv's distance covers both pieces


def test_written_dataset_schema_and_accel_rule(ingested: Ingested, tmp_path: Path) -> None:
    summary = write_dataset("fixture", ingested, source="test", out_root=tmp_path / "processed")
    out = tmp_path / "processed" / "fixture"
    store = pl.read_parquet(out / "cycles.parquet")
    assert store.columns == ["cycle_id", "t_s", "speed_m_per_s", "accel_m_per_s2"]
    assert store.height == summary.n_rows == 60 + 100 + 54 + 60 + 40 + 40
    for cid, part in store.partition_by("cycle_id", as_dict=True, maintain_order=True).items():
        np.testing.assert_array_equal(
            part["accel_m_per_s2"].to_numpy(), accel_from_speed(part["speed_m_per_s"])
        )
        assert part["t_s"].to_list() == list(range(part.height)), cid
    catalog = pl.read_parquet(out / "catalog.parquet")
    assert tuple(catalog.columns) == CATALOG_COLUMNS
    assert catalog["cycle_id"].to_list() == sorted(ingested.cycles)
    quality = pl.read_parquet(out / "quality.parquet")
    assert tuple(quality.columns) == QUALITY_COLUMNS
    assert (summary.n_cycles, summary.n_rejected) == (6, 2)


# --- broken files


def _day_file(root: Path) -> Path:
    return root / "100_1" / f"{DAY}.csv"


def _edit_line(path: Path, line: int, new: str) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = new
    path.write_text("\n".join(lines) + "\n")


def test_missing_column_names_file_line_column(tsdc: Path) -> None:
    day = _day_file(tsdc)
    _edit_line(day, 1, "timestamp,cycle_sec,timestep,speed,accel_meters_ps")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == (
        f"{day}, line 1, column 'speed_mph': missing column (header has: timestamp, cycle_sec, timestep, "
        "speed, accel_meters_ps; needs: timestamp, speed_mph)"
    )


def test_non_numeric_speed(tsdc: Path) -> None:
    day = _day_file(tsdc)
    _edit_line(day, 5, f"{DAY} 08:00:03,3,1,abc,0.0")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == f"{day}, line 5, column 'speed_mph': non-numeric value 'abc', expected a number"


def test_unparseable_timestamp(tsdc: Path) -> None:
    day = _day_file(tsdc)
    _edit_line(day, 4, "2007-13-45 99:00:00,2,1,0.0,0.0")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == (
        f"{day}, line 4, column 'timestamp': unparseable timestamp '2007-13-45 99:00:00', "
        "expected YYYY-MM-DD HH:MM:SS"
    )


def test_duplicated_timestamp(tsdc: Path) -> None:
    day = _day_file(tsdc)
    _edit_line(day, 6, f"{DAY} 08:00:03,3,1,0.0,0.0")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == (
        f"{day}, line 6, column 'timestamp': duplicated timestamp '{DAY} 08:00:03' (same as line 5)"
    )


def test_out_of_order_timestamp(tsdc: Path) -> None:
    day = _day_file(tsdc)
    _edit_line(day, 6, f"{DAY} 07:59:00,3,1,0.0,0.0")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == (
        f"{day}, line 6, column 'timestamp': timestamp '{DAY} 07:59:00' is earlier than "
        f"'{DAY} 08:00:03' on line 5"
    )


def test_empty_and_header_only_files(tsdc: Path) -> None:
    day = _day_file(tsdc)
    day.write_text("")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == f"{day}, line 1: empty file (no header)"
    day.write_text(DAY_HEADER + "\n")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == f"{day}, line 2: empty file (a header but no data rows)"


def test_ragged_row(tsdc: Path) -> None:
    day = _day_file(tsdc)
    _edit_line(day, 3, f"{DAY} 08:00:01,1,1,0.0,0.0,9")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value).startswith(
        f"{day}, line 3: 6 fields where the header has 5: '{DAY} 08:00:01,1,1,0.0,0.0,9' (ComputeError:"
    )


def test_broken_trips_csv_row(tsdc: Path) -> None:
    trips = tsdc / "100_1" / "trips.csv"
    lines = trips.read_text().splitlines()
    fields = lines[2].split(",")
    fields[5] = f"{DAY} 08:59:00"  # end before start
    lines[2] = ",".join(fields)
    trips.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError) as exc:
        ingest_tsdc(tsdc)
    assert str(exc.value) == (
        f"{trips}, line 3, column 'end_ts': end_ts '{DAY} 08:59:00' is earlier than start_ts '{DAY} 09:00:00'"
    )


def test_skip_bad_reports_and_skips(tsdc: Path) -> None:
    write_vehicle(tsdc, "200_1", trips=(CLEAN,))
    day = _day_file(tsdc)
    _edit_line(day, 5, f"{DAY} 08:00:03,3,1,abc,0.0")
    with pytest.raises(DataError):
        ingest_tsdc(tsdc)
    result = ingest_tsdc(tsdc, skip_bad=True)
    assert sorted(result.cycles) == ["200_1_001"]
    q = result.log.to_frame()
    skipped = q.filter(pl.col("action") == "skipped")
    assert skipped.select("source_file", "reason", "detail").rows() == [
        (
            f"100_1/{DAY}.csv",
            "broken_file",
            f"{day}, line 5, column 'speed_mph': non-numeric value 'abc', expected a number",
        )
    ]
    rejected = q.filter(pl.col("action") == "rejected")
    assert rejected["reason"].unique().to_list() == ["source_file_skipped"]
    assert rejected["trip"].to_list() == [f"100_1_{k:03d}" for k in range(1, 8)]


def test_trip_spanning_midnight_and_trip_without_rows(tmp_path: Path) -> None:
    vdir = tmp_path / "tsdc" / "300_1"
    vdir.mkdir(parents=True)
    (vdir / "trips.csv").write_text(
        "sampno,vehno,start_ts,end_ts,distance_total\n"
        "300,1,2007-01-01 23:59:30,2007-01-02 00:00:29,0.1\n"
        "300,1,2007-01-02 05:00:00,2007-01-02 05:10:00,1.0\n"
    )
    speeds = [float(min(k, 59 - k)) for k in range(60)]
    stamps = [dt.datetime(2007, 1, 1, 23, 59, 30) + dt.timedelta(seconds=k) for k in range(60)]
    for day in ("2007-01-01", "2007-01-02"):
        rows = [
            f"{t:%Y-%m-%d %H:%M:%S},{v!r}"
            for t, v in zip(stamps, speeds, strict=True)
            if str(t.date()) == day
        ]
        (vdir / f"{day}.csv").write_text("timestamp,speed_mph\n" + "\n".join(rows) + "\n")
    result = ingest_tsdc(tmp_path / "tsdc")
    np.testing.assert_array_equal(result.cycles["300_1_001"], np.asarray(speeds) * MPH_TO_M_PER_S)
    row = result.catalog[0]
    assert (row["source_file"], row["date"], row["first_line"], row["last_line"]) == (
        "300_1/2007-01-01.csv",
        "2007-01-01",
        2,
        31,  # line 31 of the next day's file
    )
    rejected = result.log.to_frame().filter(pl.col("action") == "rejected")
    assert rejected.select("trip", "reason", "source_file", "line", "detail").rows() == [
        (
            "300_1_002",
            "no_samples",
            "300_1/trips.csv",
            3,
            "no day-file rows between 2007-01-02 05:00:00 and 2007-01-02 05:10:00",
        )
    ]


# --- single-trip CSVs

SPEED_M_PER_S = np.concatenate([np.linspace(0.0, 15.0, 16), np.full(20, 15.0), np.linspace(15.0, 0.0, 16)])


@pytest.mark.parametrize(
    ("header", "factor"),
    [
        ("time_s,speed_mps", 1.0),
        ("t,speed (km/h)", 3.6),
        ("seconds,Speed_kmh", 3.6),
        ("time,speed_mph,accel_mphps", 1.0 / MPH_TO_M_PER_S),
        ("cycSecs,cycMps,cycGrade,cycRoadType", 1.0),
    ],
)
def test_single_trip_csv_units(tmp_path: Path, header: str, factor: float) -> None:
    ncols = header.count(",") + 1
    rows = [header] + [
        ",".join([str(k), repr(float(v * factor))] + ["0"] * (ncols - 2)) for k, v in enumerate(SPEED_M_PER_S)
    ]
    path = tmp_path / "My Trip.csv"
    path.write_text("\n".join(rows) + "\n")
    result = ingest_path(path)
    assert list(result.cycles) == ["my_trip"]
    np.testing.assert_allclose(result.cycles["my_trip"], SPEED_M_PER_S, rtol=1e-12, atol=1e-12)


def test_single_trip_csv_with_datetimes_and_gap(tmp_path: Path) -> None:
    rows = ["timestamp,speed_kph"]
    rows += [f"{_ts('08:00:00', k)},{float(v) * 3.6!r}" for k, v in enumerate(SPEED_M_PER_S[:20])]
    rows += [
        f"{_ts('08:00:00', k + 10)},{float(v) * 3.6!r}" for k, v in enumerate(SPEED_M_PER_S[20:], start=20)
    ]
    path = tmp_path / "dated.csv"
    path.write_text("\n".join(rows) + "\n")
    result = ingest_path(path)
    v = result.cycles["dated"]
    assert v.size == SPEED_M_PER_S.size + 10
    np.testing.assert_allclose(v[20:30], 15.0)  # 11 s gap at 15 m/s: interpolated at 15 m/s
    q = result.log.to_frame()
    assert q["reason"].unique().to_list() == ["moving_gap_interpolated"]
    assert q["line"].unique().to_list() == [22]


def test_repairs_of_split_pieces_carry_their_own_cycle_id(tmp_path: Path) -> None:
    # piece a: a 6 s moving gap at 10 m/s; piece b (after a 56 s moving gap): a GPS spike at t=20
    t = [*range(20), *range(25, 45), *range(100, 140)]
    v = [10.0] * 40 + [10.0] * 20 + [30.0] + [10.0] * 19
    path = tmp_path / "two.csv"
    path.write_text("time_s,speed_mps\n" + "".join(f"{a},{b}\n" for a, b in zip(t, v, strict=True)))
    q = ingest_path(path).log.to_frame()
    assert q.filter(pl.col("action") == "repaired").select("cycle_id", "reason", "t_s").unique().sort(
        "cycle_id", "t_s"
    ).rows() == [
        *(("twoa", "moving_gap_interpolated", k) for k in range(20, 25)),
        ("twob", "gps_spike", 20),
    ]
    assert q.filter(pl.col("action") == "violation")["cycle_id"].unique().to_list() == ["twob"]


def test_single_trip_csv_errors(tmp_path: Path) -> None:
    path = tmp_path / "x.csv"
    path.write_text("time_s,speed\n0,1\n1,2\n")
    with pytest.raises(DataError) as exc:
        ingest_path(path)
    assert str(exc.value) == (
        f"{path}, line 1: no speed column with a unit in its name (header has: time_s, speed); "
        "name it e.g. speed_mph, speed_kmh or speed_mps"
    )
    path.write_text("time_s,speed_mph,speed_kmh\n0,1,1.6\n1,2,3.2\n")
    with pytest.raises(DataError) as exc:
        ingest_path(path)
    assert str(exc.value) == (
        f"{path}, line 1, column 'speed_kmh': more than one speed column (speed_mph, speed_kmh); "
        "keep exactly one"
    )
    path.write_text("clock,speed_mph\n0,1\n1,2\n")
    with pytest.raises(DataError) as exc:
        ingest_path(path)
    assert str(exc.value).startswith(
        f"{path}, line 1: no time column (header has: clock, speed_mph; expected one of"
    )
    path.write_text("time_s,speed_mph\n0,1\n0.5,2\n")
    with pytest.raises(DataError) as exc:
        ingest_path(path)
    assert str(exc.value) == f"{path}, line 3, column 'time_s': time '0.5' is not a whole second (1 Hz)"
    path.write_text("time_s,speed_mph\n0,1\n1,\n")
    with pytest.raises(DataError) as exc:
        ingest_path(path)
    assert str(exc.value) == f"{path}, line 3, column 'speed_mph': missing value, expected a number"


# --- cleaning rules


def _clean(v: Sequence[float], t: Sequence[int] | None = None) -> tuple[list[np.ndarray], pl.DataFrame]:
    log = QualityLog()
    t_arr = np.arange(len(v), dtype=np.int64) if t is None else np.asarray(t, dtype=np.int64)
    pieces = clean_trip(t_arr, np.asarray(v, dtype=float), t_arr + 2, trip="x", source_file="x.csv", log=log)
    return [p.speed_m_per_s for p in pieces], log.to_frame()


def test_speed_above_bound_is_counted_then_clipped_and_rate_limited() -> None:
    v = [0.0] + [4.0 * k for k in range(1, 12)] + [48.0] * 20 + [30.0 - 3 * k for k in range(11)]
    (out,), q = _clean(v)
    assert out.max() == 45.0
    assert np.max(np.abs(np.diff(out))) <= 5.0 + 1e-12
    assert q.filter(pl.col("reason") == "speed_out_of_eq8_bounds")["t_s"].to_list() == list(range(12, 32))
    assert q.filter(pl.col("reason") == "accel_out_of_eq8_bounds")["t_s"].to_list() == [31]  # 48 -> 30
    clipped = q.filter(pl.col("reason") == "speed_clipped")
    assert clipped["t_s"].to_list() == list(range(12, 32))
    assert set(clipped["value_before"].to_list()) == {48.0}
    limited = q.filter(pl.col("reason") == "accel_limited")
    assert limited.select("t_s", "value_before", "value_after").rows() == [
        (32, 30.0, 40.0),
        (33, 27.0, 35.0),
        (34, 24.0, 30.0),
        (35, 21.0, 25.0),
        (36, 18.0, 20.0),
    ]


def test_negative_speed_set_to_zero() -> None:
    v = [0.0, -0.5] + [float(k) for k in range(1, 40)]
    (out,), q = _clean(v)
    assert out[1] == 0.0
    assert q.filter(pl.col("reason") == "negative_speed").select(
        "t_s", "value_before", "value_after"
    ).rows() == [(1, -0.5, 0.0)]
    assert q.filter(pl.col("reason") == "speed_out_of_eq8_bounds")["t_s"].to_list() == [1]


def test_long_stop_gap_splits_and_short_piece_is_rejected() -> None:
    t = [*range(40), *range(700, 710)]
    v = [float(min(k, 39 - k)) for k in range(40)] + [0.0, 1.0, 2.0, 3.0, 2.0, 1.0, 0.5, 0.5, 0.0, 0.0]
    pieces, q = _clean(v, t)
    assert [p.size for p in pieces] == [40]
    t2 = [*range(10), *range(700, 740)]
    v2 = [0.0, 1.0, 2.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0] + [float(min(k, 39 - k)) for k in range(40)]
    log = QualityLog()
    t2_arr = np.asarray(t2, dtype=np.int64)
    (kept,) = clean_trip(t2_arr, np.asarray(v2), t2_arr + 2, trip="y", source_file="y.csv", log=log)
    assert kept.cycle_id("y") == "yb"  # the rejected first piece keeps its letter
    assert q.filter(pl.col("action") == "split")["reason"].to_list() == ["long_stop_gap"]
    assert q.filter(pl.col("action") == "rejected").select("trip", "reason").rows() == [
        ("x piece 2", "too_short")
    ]
