"""``studies/configs/recommended.toml`` is the leaderboard's recommended row written out whole: both resolve
to the same configuration, so the file a user picks by name cannot drift from the row the board ranks."""

from __future__ import annotations

import tomllib

import pytest

from workbench.config import flatten, resolve
from workbench.studies.board_spec import leaderboard_path, load_leaderboard

RECOMMENDED = leaderboard_path().parent / "configs" / "recommended.toml"
ROW = "dp_bc_l1_soft003_dagger4_clone_only"  # the board row recommended.toml writes out


def test_recommended_resolves_to_the_board_rows_config() -> None:
    board = load_leaderboard()
    (row,) = [s for s in board.strategies if s.key == ROW]
    assert row.causal
    # environ={}: the WORKBENCH_* variables of the shell running the tests change neither side
    from_row = resolve(row.config_path(), row.overrides, environ={}).config
    from_file = resolve(RECOMMENDED, environ={}).config
    row_flat = flatten(from_row)
    differ = {k: (v, row_flat.get(k)) for k, v in flatten(from_file).items() if row_flat.get(k) != v}
    assert from_file == from_row, f"recommended.toml vs the board row (file, row): {differ}"


def test_recommended_sets_only_what_the_row_sets() -> None:
    """Every key of the file is a key of the row's config file or of its overrides, and the reverse: the
    file states the row's choices and nothing that merely repeats a default."""
    board = load_leaderboard()
    (row,) = [s for s in board.strategies if s.key == ROW]
    with row.config_path().open("rb") as fh:
        base = {f"{section}.{key}" for section, values in tomllib.load(fh).items() for key in values}
    row_keys = base | {text.split("=", 1)[0].strip() for text in row.overrides}
    with RECOMMENDED.open("rb") as fh:
        mine = {f"{section}.{key}" for section, values in tomllib.load(fh).items() for key in values}
    assert mine == row_keys


@pytest.mark.parametrize("override", ["clone.dagger_rounds=2", "env.action_map=on-off"])
def test_a_changed_value_is_seen(override: str) -> None:
    """The comparison above can fail: one changed value makes the two configs differ."""
    board = load_leaderboard()
    (row,) = [s for s in board.strategies if s.key == ROW]
    changed = resolve(row.config_path(), (*row.overrides, override), environ={}).config
    assert resolve(RECOMMENDED, environ={}).config != changed
