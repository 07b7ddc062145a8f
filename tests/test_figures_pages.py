"""Generated pages load in real headless Chromium with no console errors and render non-blank; a study's
page shows its results table and claim verdicts in the first screenful."""

from __future__ import annotations

import contextlib
import functools
import http.server
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
import pytest
from PIL import Image
from test_figures_tracked import make_store

from workbench.figures.browser import load_page
from workbench.figures.build import build_study, section_folder
from workbench.figures.pages import write_figure_page, write_index, write_top_index
from workbench.figures.tracked import LAYOUTS

pytestmark = pytest.mark.chromium


@contextlib.contextmanager
def _serve(root: Path) -> Iterator[str]:
    """``root`` served on 127.0.0.1 by a real HTTP server; yields its base URL."""
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


@pytest.fixture()
def site(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A small dashboard tree served on 127.0.0.1 by a real HTTP server."""
    root = tmp_path / "dashboards"
    fig = go.Figure(go.Scatter(x=np.arange(100), y=np.sin(np.arange(100) / 8), name="soc"))
    fig.update_layout(title="Fig. 5: SOC", xaxis_title="time (s)", yaxis_title="SOC (-)")
    page = write_figure_page(fig, root / "demo", "fig05_soc", "Fig. 5: SOC", "SOC trajectories, 3 seeds")
    write_index(root / "demo", "demo study", [page])
    write_top_index(root, [("demo", "demo study", "1 figure")])
    with _serve(root) as base:
        yield base, root


@pytest.fixture(scope="module")
def study_site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Every study with figures finished in one store (runs, summary, verdicts); its pages, served."""
    tmp = tmp_path_factory.mktemp("studies")
    for study in LAYOUTS:
        client = make_store(tmp, study, seeds=(0, 1))
        build_study(client, study, "quick", tmp / "dashboards", png=False)
    with _serve(tmp / "dashboards") as base:
        yield base


def _non_blank(png: Path) -> float:
    """Share of pixels that are not the page background (white)."""
    pixels = np.asarray(Image.open(png).convert("L"), dtype=np.float64)
    return float(np.mean(pixels < 245))


def test_plotly_bundled_once_per_folder(site: tuple[str, Path]) -> None:
    _, root = site
    page = (root / "demo" / "fig05_soc.html").read_text()
    assert "cdn.plot.ly" not in page and "https://" not in page.split("<body>")[0]
    assert (root / "demo" / "plotly.min.js").stat().st_size > 1_000_000
    assert (root / "demo" / "fig05_soc.png").exists()


def test_index_and_figure_pages_load_without_console_errors(site: tuple[str, Path], tmp_path: Path) -> None:
    base, _ = site
    for path in ("index.html", "demo/index.html", "demo/fig05_soc.html"):
        check = load_page(f"{base}/{path}", tmp_path / (path.replace("/", "_") + ".png"))
        assert check.console_messages == (), check.console_messages
        assert _non_blank(check.screenshot) > 0.002, f"{path} rendered blank"
    # the figure page draws the plot itself (axes, line): much more ink than an index page
    assert _non_blank(tmp_path / "demo_fig05_soc.html.png") > 0.01


# CSS colours of the study page (workbench.figures.pages): results and claims header rows, verdicts
HEADER_RGB = (0xDB, 0xE9, 0xF6)
VERDICT_RGB = {"yes": (0xB7, 0xE4, 0xC0), "no": (0xF5, 0xB7, 0xB1)}


def _pixels_of(png: Path, rgb: tuple[int, int, int], tolerance: int = 3) -> int:
    pixels = np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)
    return int(np.sum(np.all(np.abs(pixels - np.asarray(rgb)) <= tolerance, axis=-1)))


@pytest.mark.parametrize("study", sorted(LAYOUTS))
def test_study_page_shows_results_and_verdicts_first(study_site: str, study: str, tmp_path: Path) -> None:
    check = load_page(f"{study_site}/{section_folder(study, 'quick')}/index.html", tmp_path / "page.png")
    assert check.console_messages == (), check.console_messages
    # in the first 1280 x 900 screen: the header rows of the results and claims tables (the runs table
    # below has grey ones) and the verdicts' coloured cells; the fixture's summary (see
    # test_figures_tracked.METRICS) supports source_count's reward claim and none of the others
    assert _pixels_of(check.screenshot, HEADER_RGB) > 5_000, "no results table header on screen"
    assert _pixels_of(check.screenshot, VERDICT_RGB["no"]) > 2_000, "no claim verdicts on screen"
    if study == "source_count":
        assert _pixels_of(check.screenshot, VERDICT_RGB["yes"]) > 2_000, "no supported claim on screen"
