"""The leaderboard's and a study's page open with their answer: the leaderboard's chart and one-line claims,
a study's results table and verdicts, ahead of any folded or long text; a real headless Chromium draws the
chart in the upper half of the first screen (1280 x 800).

The board is small but real: its rows and its sixteen verdicts come from the leaderboard's own row and
verdict code (seeds, the charge rule, the goal), as ``workbench leaderboard`` ranks them; the study is
the finished quick study of :func:`test_figures_tracked.make_store` (a real SQLite MLflow store).
Without Chromium these tests skip, except under ``CI=true``, where they fail (the ``chromium`` mark).
"""

from __future__ import annotations

import html
import re
from collections.abc import Sequence
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from test_figures_tracked import make_store

from workbench.figures.browser import load_page
from workbench.figures.build import build_study, section_folder
from workbench.figures.leaderboard_page import OVERVIEW_ID, overview_figure, write_leaderboard_page
from workbench.studies.board_spec import CycleSet, Strategy
from workbench.studies.board_verdicts import (
    ChargeRule,
    Row,
    Standings,
    baseline_row,
    learned_row,
    ranked,
    verdicts,
)

pytestmark = pytest.mark.chromium

WIDTH, HEIGHT = 1280, 800  # the first screen
LONG_PROSE_WORDS = 30  # a text run longer than this is prose, not a line of a table

CLONE = Strategy("clone", "DP behaviour clone alone (power map, no RL)", "configs/ppo_tuned.toml")
TUNED = Strategy("ppo_tuned", "PPO (tuned)", "configs/ppo_tuned.toml")
DRAINS = Strategy("drains", "PPO (drains the battery)", "configs/ppo_tuned.toml")
CYCLES: tuple[tuple[str, CycleSet], ...] = (
    ("TDC1", "target"),
    ("TDC2", "target"),
    ("h0", "held_out"),
    ("h1", "held_out"),
    ("h2", "held_out"),
    ("hwfet", "certification"),
)


def _board() -> Standings:
    """Three learned strategies (one near DP, one above the rule, one far above it at a low final SOC)
    and the four baselines on two targets, three held-out and one certification cycle."""
    rows: list[Row] = []
    for i, (cycle, cycle_set) in enumerate(CYCLES):
        d = 0.1 * i
        rows += [
            learned_row(
                CLONE,
                cycle,
                cycle_set,
                {"gap_to_dp_pct": [0.5 + d, 0.7 + d, 0.6 + d], "final_soc": [0.646, 0.648, 0.647]},
            ),
            learned_row(
                TUNED,
                cycle,
                cycle_set,
                {"gap_to_dp_pct": [3.0 + d, 3.4 + d, 2.9 + d], "final_soc": [0.643, 0.644, 0.642]},
            ),
            learned_row(
                DRAINS,
                cycle,
                cycle_set,
                {"gap_to_dp_pct": [25.0, 29.0, 27.0], "final_soc": [0.5, 0.52, 0.51]},
            ),
        ]
        for key, gap in (("dp", 0.0), ("ecms", 0.3), ("aecms", 0.9 + d / 2), ("rule", 2.5 + d)):
            rows.append(baseline_row(key, cycle, cycle_set, {"gap_to_dp_pct": gap, "final_soc": 0.65}))
    rows = ranked(rows)
    found = tuple(verdicts(rows, ChargeRule(0.65, 0.01), goal_pct=1.0))
    return Standings("Leaderboard: test board", "quick", tuple(rows), found, run_id="0123456789abcdef")


class _Text(HTMLParser):
    """The page's text runs (outside script and style) with their offsets in the source."""

    def __init__(self, source: str) -> None:
        super().__init__()
        self.runs: list[tuple[int, str]] = []
        self._skip = 0
        self._lines = [0]
        for line in source.splitlines(keepends=True):
            self._lines.append(self._lines[-1] + len(line))
        self.feed(source)

    def handle_starttag(self, tag: str, attrs: Sequence[tuple[str, str | None]]) -> None:
        self._skip += tag in ("script", "style")

    def handle_endtag(self, tag: str) -> None:
        self._skip -= tag in ("script", "style")

    def handle_data(self, data: str) -> None:
        if not self._skip and data.strip():
            line, col = self.getpos()
            self.runs.append((self._lines[line - 1] + col, data))


def _first_long_prose(source: str) -> int:
    """Offset of the first text run longer than LONG_PROSE_WORDS words (len(source) when none is)."""
    runs = [at for at, text in _Text(source).runs if len(text.split()) > LONG_PROSE_WORDS]
    return runs[0] if runs else len(source)


