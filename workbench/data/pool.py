"""The cycle pool (a committed manifest), the two target cycles and deterministic source/target splits.

Selection (``workbench data select``), deterministic, from the catalog of the ``cmap`` dataset:

1. **Eligible** cycles: ``MIN_DURATION_S <= duration_s <= MAX_DURATION_S`` (10 to 40 min, the paper's
   episode lengths), no gap longer than ``MAX_GAP_FILLED_S`` was filled, not split, no eq. (8) violation,
   at least ``MIN_DISTANCE_M`` driven.
2. **TDC1, urban**: among eligible cycles lasting ``TDC_DURATION_S`` and never faster than
   ``URBAN_MAX_SPEED_M_PER_S`` (90 km/h), the most stop-and-go one (highest ``stops_per_km``). The paper's
   Fig. 4 TDC 1 is a low-power urban cycle.
3. **TDC2, high-speed section**: among eligible cycles of another vehicle lasting ``TDC_DURATION_S`` and
   with urban driving around the fast part (``idle_share >= TDC2_MIN_IDLE_SHARE``, so not a pure
   highway trip), the one with the most time above 25 m/s (90 km/h). The paper's TDC 2 is an urban cycle
   with a high-speed section whose power demand drains the battery, and is faster than TDC 1 overall.
4. **The other pool cycles** are added one at a time by farthest-point sampling in the standardised
   feature space (mean and max speed, idle share, stops per km, positive kinetic energy, log duration):
   each step adds the eligible cycle farthest from the cycles already chosen, taking only vehicles not
   yet in the pool while any remain (distinct vehicles where possible, diverse speed profiles). Ties go
   to the smaller cycle id.

The manifest ``data/pool.json`` records the ids, targets, criteria and the dataset hash;
``workbench data check-pool`` re-runs the selection and fails when anything differs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import random
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from workbench.data.errors import DataError
from workbench.data.store import dataset_hash, list_cycles, load_catalog
from workbench.paths import project_root

MANIFEST_VERSION = 1
DEFAULT_POOL_SIZE = 22  # 2 targets + 20 sources that exclude both targets
MIN_DURATION_S = 600
MAX_DURATION_S = 2400
MAX_GAP_FILLED_S = 120
MIN_DISTANCE_M = 2000.0
TDC_DURATION_S = (900, 1800)
URBAN_MAX_SPEED_M_PER_S = 25.0
TDC2_MIN_IDLE_SHARE = 0.15
HIGH_SPEED_M_PER_S = 25.0
FEATURES = (
    "mean_speed_m_per_s",
    "max_speed_m_per_s",
    "idle_share",
    "stops_per_km",
    "pke_m_per_s2",
    "log_duration_s",
)

CRITERIA: dict[str, Any] = {
    "eligible": {
        "duration_s": [MIN_DURATION_S, MAX_DURATION_S],
        "max_gap_filled_s": MAX_GAP_FILLED_S,
        "min_distance_m": MIN_DISTANCE_M,
        "not_split": True,
        "no_eq8_violation": True,
    },
    "TDC1": (
        f"urban: duration in {list(TDC_DURATION_S)} s, max speed <= {URBAN_MAX_SPEED_M_PER_S} m/s, "
        "highest stops_per_km"
    ),
    "TDC2": (
        f"high-speed section: other vehicle than TDC1, duration in {list(TDC_DURATION_S)} s, "
        f"idle_share >= {TDC2_MIN_IDLE_SHARE}, most time above {HIGH_SPEED_M_PER_S} m/s"
    ),
    "others": "farthest-point sampling over standardised " + ", ".join(FEATURES) + "; new vehicles first",
}


@dataclasses.dataclass(frozen=True)
class Pool:
    """The committed cycle pool: its ids (targets included), the two targets and the selection criteria."""

    cycle_ids: tuple[str, ...]
    targets: tuple[str, str]  # (TDC1, TDC2)
    criteria: dict[str, Any]
    dataset: str = "cmap"

    def __post_init__(self) -> None:
        missing = [t for t in self.targets if t not in self.cycle_ids]
        if missing:
            raise DataError(f"pool targets {missing} are not among the pool's cycle ids")
        if len(set(self.cycle_ids)) != len(self.cycle_ids):
            raise DataError("pool cycle ids are not unique")

    @property
    def non_targets(self) -> tuple[str, ...]:
        """Pool cycles that are not targets, in pool order."""
        return tuple(c for c in self.cycle_ids if c not in self.targets)


@dataclasses.dataclass(frozen=True)
class Split:
    """Source cycles to train on and target cycles to transfer to; ``split_id`` is a stable short hash."""

    split_id: str
    source_ids: tuple[str, ...]
    target_ids: tuple[str, ...]
    n_source: int
    include_targets: bool
    seed: int


def default_manifest_path() -> Path:
    """``data/pool.json`` in the checkout."""
    return project_root() / "data" / "pool.json"


def manifest_path(path: Path | str | None = None) -> Path:
    """Resolve a manifest path: None is ``data/pool.json``; a relative path is taken relative to the
    checkout when it exists there (so ``DataConfig.pool_manifest`` works from any directory), else
    relative to the working directory."""
    if path is None:
        return default_manifest_path()
    p = Path(path)
    if p.is_absolute() or not (project_root() / p).exists():
        return p
    return project_root() / p


def eligible(catalog: pl.DataFrame) -> pl.DataFrame:
    """The eligible cycles of a catalog (criterion 1 of the module docstring), sorted by id."""
    return catalog.filter(
        pl.col("duration_s").is_between(MIN_DURATION_S, MAX_DURATION_S),
        pl.col("largest_gap_filled_s") <= MAX_GAP_FILLED_S,
        pl.col("distance_m") >= MIN_DISTANCE_M,
        ~pl.col("quality_flags").list.contains("split"),
        pl.col("n_speed_out_of_bounds") == 0,
        pl.col("n_accel_out_of_bounds") == 0,
    ).sort("cycle_id")


def _pick(frame: pl.DataFrame, key: str, what: str) -> dict[str, Any]:
    if frame.height == 0:
        raise DataError(f"no eligible cycle qualifies as {what}; the dataset is too small for the criteria")
    return frame.sort([key, "cycle_id"], descending=[True, False]).row(0, named=True)


def select_pool(
    catalog: pl.DataFrame, size: int = DEFAULT_POOL_SIZE, dataset: str = "cmap"
) -> tuple[Pool, dict[str, str]]:
    """Choose the pool and targets from a catalog by the module's criteria; also return why per target."""
    if size < 3:
        raise DataError(f"pool size {size} is too small: it needs the two targets and at least one source")
    elig = eligible(catalog)
    if elig.height < size:
        raise DataError(
            f"only {elig.height} eligible cycles in dataset {dataset!r}, fewer than the pool size {size}"
        )
    tdc_len = pl.col("duration_s").is_between(*TDC_DURATION_S)
    tdc1 = _pick(
        elig.filter(tdc_len, pl.col("max_speed_m_per_s") <= URBAN_MAX_SPEED_M_PER_S),
        "stops_per_km",
        "TDC1 (urban)",
    )
    tdc2 = _pick(
        elig.filter(
            tdc_len, pl.col("vehicle") != tdc1["vehicle"], pl.col("idle_share") >= TDC2_MIN_IDLE_SHARE
        ),
        "time_above_25_m_per_s_s",
        "TDC2 (high-speed section)",
    )
    why = {
        "TDC1": (
            f"urban: {tdc1['duration_s']} s, max {tdc1['max_speed_m_per_s']:.1f} m/s, "
            f"{tdc1['stops_per_km']:.2f} stops/km (the most stop-and-go eligible cycle), "
            f"idle share {tdc1['idle_share']:.2f}"
        ),
        "TDC2": (
            f"high-speed section: {tdc2['duration_s']} s, {tdc2['time_above_25_m_per_s_s']} s above "
            f"{HIGH_SPEED_M_PER_S:.0f} m/s (the most of any eligible urban cycle), max "
            f"{tdc2['max_speed_m_per_s']:.1f} m/s, idle share {tdc2['idle_share']:.2f}"
        ),
    }
    feats = elig.with_columns(pl.col("duration_s").cast(pl.Float64).log().alias("log_duration_s"))
    x = feats.select(FEATURES).to_numpy().astype(np.float64)
    std = x.std(axis=0)
    x = (x - x.mean(axis=0)) / np.where(std > 0, std, 1.0)
    ids: list[str] = feats["cycle_id"].to_list()
    vehicles: list[str] = feats["vehicle"].to_list()
    chosen = [ids.index(tdc1["cycle_id"]), ids.index(tdc2["cycle_id"])]
    while len(chosen) < size:
        used_vehicles = {vehicles[i] for i in chosen}
        rest = [i for i in range(len(ids)) if i not in chosen]
        fresh = [i for i in rest if vehicles[i] not in used_vehicles]
        cand = fresh or rest
        d = np.min(np.linalg.norm(x[cand][:, None, :] - x[chosen][None, :, :], axis=2), axis=1)
        best = max(range(len(cand)), key=lambda j: (round(float(d[j]), 9), -j))
        chosen.append(cand[best])
    pool = Pool(
        cycle_ids=tuple(ids[i] for i in chosen),
        targets=(tdc1["cycle_id"], tdc2["cycle_id"]),
        criteria=CRITERIA,
        dataset=dataset,
    )
    return pool, why


