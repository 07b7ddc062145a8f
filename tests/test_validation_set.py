"""The validation set (``data/validation.json``): disjoint from the board's cycles and every expert's
sources, reproduced by its rule, and an overlapping manifest refused with the overlapping ids named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from workbench.cli import app
from workbench.data import DataError, load_pool, make_split
from workbench.data.held_out import load_held_out
from workbench.data.validation import (
    N_VALIDATION,
    check_validation,
    default_validation_path,
    load_validation,
    overlaps,
)


def test_the_committed_validation_set_is_disjoint_from_targets_held_out_and_every_source() -> None:
    pool = load_pool()
    held = load_held_out()
    ids = load_validation()
    assert len(ids) == N_VALIDATION
    assert not set(ids) & set(pool.targets)
    assert not set(ids) & set(held)
    for seed in range(5):  # the board's splits: 20 sources, targets excluded, split seed = network seed
        split = make_split(pool, 20, False, pool.targets, seed)
        assert not set(ids) & set(split.source_ids)


def test_the_committed_validation_set_is_reproduced_by_its_rule() -> None:
    assert check_validation() == []


def _write(tmp_path: Path, ids: list[str]) -> Path:
    raw = json.loads(default_validation_path().read_text())
    path = tmp_path / "validation.json"
    path.write_text(json.dumps({**raw, "cycle_ids": ids}))
    return path


def test_an_overlapping_manifest_is_refused_naming_the_cycle_ids(tmp_path: Path) -> None:
    pool = load_pool()
    held = load_held_out()
    ids = list(load_validation())
    tdc1, source, held_one = pool.targets[0], pool.non_targets[3], held[2]
    path = _write(tmp_path, [*ids[:4], tdc1, source, held_one])
    with pytest.raises(DataError) as err:
        load_validation(path)
    message = str(err.value)
    assert str(path) in message
    for cycle_id, where in ((tdc1, "targets"), (source, "source cycles"), (held_one, "held-out")):
        assert cycle_id in message and where in message
    assert not any(c in message for c in ids[:4])  # only the overlapping ids are named
    assert overlaps(ids, pool, held) == []


def test_check_validation_fails_loudly_on_an_overlap(tmp_path: Path) -> None:
    held = load_held_out()
    path = _write(tmp_path, [*list(load_validation())[:3], held[0]])
    result = CliRunner().invoke(app, ["data", "check-validation", "--manifest", str(path)])
    assert result.exit_code != 0
    assert held[0] in result.output and "held-out" in result.output
