"""The validation cycles: CMAP trips for choosing options, disjoint from everything the board ranks on.

A screen or an option choice that looks at the board's cycles (the targets, the held-out set) ranks what
it also selected. The validation set is where choices are made instead: no expert trains on it (it is
outside the pool, whose cycles are every expert's sources and the targets) and it shares no cycle with
the held-out set (:mod:`workbench.data.held_out`), so the board's cycles only rank.

The rule (:data:`RULE`), deterministic and free of hand-picking, mirrors the held-out set's: the eligible
CMAP cycles (the pool's criterion 1) that are neither in ``data/pool.json`` nor in
``data/leaderboard_held_out.json``, sorted by mean speed (ties by id), cut into :data:`N_VALIDATION`
contiguous strata of (nearly) equal count, and from each stratum the cycle with the smallest sha256 of
``"validation:" + cycle_id`` (a salt of its own, so the pick within a stratum is not the held-out set's
order). Slowest stratum first.

The committed manifest ``data/validation.json`` holds the rule, the dataset hash and the ids;
:func:`load_validation` refuses one that overlaps the targets, the pool or the held-out set, naming the
overlapping ids, and :func:`check_validation` re-runs the rule and names every difference.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl

from workbench.data.errors import DataError
from workbench.data.held_out import default_held_out_path, load_held_out
from workbench.data.pool import Pool, eligible, load_pool
from workbench.data.store import dataset_hash, load_catalog
from workbench.paths import project_root

VALIDATION_VERSION = 1
N_VALIDATION = 12
SALT = "validation:"
RULE = (
    "eligible cycles of the dataset (the pool's criteria) that are neither in the pool manifest nor in "
    f"the held-out manifest, sorted by mean_speed_m_per_s (ties by cycle_id), cut into {N_VALIDATION} "
    "contiguous strata of equal count (numpy.array_split); from each stratum the cycle with the smallest "
    f"sha256 of {SALT!r} + cycle_id; listed slowest stratum first"
)


def default_validation_path() -> Path:
    """``data/validation.json`` in the checkout."""
    return project_root() / "data" / "validation.json"


def _sha(cycle_id: str) -> str:
    return hashlib.sha256(f"{SALT}{cycle_id}".encode()).hexdigest()


def overlaps(ids: Sequence[str], pool: Pool, held_out: Sequence[str]) -> list[str]:
    """Every way ``ids`` meet the board's cycles or an expert's sources, one line per set (empty: none).

    The pool's targets, the pool's other cycles (the experts' sources are drawn from them,
    :func:`~workbench.data.pool.make_split`) and the held-out set, each with the overlapping ids.
    """
    mine = set(ids)
    sets = (
        ("the pool's targets", set(pool.targets)),
        ("the pool's source cycles (every expert's sources)", set(pool.non_targets)),
        ("the held-out set", set(held_out)),
    )
    return [f"cycle ids {sorted(mine & s)} are in {name}" for name, s in sets if mine & s]


def select_validation(
    catalog: pl.DataFrame, pool: Pool, held_out: Sequence[str], n: int = N_VALIDATION
) -> list[str]:
    """The validation cycle ids of :data:`RULE` from ``catalog``, slowest stratum first."""
    taken = [*pool.cycle_ids, *held_out]
    rest = eligible(catalog).filter(~pl.col("cycle_id").is_in(taken))
    if rest.height < n:
        raise DataError(
            f"only {rest.height} eligible cycles outside the pool and the held-out set, fewer than the "
            f"{n} validation cycles"
        )
    ordered: list[str] = rest.sort(["mean_speed_m_per_s", "cycle_id"])["cycle_id"].to_list()
    strata = np.array_split(np.arange(len(ordered)), n)
    return [min((ordered[i] for i in stratum), key=_sha) for stratum in strata]


def validation_manifest(
    dataset: str = "cmap", pool_path: Path | str | None = None, held_out_path: Path | str | None = None
) -> dict[str, Any]:
    """The content of the validation manifest, freshly selected from the processed ``dataset``."""
    pool = load_pool(pool_path)
    held = load_held_out(held_out_path, pool)
    ids = select_validation(load_catalog(dataset), pool, held)
    return {
        "version": VALIDATION_VERSION,
        "dataset": dataset,
        "dataset_hash": dataset_hash(dataset),
        "pool_manifest": "data/pool.json" if pool_path is None else str(pool_path),
        "held_out_manifest": "data/leaderboard_held_out.json"
        if held_out_path is None
        else str(held_out_path),
        "rule": RULE,
        "cycle_ids": ids,
    }


def validation_text(manifest: dict[str, Any]) -> str:
    """Canonical text of the manifest (what is written and compared)."""
    return json.dumps(manifest, indent=2) + "\n"


def load_validation(
    path: Path | str | None = None, pool: Pool | None = None, held_out: Sequence[str] | None = None
) -> tuple[str, ...]:
    """The committed validation ids, checked disjoint from ``pool`` (default ``data/pool.json``) and
    ``held_out`` (default the committed held-out set); a :class:`DataError` names the file and, for an
    overlap, the overlapping ids and the set they are in."""
    p = Path(path) if path is not None else default_validation_path()
    if not p.is_file():
        raise DataError(f"{p}: no validation manifest; write it with `workbench data select-validation`")
    try:
        raw = json.loads(p.read_text())
        ids = tuple(str(c) for c in raw["cycle_ids"])
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{p}: not a validation manifest ({type(exc).__name__}: {exc})") from exc
    if len(set(ids)) != len(ids) or not ids:
        raise DataError(f"{p}: cycle_ids must be unique and not empty, got {list(ids)}")
    pool = pool or load_pool()
    held = load_held_out(default_held_out_path(), pool) if held_out is None else held_out
    found = overlaps(ids, pool, held)
    if found:
        raise DataError(
            f"{p}: not disjoint from the board's cycles and the experts' sources: " + "; ".join(found)
        )
    return ids


def check_validation(path: Path | str | None = None) -> list[str]:
    """Differences between the committed manifest and a fresh selection (empty: they agree), after
    :func:`load_validation`'s disjointness check."""
    p = Path(path) if path is not None else default_validation_path()
    load_validation(p)
    committed = json.loads(p.read_text())
    fresh = validation_manifest(str(committed.get("dataset", "cmap")))
    return [
        f"{p}: {key!r} differs from a fresh selection: committed {json.dumps(committed.get(key))[:200]}, "
        f"selected {json.dumps(fresh.get(key))[:200]}"
        for key in sorted(fresh.keys() | committed.keys())
        if fresh.get(key) != committed.get(key)
    ]
