"""The clone screen's bookkeeping: the cycles it evaluates, per-cycle means, the means over the
validation and held-out sets and the paired comparison.

The screen itself (clones on 20 source cycles, 16 evaluated cycles, five seeds) takes minutes per seed;
its pieces are the tested ones (``pretrain``, ``rollout``, ``evaluation_metrics``), so this checks what
it adds: how seeds are summarised and paired.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from scipy import stats as sps

from workbench.config import load_config
from workbench.data.validation import load_validation
from workbench.studies.board_spec import board_cycles, load_leaderboard
from workbench.studies.screens.clone import SeedResult, check_options, evaluated_cycles, paired, summary

SETS = {"TDC1": "target", "h0": "held_out", "h1": "held_out"}


def _seed(seed: int, tdc1: float, h0: float, h1: float, dev: float = 0.02) -> SeedResult:
    def m(gap: float) -> dict[str, float]:
        return {"gap_to_dp_pct": gap, "reward_gap_to_dp_pct": 10 * gap, "final_soc": 0.6 + 0.01 * seed}

    return SeedResult(seed, {"TDC1": m(tdc1), "h0": m(h0), "h1": m(h1)}, dev, 0.05, 1.0)


def test_summary_means_over_seeds_and_over_the_held_out_cycles() -> None:
    results = [_seed(0, 1.0, 0.2, 0.4, 0.01), _seed(1, 2.0, 0.4, 0.8, 0.03)]
    got = summary(results, SETS)
    assert got["cycles"]["TDC1"]["gap_to_dp_pct"] == pytest.approx(1.5)
    assert got["cycles"]["TDC1"]["final_soc"] == pytest.approx(0.605)
    assert got["held_out_mean"]["gap_to_dp_pct"] == pytest.approx((0.3 + 0.6) / 2)
    assert got["source_soc_deviation"] == pytest.approx(0.02)


def test_paired_differences_are_per_seed_and_tested_against_zero() -> None:
    def payload(results: list[SeedResult]) -> dict[str, object]:
        return {"cycle_sets": SETS, "seeds": [dataclasses.asdict(r) for r in results]}

    mine = payload([_seed(s, 1.0 + 0.1 * s, 0.2, 0.3) for s in range(3)])
    other = payload(
        [_seed(s, 2.0 + 0.05 * s * s, 0.2, 0.5 + 0.1 * s) for s in (2, 0, 1, 3)]
    )  # seed 3: unpaired
    lines = paired(mine, other)
    d = [(1.0 + 0.1 * s) - (2.0 + 0.05 * s * s) for s in range(3)]
    p = float(sps.ttest_1samp(d, 0.0).pvalue)
    assert lines[0] == f"TDC1: paired difference {sum(d) / 3:+.3f} points over 3 seeds, p = {p:.2g}"
    held = [(0.2 + 0.3) / 2 - (0.2 + 0.5 + 0.1 * s) / 2 for s in range(3)]
    assert lines[1].startswith(f"held_out: paired difference {sum(held) / 3:+.3f} points over 3 seeds")
    assert not math.isnan(float(lines[1].rsplit("= ", 1)[1]))


def test_the_screen_evaluates_the_validation_set_unless_told_the_board_cycles() -> None:
    cfg = load_config(None, ["ppo.pretrain=dp-bc"])
    assert evaluated_cycles(cfg, False, "paper") == dict.fromkeys(load_validation(), "validation")
    board = evaluated_cycles(cfg, True, "quick")
    assert board == dict(board_cycles(load_leaderboard(), "quick"))
    assert not set(board) & set(load_validation())


def test_validation_means_and_pairs_are_over_the_validation_cycles() -> None:
    sets = {"TDC1": "target", "v0": "validation", "v1": "validation"}

    def seed(s: int, v0: float, v1: float) -> SeedResult:
        base = _seed(s, 1.0, v0, v1)
        return dataclasses.replace(
            base, metrics={"TDC1": base.metrics["TDC1"], "v0": base.metrics["h0"], "v1": base.metrics["h1"]}
        )

    results = [seed(0, 0.2, 0.4), seed(1, 0.6, 0.8)]
    got = summary(results, sets)
    assert got["validation_mean"]["gap_to_dp_pct"] == pytest.approx(0.5)
    assert "held_out_mean" not in got
    payload = {"cycle_sets": sets, "seeds": [dataclasses.asdict(r) for r in results]}
    other = {"cycle_sets": sets, "seeds": [dataclasses.asdict(seed(s, 0.1, 0.1)) for s in (0, 1)]}
    lines = paired(payload, other)
    assert lines[1].startswith("validation: paired difference +0.400 points over 2 seeds")


def test_the_screen_takes_td3bc_in_place_of_the_clone_and_refuses_neither() -> None:
    check_options(load_config(None, ["agent.algo=td3", "offline.method=td3bc"]), 20480)
    with pytest.raises(SystemExit, match=r"offline\.method = 'td3bc'"):
        check_options(load_config(None, ["agent.algo=td3"]), 0)
    with pytest.raises(SystemExit, match=r"--rl-steps must be a number >= 0"):
        check_options(load_config(None, ["agent.algo=td3", "offline.method=td3bc"]), -1)
