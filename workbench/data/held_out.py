"""The leaderboard's held-out cycles: CMAP trips outside the pool, chosen by a committed rule.

No expert trains on them, by construction: every expert's sources are drawn from the pool's cycles
(:func:`workbench.data.pool.make_split`), and these cycles are not in the pool. The certification cycles
are another dataset (``cert``) and never in a pool either. (A student of a transfer cell trains on its
own target cycle, as in the paper; "held out" is about the experts' sources.)

The rule (:data:`RULE`), deterministic and free of hand-picking: the eligible CMAP cycles (the pool's
criterion 1: 10 to 40 min, no long gap filled, not split, no eq. (8) violation, at least 2 km) that are
not in ``data/pool.json``, sorted by mean speed (ties by id), cut into :data:`N_HELD_OUT` contiguous
strata of (nearly) equal count, and from each stratum the cycle with the smallest sha256 of its id.
Strata by mean speed spread the set over the catalog's driving, from stop-and-go to fast suburban
trips, so that a ranking over the held-out set is not a ranking on one kind of cycle by chance; the
hash picks within a stratum without looking at anything a strategy could be good or bad at. The list
runs from the slowest stratum to the fastest. Taken from outside the pool, they leave the 20
non-target pool cycles to be the experts' 20 source cycles.

The committed manifest ``data/leaderboard_held_out.json`` holds the rule, the dataset hash and the ids;
:func:`check_held_out` re-runs the rule and names every difference.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from workbench.data.errors import DataError
from workbench.data.pool import Pool, eligible, load_pool
from workbench.data.store import dataset_hash, load_catalog
from workbench.paths import project_root

HELD_OUT_VERSION = 1
N_HELD_OUT = 10
RULE = (
    f"eligible cycles of the dataset (the pool's criteria) that are not in the pool manifest, sorted by "
    f"mean_speed_m_per_s (ties by cycle_id), cut into {N_HELD_OUT} contiguous strata of equal count "
    "(numpy.array_split); from each stratum the cycle with the smallest sha256 of its cycle_id; listed "
    "slowest stratum first"
)


def default_held_out_path() -> Path:
    """``data/leaderboard_held_out.json`` in the checkout."""
    return project_root() / "data" / "leaderboard_held_out.json"


def _sha(cycle_id: str) -> str:
    return hashlib.sha256(cycle_id.encode()).hexdigest()


def select_held_out(catalog: pl.DataFrame, pool: Pool, n: int = N_HELD_OUT) -> list[str]:
    """The held-out cycle ids of :data:`RULE` from ``catalog``, outside ``pool``, slowest stratum first."""
    rest = eligible(catalog).filter(~pl.col("cycle_id").is_in(list(pool.cycle_ids)))
    if rest.height < n:
        raise DataError(
            f"only {rest.height} eligible cycles outside the pool ({len(pool.cycle_ids)} cycles), fewer "
            f"than the {n} held-out cycles the leaderboard needs"
        )
    ordered: list[str] = rest.sort(["mean_speed_m_per_s", "cycle_id"])["cycle_id"].to_list()
    strata = np.array_split(np.arange(len(ordered)), n)
    return [min((ordered[i] for i in stratum), key=_sha) for stratum in strata]


def held_out_manifest(dataset: str = "cmap", pool_path: Path | str | None = None) -> dict[str, Any]:
    """The content of the held-out manifest, freshly selected from the processed ``dataset``."""
    pool = load_pool(pool_path)
    ids = select_held_out(load_catalog(dataset), pool)
    return {
        "version": HELD_OUT_VERSION,
        "dataset": dataset,
        "dataset_hash": dataset_hash(dataset),
        "pool_manifest": "data/pool.json" if pool_path is None else str(pool_path),
        "rule": RULE,
        "cycle_ids": ids,
    }


def held_out_text(manifest: dict[str, Any]) -> str:
    """Canonical text of the manifest (what is written and compared)."""
    return json.dumps(manifest, indent=2) + "\n"


def load_held_out(path: Path | str | None = None, pool: Pool | None = None) -> tuple[str, ...]:
    """The committed held-out ids; an error names the file when it is missing, malformed or overlaps
    the pool (the ids would not be held out)."""
    p = Path(path) if path is not None else default_held_out_path()
    if not p.is_file():
        raise DataError(f"{p}: no held-out manifest; write it with `workbench leaderboard --select-held-out`")
    try:
        raw = json.loads(p.read_text())
        ids = tuple(str(c) for c in raw["cycle_ids"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{p}: not a held-out manifest ({type(exc).__name__}: {exc})") from exc
    if len(set(ids)) != len(ids) or not ids:
        raise DataError(f"{p}: cycle_ids must be unique and not empty, got {list(ids)}")
    inside = sorted(set(ids) & set((pool or load_pool()).cycle_ids))
    if inside:
        raise DataError(f"{p}: cycle_ids {inside} are pool cycles, so experts may train on them")
    return ids


def check_held_out(path: Path | str | None = None) -> list[str]:
    """Differences between the committed manifest and a fresh selection (empty: they agree)."""
    p = Path(path) if path is not None else default_held_out_path()
    committed = json.loads(p.read_text())
    fresh = held_out_manifest(str(committed.get("dataset", "cmap")))
    return [
        f"{p}: {key!r} differs from a fresh selection: committed {json.dumps(committed.get(key))[:200]}, "
        f"selected {json.dumps(fresh.get(key))[:200]}"
        for key in sorted(fresh.keys() | committed.keys())
        if fresh.get(key) != committed.get(key)
    ]
