"""Generated pages load in real headless Chromium with no console errors and render non-blank."""

from __future__ import annotations

import functools
import http.server
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import plotly.graph_objects as go
import pytest
from PIL import Image

from workbench.figures.browser import load_page
from workbench.figures.pages import browser_path, write_figure_page, write_index, write_top_index

pytestmark = pytest.mark.skipif(
    browser_path() is None, reason="Debian's chromium is not installed (.ci/run installs it with apt)"
)


@pytest.fixture()
def site(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A small dashboard tree served on 127.0.0.1 by a real HTTP server."""
    root = tmp_path / "dashboards"
    fig = go.Figure(go.Scatter(x=np.arange(100), y=np.sin(np.arange(100) / 8), name="soc"))
    fig.update_layout(title="Fig. 5: SOC", xaxis_title="time (s)", yaxis_title="SOC (-)")
    page = write_figure_page(fig, root / "demo", "fig05_soc", "Fig. 5: SOC", "SOC trajectories, 3 seeds")
    write_index(root / "demo", "demo study", [page])
    write_top_index(root, [("demo", "demo study", "1 figure")])
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(root))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", root
    finally:
        server.shutdown()
        server.server_close()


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