def manifest_dict(pool: Pool, why: dict[str, str], data_hash: str) -> dict[str, Any]:
    """The JSON content of ``data/pool.json``."""
    return {
        "version": MANIFEST_VERSION,
        "dataset": pool.dataset,
        "dataset_hash": data_hash,
        "selected_by": "workbench data select",
        "targets": {"TDC1": pool.targets[0], "TDC2": pool.targets[1]},
        "why": why,
        "criteria": pool.criteria,
        "cycle_ids": list(pool.cycle_ids),
    }


def build_manifest(dataset: str = "cmap", size: int = DEFAULT_POOL_SIZE) -> dict[str, Any]:
    """Run the selection on a processed dataset and return the manifest content."""
    pool, why = select_pool(load_catalog(dataset), size=size, dataset=dataset)
    return manifest_dict(pool, why, dataset_hash(dataset))


def manifest_text(manifest: dict[str, Any]) -> str:
    """Canonical text of a manifest (what ``select`` writes and ``check-pool`` compares)."""
    return json.dumps(manifest, indent=2) + "\n"


def load_pool(path: Path | str | None = None) -> Pool:
    """Read a pool manifest (default ``data/pool.json``)."""
    p = manifest_path(path)
    if not p.is_file():
        raise DataError(f"{p}: no pool manifest; create it with `workbench data select`")
    try:
        raw = json.loads(p.read_text())
        pool = Pool(
            cycle_ids=tuple(raw["cycle_ids"]),
            targets=(raw["targets"]["TDC1"], raw["targets"]["TDC2"]),
            criteria=dict(raw["criteria"]),
            dataset=str(raw["dataset"]),
        )
    except DataError as exc:
        raise DataError(f"{p}: {exc}") from exc
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{p}: not a pool manifest ({type(exc).__name__}: {exc})") from exc
    return pool


