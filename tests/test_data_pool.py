"""Loading API, pool selection and splits on a synthetic processed dataset in a temporary checkout."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from workbench.cycles import Cycle, accel_from_speed
from workbench.data import (
    DataError,
    Pool,
    Split,
    dataset_hash,
    list_cycles,
    load_cycle,
    load_cycles,
    load_pool,
    make_split,
)
from workbench.data.cleaning import CleanCycle
from workbench.data.figures import pool_profiles_figure
from workbench.data.ingest import Ingested, write_dataset
from workbench.data.pool import (
    build_manifest,
    check_pool,
    manifest_text,
    select_pool,
)
from workbench.data.store import load_catalog


def _trace(duration_s: int, cruise_m_per_s: float, n_stops: int) -> np.ndarray:
    """Stop-and-go trace: ``n_stops + 1`` cruise segments at ``cruise_m_per_s`` with 2 m/s2 ramps."""
    seg = duration_s // (n_stops + 1)
    ramp = np.arange(0.0, cruise_m_per_s, 2.0)
    parts = []
    for _ in range(n_stops + 1):
        flat = max(seg - 2 * ramp.size - 40, 1)
        parts += [np.zeros(40), ramp, np.full(flat, cruise_m_per_s), ramp[::-1]]
    v = np.concatenate(parts)
    return np.concatenate([v, np.zeros(max(duration_s - v.size, 1))])


def _piece(v: np.ndarray) -> CleanCycle:
    return CleanCycle(v, 2, v.size + 1, 0, 0, 0, 0, (), False)


def _synthetic(n_vehicles: int = 26, per_vehicle: int = 2) -> Ingested:
    out = Ingested()
    rng = np.random.default_rng(7)
    for veh in range(n_vehicles):
        for k in range(per_vehicle):
            cruise = float(rng.uniform(8.0, 34.0))
            v = _trace(int(rng.integers(900, 1700)), cruise, int(rng.integers(0, 12)))
            cid = f"{1000 + veh}_1_{k + 1:03d}"
            out.add_cycle(
                cid, _piece(v), {"source_file": f"{1000 + veh}_1/x.csv", "vehicle": f"{1000 + veh}_1"}
            )
    return out


def _cert() -> Ingested:
    out = Ingested()
    out.add_cycle("udds", _piece(_trace(1370, 20.0, 16)), {"source_file": "udds.csv"})
    return out


@pytest.fixture()
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("WORKBENCH_ROOT", str(tmp_path))
    write_dataset("cmap", _synthetic(), source="synthetic")
    write_dataset("cert", _cert(), source="synthetic")
    return tmp_path


def test_load_cycle_and_accel_rule(root: Path) -> None:
    c = load_cycle("1003_1_002")
    assert c.cycle_id == "1003_1_002"
    np.testing.assert_array_equal(c.accel_m_per_s2, accel_from_speed(c.speed_m_per_s))
    assert load_cycle("1003_1_002") is c  # cached: repeated calls are look-ups
    assert [x.cycle_id for x in load_cycles(["1000_1_001", "1001_1_002"])] == ["1000_1_001", "1001_1_002"]
    assert len(list_cycles()) == 52


def test_cert_ids_resolve_from_cert_dataset(root: Path) -> None:
    assert load_cycle("udds").duration_s == load_cycle("udds", dataset="cmap").duration_s
    assert load_cycle("udds", dataset="anything").cycle_id == "udds"


def test_unknown_id_and_missing_store_errors(root: Path) -> None:
    with pytest.raises(DataError) as exc:
        load_cycle("1003_1_009")
    assert str(exc.value).startswith(
        "unknown cycle id '1003_1_009' in dataset 'cmap' (52 cycles; "
        "did you mean 1003_1_002, 1003_1_001, 1023_1_002?)"
    )
    assert "list them with `workbench data list --dataset cmap`" in str(exc.value)
    with pytest.raises(DataError) as exc:
        load_cycle("x", dataset="dvrpc")
    assert str(exc.value) == (
        f"dataset 'dvrpc' is not ingested ({root}/data/processed/dvrpc/cycles.parquet is missing; datasets "
        "present: cert, cmap); run `make data` (or `workbench data fetch && workbench data ingest`)"
    )


def test_reingest_invalidates_cache_and_changes_hash(root: Path) -> None:
    before = dataset_hash()
    assert len(before) == 16
    assert dataset_hash() == before
    write_dataset("cmap", _synthetic(n_vehicles=24), source="synthetic")
    assert len(list_cycles()) == 48
    assert dataset_hash() != before


def test_select_is_deterministic_and_follows_criteria(root: Path) -> None:
    catalog = load_catalog()
    pool, why = select_pool(catalog)
    again, _ = select_pool(catalog.sample(fraction=1.0, shuffle=True, seed=3))
    assert pool == again  # row order of the catalog does not matter
    assert len(pool.cycle_ids) == 22
    rows = {r["cycle_id"]: r for r in catalog.to_dicts()}
    tdc1, tdc2 = (rows[t] for t in pool.targets)
    assert tdc1["max_speed_m_per_s"] <= 25.0
    assert tdc2["vehicle"] != tdc1["vehicle"]
    urban = [r for r in rows.values() if r["max_speed_m_per_s"] <= 25.0 and 900 <= r["duration_s"] <= 1800]
    assert tdc1["stops_per_km"] == max(r["stops_per_km"] for r in urban)
    mixed = [
        r
        for r in rows.values()
        if r["idle_share"] >= 0.15 and 900 <= r["duration_s"] <= 1800 and r["vehicle"] != tdc1["vehicle"]
    ]
    assert tdc2["time_above_25_m_per_s_s"] == max(r["time_above_25_m_per_s_s"] for r in mixed) > 0
    assert len({rows[c]["vehicle"] for c in pool.cycle_ids}) == 22  # 26 vehicles: all distinct
    assert set(why) == {"TDC1", "TDC2"}


def test_select_errors_when_too_few_eligible(root: Path) -> None:
    with pytest.raises(DataError) as exc:
        select_pool(load_catalog(), size=60)
    assert str(exc.value) == "only 52 eligible cycles in dataset 'cmap', fewer than the pool size 60"


def test_manifest_roundtrip_and_check(root: Path) -> None:
    manifest = build_manifest()
    path = root / "data" / "pool.json"
    path.write_text(manifest_text(manifest))
    pool = load_pool()
    assert pool.cycle_ids == tuple(manifest["cycle_ids"])
    assert pool.targets == (manifest["targets"]["TDC1"], manifest["targets"]["TDC2"])
    assert load_pool("data/pool.json") == pool  # relative to the checkout
    assert check_pool() == []
    spare = next(c for c in list_cycles() if c not in manifest["cycle_ids"])
    edited = dict(manifest, cycle_ids=[*manifest["cycle_ids"][:-1], spare])
    path.write_text(json.dumps(edited))
    problems = check_pool()
    assert len(problems) == 1 and problems[0].startswith(f"{path}: 'cycle_ids' differs from a fresh")
    edited = dict(manifest, cycle_ids=[*manifest["cycle_ids"], "9999_1_001"])
    path.write_text(json.dumps(edited))
    assert check_pool(size=22)[0] == "pool ids missing from dataset 'cmap': 9999_1_001"


POOL = Pool(
    cycle_ids=tuple(f"c{k:02d}" for k in range(22)),
    targets=("c00", "c01"),
    criteria={},
)


def test_split_excluding_targets_is_disjoint_and_deterministic() -> None:
    split = make_split(POOL, 20, include_targets=False)
    assert isinstance(split, Split)
    assert set(split.source_ids) == set(POOL.cycle_ids) - {"c00", "c01"}
    assert split.target_ids == ("c00", "c01")
    assert make_split(POOL, 20, include_targets=False) == split
    small = make_split(POOL, 5, include_targets=False, seed=1)
    assert len(small.source_ids) == 5 and not set(small.source_ids) & set(small.target_ids)
    assert small.source_ids == tuple(c for c in POOL.cycle_ids if c in small.source_ids)  # pool order
    assert make_split(POOL, 5, include_targets=False, seed=2).split_id != small.split_id


def test_split_including_targets() -> None:
    split = make_split(POOL, 20, include_targets=True)
    assert len(split.source_ids) == 20
    assert {"c00", "c01"} <= set(split.source_ids)
    custom = make_split(POOL, 5, include_targets=True, targets=["c05"], seed=3)
    assert "c05" in custom.source_ids and custom.target_ids == ("c05",)


def test_split_id_is_stable() -> None:
    # a changed hash silently breaks the link between logged runs and their cycles: pin it
    assert make_split(POOL, 10, include_targets=False, seed=0).split_id == "fe916e9ac9d7"


def test_split_errors() -> None:
    with pytest.raises(DataError) as exc:
        make_split(POOL, 21, include_targets=False)
    assert str(exc.value) == (
        "the pool is too small: n_source=21 with include_targets=False needs 21 non-target cycles but the "
        "pool has 20 (pool size 22, 2 targets); select a bigger pool with `workbench data select --size N`"
    )
    with pytest.raises(DataError) as exc:
        make_split(POOL, 1, include_targets=True)
    assert str(exc.value) == "n_source=1 is invalid: it must be >= 2 (the targets are included)"
    with pytest.raises(DataError) as exc:
        make_split(POOL, 5, include_targets=False, targets=["zz"])
    assert str(exc.value) == "targets ['zz'] are not in the pool (22 cycles)"


def test_pool_profiles_figure() -> None:
    cycles = [load_cycle_like(k) for k in range(3)]
    fig = pool_profiles_figure(cycles, targets=("s1",))
    assert len(fig.data) == 6
    names = [t.name for t in fig.data if t.showlegend]
    assert names == ["Cycle 1 s0", "TDC1 s1", "Cycle 3 s2"]
    np.testing.assert_array_equal(fig.data[2].y, cycles[1].speed_m_per_s)
    np.testing.assert_array_equal(fig.data[3].y, cycles[1].accel_m_per_s2)
    assert fig.layout.yaxis.title.text == "speed [m/s]"
    assert [t.line.color for t in fig.data[0::2]] == [
        t.line.color for t in fig.data[1::2]
    ]  # one colour per cycle
    assert len({t.line.color for t in fig.data}) == 3


def load_cycle_like(k: int) -> Cycle:
    return Cycle.from_speed(f"s{k}", _trace(300 + 100 * k, 10.0 + k, 2))
