"""``python -m workbench.bench studies`` on the quick profile: it runs, reports where the time goes, and
its ``--report`` mode re-derives the expert report (curves and own-cycle gaps to DP) from kept stores."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import pytest
from test_studies_e2e import pytestmark  # noqa: F401  (same skips and markers)

from workbench.bench import studies as bench


def _expert_report(text: str) -> list[str]:
    start = text.index("experts on their own source cycles")
    return [line for line in text[start:].splitlines() if line.startswith("  ")]


def test_quick_bench_reports_times_curves_and_own_cycle_gaps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    stores = tmp_path / "stores"
    args = [
        "--profile",
        "quick",
        "--studies",
        "transfer_vs_scratch",
        "--workers",
        "1",
        "--stores",
        str(stores),
    ]
    bench.main(args)
    out = capsys.readouterr().out
    first = re.search(
        r"transfer_vs_scratch: (\d+) trials, complete=True, wall-clock (\S+) s \(summed over 1 ", out
    )
    assert first, out
    # lasting stores resume: a second invocation adds no trial and its wall-clock to the first's (how the
    # two wall-clocks compare is for the benchmarks to measure)
    bench.main(args)
    resumed = capsys.readouterr().out
    second = re.search(
        r"transfer_vs_scratch: (\d+) trials, complete=True, wall-clock (\S+) s \(summed over 2 ", resumed
    )
    assert second and second[1] == first[1], resumed
    walls = bench._walls(stores, "transfer_vs_scratch")
    assert len(walls) == 2 and float(second[2]) == pytest.approx(sum(walls), abs=0.1)
    curves = out[out.index("expert learning curves: mean episode reward per fifth of training") :]
    assert re.search(r"\n  expert [0-9a-f]{8} \(\d+ episodes", curves)
    report = _expert_report(out)
    experts = [line for line in report if line.startswith("  expert ")]
    assert len(experts) == 1 and "(20 cycles)" in experts[0]  # the 20-SDC expert on its own 20 cycles
    ratios = [float(x) for x in re.findall(r"(?:mean|median|worst) (\d+\.\d+)", experts[0])]
    assert len(ratios) == 3 and all(r > 0.0 for r in ratios)  # reward and DP are both negative
    assert report[-1].startswith("  all 20 expert-cycle pairs")
    root = Path(re.findall(r"stores kept in (\S+)", out)[-1])
    assert root == stores
    bench.main(["--report", str(root), "--studies", "transfer_vs_scratch", "--profile", "quick"])
    again = capsys.readouterr().out
    assert _expert_report(again) == report  # deterministic evaluation: the same numbers from the stores
    # the re-score: per condition and target the fixed-price gap ("old") beside the yardstick's, and per
    # baseline
    assert re.search(r"\n  TDC[12] init=\w+ \(n=1\): old +-?\d+\.\d+ -> new +-?\d+\.\d+", again), again
    assert re.search(r"\n  TDC[12] baseline aecms: old +-?\d+\.\d+ -> new +-?\d+\.\d+", again), again
    with pytest.raises(SystemExit, match=r"no studies\.journal"):
        bench.main(["--report", str(tmp_path / "nowhere")])
    (stores / "walls.jsonl").write_text('{"study": "transfer_vs_scratch", "wall_s": "soon"}\n')
    with pytest.raises(SystemExit, match=r"walls\.jsonl: line 1 is not a wall-clock record"):
        bench._walls(stores, "transfer_vs_scratch")


def test_trainer_legs_parse_and_bad_ones_are_named() -> None:
    assert bench._legs(None) == [(None, None)]
    assert bench._legs("sb3:5,vectorised:10") == [("sb3", 5), ("vectorised", 10)]
    assert bench._legs("vectorised") == [("vectorised", None)]
    with pytest.raises(SystemExit, match=r"'jax:3' is not sb3\|vectorised"):
        bench._legs("sb3,jax:3")
