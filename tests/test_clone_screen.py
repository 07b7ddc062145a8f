"""The clone screen's bookkeeping: per-cycle means, the held-out mean and the paired comparison.

The screen itself (clones on 20 source cycles, 16 evaluated cycles, five seeds) takes minutes per seed;
its pieces are the tested ones (``pretrain``, ``rollout``, ``evaluation_metrics``), so this checks what
it adds: how seeds are summarised and paired.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
from scipy import stats as sps

from workbench.studies.screens.clone import SeedResult, paired, summary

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