def check_pool(path: Path | str | None = None, size: int | None = None) -> list[str]:
    """Problems with the committed manifest: differs from a fresh selection, or ids missing from the store."""
    p = manifest_path(path)
    pool = load_pool(p)
    committed = json.loads(p.read_text())
    problems: list[str] = []
    known = set(list_cycles(pool.dataset))
    missing = [c for c in pool.cycle_ids if c not in known]
    if missing:
        problems.append(f"pool ids missing from dataset {pool.dataset!r}: {', '.join(missing)}")
    fresh = build_manifest(pool.dataset, size=size or len(pool.cycle_ids))
    for key in fresh.keys() | committed.keys():
        if fresh.get(key) != committed.get(key):
            problems.append(
                f"{p}: {key!r} differs from a fresh `workbench data select`: committed "
                f"{json.dumps(committed.get(key))[:200]}, selected {json.dumps(fresh.get(key))[:200]}"
            )
    return problems


def make_split(
    pool: Pool,
    n_source: int,
    include_targets: bool,
    targets: Sequence[str] | None = None,
    seed: int = 0,
) -> Split:
    """A deterministic split of ``pool`` into ``n_source`` source cycles and the target cycles.

    ``include_targets=True`` puts every target among the sources (the paper's "20 SDC include the two
    TDC"); ``False`` draws the sources from the non-target pool cycles only, so the sets are disjoint.
    The draw is ``random.Random(seed).sample`` over the non-targets in pool order; sources are returned in
    pool order. Same inputs, same split, same ``split_id``.
    """
    tgt = tuple(targets) if targets is not None else pool.targets
    if not tgt:
        raise DataError("a split needs at least one target cycle")
    if len(set(tgt)) != len(tgt):
        raise DataError(f"target cycles are not unique: {list(tgt)}")
    unknown = [t for t in tgt if t not in pool.cycle_ids]
    if unknown:
        raise DataError(f"targets {unknown} are not in the pool ({len(pool.cycle_ids)} cycles)")
    others = [c for c in pool.cycle_ids if c not in tgt]
    n_drawn = n_source - len(tgt) if include_targets else n_source
    if n_source < 1 or n_drawn < 0:
        need = f">= {len(tgt)} (the targets are included)" if include_targets else ">= 1"
        raise DataError(f"n_source={n_source} is invalid: it must be {need}")
    if n_drawn > len(others):
        raise DataError(
            f"the pool is too small: n_source={n_source} with include_targets={include_targets} needs "
            f"{n_drawn} non-target cycles but the pool has {len(others)} (pool size {len(pool.cycle_ids)}, "
            f"{len(tgt)} targets); select a bigger pool with `workbench data select --size N`"
        )
    drawn = set(random.Random(seed).sample(others, n_drawn))
    chosen = drawn | (set(tgt) if include_targets else set())
    sources = tuple(c for c in pool.cycle_ids if c in chosen)
    key = json.dumps(
        {
            "dataset": pool.dataset,
            "sources": sources,
            "targets": tgt,
            "include_targets": include_targets,
            "seed": seed,
        },
        sort_keys=True,
    )
    split_id = hashlib.sha256(key.encode()).hexdigest()[:12]
    return Split(
        split_id=split_id,
        source_ids=sources,
        target_ids=tgt,
        n_source=n_source,
        include_targets=include_targets,
        seed=seed,
    )
