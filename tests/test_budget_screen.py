"""The budget screen end to end on temporary stores: a board row at its quick budget and at fewer
student episodes, on one validation cycle; the second finds the first's expert in the registry."""

from __future__ import annotations

import json
import math
import sqlite3
from pathlib import Path

import pytest

from workbench.data.validation import load_validation
from workbench.studies.screens.budget import main, validation_cells

pytestmark = pytest.mark.usefixtures("dp_cache")


def test_validation_cells_take_every_nth_of_the_manifest_and_refuse_zero() -> None:
    ids = load_validation()
    assert validation_cells(3) == list(ids[::3])
    assert validation_cells(12) == list(ids[:1])
    with pytest.raises(SystemExit, match="--every must be >= 1, got 0"):
        validation_cells(0)


def test_two_budgets_of_a_row_share_the_expert_and_pair_by_seed(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = [
        "--strategy",
        "td3_tuned_power_map",
        "--profile",
        "quick",
        "--every",
        "12",
        "--workers",
        "1",
        "--storage",
        str(tmp_path / "studies.journal"),
        "--set",
        f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
    ]
    assert main([*common, "--out", str(tmp_path / "row.json")]) == 0
    row = json.loads((tmp_path / "row.json").read_text())
    assert row["budget"] == {"seeds": 1, "student_episodes": 3, "expert_steps": 4096}
    assert row["evaluated_on"] == "validation cycles: for choosing options"
    (cycle,) = row["cycles"]
    assert cycle == load_validation()[0]
    assert all(math.isfinite(v) for v in row["seeds"]["0"][cycle].values())

    out = [*common, "--student-episodes", "1", "--out", str(tmp_path / "less.json")]
    assert main([*out, "--against", str(tmp_path / "row.json")]) == 0
    less = json.loads((tmp_path / "less.json").read_text())
    assert less["study"] != row["study"]
    assert less["budget"] == {"seeds": 1, "student_episodes": 1, "expert_steps": 4096}
    mine, other = less["seeds"]["0"][cycle], row["seeds"]["0"][cycle]
    # one expert, found in the registry by the second budget: the same zero-shot rollout
    assert mine["expert_gap_to_dp_pct"] == pytest.approx(other["expert_gap_to_dp_pct"], rel=1e-9)
    with sqlite3.connect(tmp_path / "mlflow.db") as db:
        names = [n for (n,) in db.execute("select name from runs where status = 'FINISHED'")]
    assert sum(n.startswith("expert") for n in names) == 1, names
    printed = capsys.readouterr().out
    expected = mine["gap_to_dp_pct"] - other["gap_to_dp_pct"]
    assert f"gap_to_dp_pct: paired difference {expected:+.3f}" in printed
    assert "over 1 seeds and 1 validation cycles" in printed


def test_a_seed_without_a_cycle_is_refused_naming_both() -> None:
    """A screen whose seeds do not all have every cycle (an interrupted study) is not averaged."""
    from workbench.studies.screens.budget import METRICS, means, paired

    row = dict.fromkeys(METRICS, 1.0)
    whole = {
        "study": "s",
        "cycles": ["a", "b"],
        "seeds": {"0": {"a": row, "b": row}, "1": {"a": row, "b": row}},
    }
    assert means(whole)["validation_mean"]["gap_to_dp_pct"] == 1.0
    short = {"study": "s-short", "cycles": ["a", "b"], "seeds": {"0": {"a": row, "b": row}, "1": {"a": row}}}
    with pytest.raises(ValueError, match=r"s-short: seed 1 has no result on validation cycle\(s\) b"):
        means(short)
    with pytest.raises(ValueError, match="s-short: seed 1"):
        paired(whole, short)
