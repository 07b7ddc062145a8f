"""Figure pages: offline interactive HTML (plotly.js bundled once per folder), PNG and index pages.

Each folder of ``dashboards/`` holds one ``plotly.min.js`` and one HTML page per figure that loads it
by relative path (``include_plotlyjs="directory"``), so the pages work offline and the library is not
copied into every page. PNGs are written by kaleido through the system's Chromium; where no browser
is available the PNG step is skipped with a message saying why.

A study's page (its folder's ``index.html``) opens with the blocks of :mod:`workbench.figures.study_page`
(results, verdicts, runs), then the figures; long text folds in ``<details>`` elements, so the first
screen holds the results (the leaderboard's page: its chart and claims, :mod:`.leaderboard_page`).
"""

from __future__ import annotations

import dataclasses
import html
import shutil
from collections.abc import Sequence
from pathlib import Path

import plotly.graph_objects as go

_PAGE_CSS = """
body { font-family: system-ui, sans-serif; margin: 2rem auto; max-width: 70rem; color: #222; }
h1 { font-size: 1.5rem; } h2 { font-size: 1.15rem; margin-top: 1.6rem; }
li { margin: 0.35rem 0; } .meta { color: #666; font-size: 0.9rem; }
img.thumb { max-width: 32rem; border: 1px solid #ddd; display: block; margin: 0.3rem 0 1rem; }
.scroll { overflow-x: auto; }
table.results { border-collapse: collapse; font-size: 0.85rem; margin: 0.4rem 0 1rem; }
table.results th, table.results td { border: 1px solid #ccc; padding: 0.15rem 0.5rem; text-align: left; }
table.results th { background: #dbe9f6; }
table.results td.num { font-variant-numeric: tabular-nums; white-space: nowrap; }
td.yes { background: #b7e4c0; font-weight: 600; } td.no { background: #f5b7b1; font-weight: 600; }
td.undecided { background: #e3e3e3; } .note { color: #8a4b00; } table.runs th { background: #eeeeee; }
table.claims td { padding: 0.1rem 0.5rem; } table.claims td:not(:last-child) { white-space: nowrap; }
.chart { margin: 0.4rem 0 0.6rem; }
details { margin: 0.6rem 0 1rem; } summary { cursor: pointer; font-weight: 600; color: #1f4e79; }
"""


@dataclasses.dataclass(frozen=True)
class FigurePage:
    """One written figure: its files and the caption the index shows."""

    name: str
    title: str
    caption: str
    html_path: Path
    png_path: Path | None


def browser_path() -> str | None:
    """The Chromium binary kaleido and the page tests use, if installed."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    return None


def export_png(fig: go.Figure, path: Path, width: int = 1100, height: int = 650) -> bool:
    """Write ``fig`` as PNG with kaleido; False (and nothing written) when no browser is available."""
    if browser_path() is None:
        return False
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.write_image(str(path), width=width, height=height, scale=1)
    return True


def write_figure_page(
    fig: go.Figure,
    folder: Path,
    name: str,
    title: str,
    caption: str,
    png: bool = True,
    png_height: int = 650,
) -> FigurePage:
    """Write ``<folder>/<name>.html`` (and a ``png_height`` pixels high ``.png`` when possible)."""
    folder.mkdir(parents=True, exist_ok=True)
    html_path = folder / f"{name}.html"
    fig.write_html(
        str(html_path),
        include_plotlyjs="directory",
        full_html=True,
        config={"displaylogo": False, "responsive": True},
    )
    png_path = folder / f"{name}.png"
    wrote_png = png and export_png(fig, png_path, height=png_height)
    return FigurePage(name, title, caption, html_path, png_path if wrote_png else None)


def write_index(
    folder: Path, title: str, pages: Sequence[FigurePage], intro: str = "", blocks: Sequence[str] = ()
) -> Path:
    """Write ``<folder>/index.html`` linking every page with its caption (and PNG thumbnail).

    ``blocks``: HTML shown before the figures, in order (a study's results, verdicts and runs).
    """
    items = []
    for page in pages:
        thumb = ""
        if page.png_path is not None:
            thumb = (
                f'<img class="thumb" src="{html.escape(page.png_path.name)}" alt="{html.escape(page.title)}">'
            )
        items.append(
            f'<li><a href="{html.escape(page.html_path.name)}">{html.escape(page.title)}</a>'
            f'<div class="meta">{html.escape(page.caption)}</div>{thumb}</li>'
        )
    body = "\n".join(items) if items else "<li>No figures.</li>"
    intro_html = f"<p>{html.escape(intro)}</p>" if intro else ""
    path = folder / "index.html"
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(
        "<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{_PAGE_CSS}</style></head>"
        f"<body><h1>{html.escape(title)}</h1>{intro_html}{''.join(blocks)}"
        f"<h2>Figures</h2><ul>{body}</ul></body></html>\n"
    )
    return path


def write_top_index(root: Path, sections: Sequence[tuple[str, str, str]]) -> Path:
    """Write ``<root>/index.html`` linking each ``(folder, title, caption)`` section's index."""
    path = root / "index.html"
    root.mkdir(parents=True, exist_ok=True)
    items = "\n".join(
        f'<li><a href="{html.escape(folder)}/index.html">{html.escape(title)}</a>'
        f'<div class="meta">{html.escape(caption)}</div></li>'
        for folder, title, caption in sections
    )
    path.write_text(
        "<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
        f"<title>HEV EMS workbench dashboards</title><style>{_PAGE_CSS}</style></head>"
        "<body><h1>HEV energy-management workbench: dashboards</h1>"
        "<p>Figures of the paper regenerated from tracked runs (MLflow), one section per study.</p>"
        f"<ul>{items or '<li>No studies have figures yet.</li>'}</ul></body></html>\n"
    )
    return path