def _upper_half(png: Path) -> np.ndarray:
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    assert pixels.shape[:2] == (HEIGHT, WIDTH), pixels.shape
    return pixels[: HEIGHT // 2]


def _hex(colour: str) -> tuple[int, int, int]:
    value = colour.lstrip("#")
    return int(value[0:2], 16), int(value[2:4], 16), int(value[4:6], 16)


def _pixels_of(pixels: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 3) -> int:
    return int(np.sum(np.all(np.abs(pixels - np.asarray(rgb)) <= tolerance, axis=-1)))


def test_the_leaderboard_page_opens_with_its_chart_and_one_line_claims(tmp_path: Path) -> None:
    standings = _board()
    assert len(standings.verdicts) == 16  # as many claims as the committed board's
    index = write_leaderboard_page(standings, tmp_path / "leaderboard-quick", png=False)
    source = index.read_text()
    chart = source.index(f'id="{OVERVIEW_ID}"')
    claims = source.index("<h2>Claims at 95 %</h2>")
    details = source.index("<details")
    prose = _first_long_prose(source)
    assert chart < claims < details and chart < prose, (chart, claims, details, prose)
    # the claim lines end above any long text and any fold: one short row per verdict
    lines = source[claims : source.index("</table>", claims)]
    assert lines.count("<tr>") == 1 + len(standings.verdicts)
    assert source.index("</table>", claims) < min(details, prose)
    for v in standings.verdicts:
        p = "-" if v.p_value is None else f"{v.p_value:.3g}"
        assert f"<td>{html.escape(v.claim)}</td><td>{html.escape(v.cycle)}</td>" in lines
        assert f'<td class="num">{p}</td>' in lines
    # nothing is lost: every verdict's full text is folded below, the ranked tables and figures follow
    folded = source[details : source.index("</details>", details)]
    assert all(html.escape(v.text) in folded for v in standings.verdicts)
    assert len(re.findall(r"<summary>", source)) == 1
    assert source.index("</details>") < source.index("the two targets (TDC1, TDC2)</h2>")
    assert 'href="target-gap_to_dp_pct.html"' in source and 'href="overview.html"' in source

    check = load_page(index.as_uri(), tmp_path / "leaderboard.png", width=WIDTH, height=HEIGHT)
    assert check.console_messages == (), check.console_messages
    upper = _upper_half(check.screenshot)
    assert float(np.mean(np.all(upper > 245, axis=-1))) < 0.95, "the upper half of the first screen is blank"
    # the chart is drawn there: the clone's bars (its colour in the overview) fill part of the upper half
    colour = {str(t.name): str(t.marker.color) for t in overview_figure(standings.rows).data}[CLONE.name]
    assert _pixels_of(upper, _hex(colour)) > 1_500, f"no bars of {CLONE.name} in the upper half"


# CSS colours of the study page (workbench.figures.pages): table header rows and verdict cells
HEADER_RGB = (0xDB, 0xE9, 0xF6)
VERDICT_RGB = {"yes": (0xB7, 0xE4, 0xC0), "no": (0xF5, 0xB7, 0xB1)}


def test_a_study_page_opens_with_its_results_and_verdicts(tmp_path: Path) -> None:
    client = make_store(tmp_path, "source_count", seeds=(0, 1))
    build_study(client, "source_count", "quick", tmp_path / "dash", png=False)
    index = tmp_path / "dash" / section_folder("source_count", "quick") / "index.html"
    source = index.read_text()
    results = source.index("Results: mean [95 % CI]")
    claims = source.index("Claims of the paper")
    details = source.index("<details")
    prose = _first_long_prose(source)
    assert results < claims < details and claims < prose, (results, claims, details, prose)
    claims_end = source.index("</table>", claims)
    assert claims_end < details and claims_end < prose
    assert source.index("</details>") < source.index("<h2>Runs</h2>") < source.index("<h2>Figures")
    # one line per verdict above the fold (the four of the fixture: two claims on two targets), the
    # verdicts' text inside it
    assert source[claims:claims_end].count("<tr>") == 1 + 4
    assert "supported" in source[details : source.index("</details>")]

    check = load_page(index.as_uri(), tmp_path / "study.png", width=WIDTH, height=HEIGHT)
    assert check.console_messages == (), check.console_messages
    screen = np.asarray(Image.open(check.screenshot).convert("RGB"), dtype=np.int16)
    assert _pixels_of(_upper_half(check.screenshot), HEADER_RGB) > 5_000, "no results table in the upper half"
    # the fixture supports the reward claim and not the fuel claim: both kinds of verdict on screen
    assert _pixels_of(screen, VERDICT_RGB["yes"]) > 2_000, "no supported verdict on the first screen"
    assert _pixels_of(screen, VERDICT_RGB["no"]) > 500, "no unsupported verdict on the first screen"
