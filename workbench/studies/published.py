"""The committed result snapshots (``studies/published/*.json``): where they live, their schema version,
and the reader that checks a file before anything is rendered from it.

:func:`load_snapshot` checks every field the renderer (:mod:`workbench.studies.report`) reads, with its
type, so a bad file fails with its name, the field's path (``rows[3].gap_to_dp_pct.mean``) and the value,
instead of a ``KeyError`` halfway through a page. The writer is :mod:`workbench.studies.snapshot`.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from workbench.paths import project_root
from workbench.studies.vehicle_page import FILE_NAME as VEHICLES_FILE
from workbench.studies.vehicle_page import KIND as VEHICLES_KIND
from workbench.studies.vehicle_page import PAGE_NAME as VEHICLES_PAGE
from workbench.studies.vehicle_page import check_vehicles_snapshot

FORMAT = 1  # the snapshot schema's version (workbench.studies.snapshot writes it)


def published_dir(root: Path | None = None) -> Path:
    """``studies/published/``: the committed snapshots."""
    return (root or project_root()) / "studies" / "published"


class SnapshotError(ValueError):
    """A snapshot file that is not what the renderer reads: names the file, the field and the value."""


CYCLE_SETS = ("target", "held_out", "certification")
ROW_METRICS = ("gap_to_dp_pct", "reward_gap_to_dp_pct", "final_soc")


_KINDS: dict[str, tuple[tuple[type, ...], str]] = {
    "str": ((str,), "a string"),
    "int": ((int,), "an integer"),
    "num": ((int, float), "a number"),
    "bool": ((bool,), "true or false"),
    "list": ((list,), "a list"),
    "dict": ((dict,), "an object"),
}


@dataclasses.dataclass(frozen=True)
class _Reader:
    """Typed access to a snapshot's fields; errors name the file and the field's path."""

    path: Path

    def get(self, obj: Any, key: str, kind: str, where: str = "") -> Any:
        name = f"{where}{key}"
        if not isinstance(obj, dict) or key not in obj:
            raise SnapshotError(f"{self.path}: missing field {name!r}")
        value = obj[key]
        optional = kind.endswith("?")
        types, what = _KINDS[kind.rstrip("?")]
        if value is None and optional:
            return None
        if not isinstance(value, types) or (isinstance(value, bool) and bool not in types):
            null = " or null" if optional else ""
            raise SnapshotError(f"{self.path}: field {name!r} must be {what}{null}, got {value!r}")
        return value

    def items(self, obj: Any, key: str, kind: str, where: str = "") -> list[Any]:
        """A list field whose every item is of ``kind``."""
        values: list[Any] = self.get(obj, key, "list", where)
        for i, v in enumerate(values):
            self.get({f"{key}[{i}]": v}, f"{key}[{i}]", kind, where)
        return values


_ROW_FIELDS = (
    ("strategy", "str"),
    ("key", "str"),
    ("learned", "bool"),
    ("causal", "bool"),
    ("cycle", "str"),
    ("cycle_set", "str"),
    ("n", "int"),
    ("rank", "int"),
    ("run_id", "str?"),
)
_VERDICT_FIELDS = (
    ("claim", "str"),
    ("cycle", "str"),
    ("supported", "bool?"),
    ("p_value", "num?"),
    ("strategy", "str?"),
    ("learned", "num?"),
    ("baseline", "num?"),
    ("n", "int"),
    ("test", "str"),
)
_PROVENANCE_FIELDS = (
    ("runs_without_cpu", "int"),
    ("cpu_at_snapshot", "dict?"),
    ("runs", "int"),
    ("first_run_start", "str?"),
    ("last_run_end", "str?"),
    ("date", "str?"),
    ("profile", "str"),
    ("snapshot_command", "str"),
    ("wall_clock_s", "num?"),
    ("mlflow_uri", "str"),
    ("storage", "str"),
)
_CLAIM_FIELDS = (
    ("statement", "str"),
    ("target", "str"),
    ("metric", "str"),
    ("supported", "bool?"),
    ("condition", "str"),
    ("relation", "str"),
    ("text", "str"),
)


def _check_provenance(r: _Reader, snap: dict[str, Any]) -> None:
    prov = r.get(snap, "provenance", "dict")
    for key, kind in _PROVENANCE_FIELDS:
        r.get(prov, key, kind, "provenance.")
    for key in ("git_shas", "data_hash", "commands"):
        r.items(prov, key, "str", "provenance.")
    r.items(prov, "seeds", "int", "provenance.")
    for i, cpu in enumerate(r.items(prov, "cpu", "dict", "provenance.")):
        r.get(cpu, "model", "str", f"provenance.cpu[{i}].")
        r.get(cpu, "cores", "int?", f"provenance.cpu[{i}].")
    here = prov["cpu_at_snapshot"]
    if here is not None:
        r.get(here, "model", "str", "provenance.cpu_at_snapshot.")
        r.get(here, "cores", "int?", "provenance.cpu_at_snapshot.")


def _check_leaderboard(r: _Reader, snap: dict[str, Any]) -> None:
    r.get(snap, "title", "str")
    r.get(snap, "complete", "bool")
    r.items(snap, "notes", "str")
    for i, row in enumerate(r.items(snap, "rows", "dict")):
        where = f"rows[{i}]."
        for key, kind in _ROW_FIELDS:
            r.get(row, key, kind, where)
        if row["cycle_set"] not in CYCLE_SETS:
            raise SnapshotError(
                f"{r.path}: field {where}cycle_set must be one of {', '.join(CYCLE_SETS)}, "
                f"got {row['cycle_set']!r}"
            )
        for metric in ROW_METRICS:
            stats = r.get(row, metric, "dict", where)
            for part in ("mean", "low", "high"):
                r.get(stats, part, "num?", f"{where}{metric}.")
    for i, v in enumerate(r.items(snap, "verdicts", "dict")):
        for key, kind in _VERDICT_FIELDS:
            r.get(v, key, kind, f"verdicts[{i}].")
    vehicle = (
        r.get(snap, "vehicle", "dict?") if "vehicle" in snap else None
    )  # older snapshots: the paper vehicle
    for key in vehicle or {}:
        r.get(vehicle, key, "str", "vehicle.")
    prov = snap["provenance"]
    r.items(prov, "leaderboard_run_ids", "str", "provenance.")
    runs = r.get(prov, "study_run_ids", "dict", "provenance.")
    for key in runs:
        r.get(runs, key, "str", "provenance.study_run_ids.")


def _check_study(r: _Reader, snap: dict[str, Any]) -> None:
    for key in ("study", "title", "optuna_study"):
        r.get(snap, key, "str")
    r.get(snap, "complete", "bool")
    cells = r.get(snap, "cells", "dict")
    for key in ("total", "done", "failed"):
        r.get(cells, key, "int", "cells.")
    for i, c in enumerate(r.items(snap, "conditions", "dict")):
        where = f"conditions[{i}]."
        r.get(c, "metric", "str", where)
        r.get(c, "n", "int", where)
        for key in ("mean", "ci_low", "ci_high"):
            r.get(c, key, "num?", where)
    for i, c in enumerate(r.items(snap, "claims", "dict")):
        for key, kind in _CLAIM_FIELDS:
            r.get(c, key, kind, f"claims[{i}].")
        r.items(c, "p_values", "num?", f"claims[{i}].")
        if c["relation"] not in ("greater", "not_less"):
            raise SnapshotError(
                f"{r.path}: field 'claims[{i}].relation' must be 'greater' or 'not_less', "
                f"got {c['relation']!r}"
            )
    for i, b in enumerate(r.items(snap, "baselines", "dict")):
        for key, kind in (("target", "str"), ("label", "str"), ("causal", "bool"), ("mlflow_run_id", "str")):
            r.get(b, key, kind, f"baselines[{i}].")
    r.items(snap, "failed", "dict")
    r.get(snap, "best", "dict?")
    r.get(snap["provenance"], "study_run_id", "str?", "provenance.")


def load_snapshot(path: Path) -> dict[str, Any]:
    """Read and check one snapshot file (:class:`SnapshotError` naming the file and the field)."""
    try:
        snap = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SnapshotError(f"{path}: not a readable JSON file ({exc})") from None
    r = _Reader(path)
    if not isinstance(snap, dict):
        raise SnapshotError(f"{path}: a snapshot is a JSON object, got {type(snap).__name__}")
    kind = r.get(snap, "kind", "str")
    if r.get(snap, "format", "int") != FORMAT:
        raise SnapshotError(f"{path}: field 'format' must be {FORMAT}, got {snap['format']!r}")
    r.get(snap, "profile", "str")
    r.get(snap, "title", "str")
    if kind == VEHICLES_KIND:
        try:
            check_vehicles_snapshot(str(path), snap)
        except ValueError as exc:
            raise SnapshotError(str(exc)) from None
        if path.name != VEHICLES_FILE:
            raise SnapshotError(f"{path}: a vehicles snapshot is named {VEHICLES_FILE}")
        return snap
    _check_provenance(r, snap)
    if kind == "leaderboard":
        _check_leaderboard(r, snap)
    elif kind == "study":
        _check_study(r, snap)
    else:
        raise SnapshotError(
            f"{path}: field 'kind' must be 'leaderboard', 'study' or 'vehicles', got {kind!r}"
        )
    expected = page_name(snap)[: -len(".md")] + ".json"
    if path.name != expected:
        raise SnapshotError(f"{path}: a {kind} snapshot of this profile is named {expected}")
    return snap


def page_name(snap: Mapping[str, Any]) -> str:
    if snap["kind"] == VEHICLES_KIND:
        return VEHICLES_PAGE
    if snap["kind"] == "leaderboard":
        return f"leaderboard-{snap['profile']}.md"
    return f"study-{snap['study']}-{snap['profile']}.md"
