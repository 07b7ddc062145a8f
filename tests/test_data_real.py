"""Checks on the fetched real data (TSDC CMAP subset and certification cycles)."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from workbench.data import list_cycles, load_cycle
from workbench.data.fetch import cmap_dir
from workbench.data.pool import build_manifest, check_pool, default_manifest_path, manifest_text
from workbench.data.store import load_catalog, load_quality

pytestmark = pytest.mark.realdata


def test_at_least_200_trips_ingested() -> None:
    catalog = load_catalog("cmap")
    assert catalog.height >= 200
    assert catalog["vehicle"].n_unique() == 22
    assert len(list_cycles("cmap")) == catalog.height


def test_distance_agrees_with_trips_csv_for_clean_trips() -> None:
    clean = load_catalog("cmap").filter(pl.col("reported_distance_m").is_not_null())
    assert clean.height >= 200
    rel = (clean["distance_m"] / clean["reported_distance_m"] - 1.0).abs()
    worst = clean.with_columns(rel=rel).sort("rel", descending=True).row(0, named=True)
    assert rel.max() < 0.02, worst


def test_every_trip_is_stored_or_reported() -> None:
    n_trips = sum(
        pl.scan_csv(p, infer_schema=False).select(pl.len()).collect().item()
        for p in cmap_dir().glob("*/trips.csv")
    )
    quality = load_quality("cmap")
    rejected = quality.filter(pl.col("action") == "rejected")["trip"].str.replace(r" piece \d+$", "")
    stored = load_catalog("cmap")["cycle_id"].str.replace(r"(_\d{3})[a-z]$", "$1")
    assert len(set(stored) | set(rejected)) == n_trips == 241


def test_cleaned_cycles_lie_within_eq8_bounds() -> None:
    for cid in [*list_cycles("cmap"), *list_cycles("cert")]:
        c = load_cycle(cid)
        assert c.speed_m_per_s.min() >= 0.0 and c.speed_m_per_s.max() <= 45.0, cid
        assert np.abs(c.accel_m_per_s2).max() <= 5.0 + 1e-9, cid


def test_certification_cycles_are_unchanged_and_known() -> None:
    cert = load_catalog("cert")
    assert cert["n_repaired_samples"].sum() == 0
    rows = {r["cycle_id"]: r for r in cert.to_dicts()}
    # published lengths: UDDS 1369 s / 7.45 mi, HWFET 765 s / 10.26 mi, US06 600 s / 8.01 mi, WLTC 1800 s
    assert rows["udds"]["duration_s"] == 1370
    assert rows["udds"]["distance_m"] == pytest.approx(7.45 * 1609.344, rel=0.005)
    assert rows["hwfet"]["distance_m"] == pytest.approx(10.26 * 1609.344, rel=0.005)
    assert rows["us06"]["distance_m"] == pytest.approx(8.01 * 1609.344, rel=0.005)
    assert rows["wltc3b"]["duration_s"] == 1801
    assert load_cycle("udds", dataset="cmap").cycle_id == "udds"


def test_pool_manifest_is_reproduced_exactly_by_select() -> None:
    committed = default_manifest_path().read_text()
    assert manifest_text(build_manifest("cmap")) == committed
    assert check_pool() == []
