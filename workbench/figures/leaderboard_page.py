"""The leaderboard's page: per cycle set, bars of ``gap_to_dp_pct`` with 95 % CIs per strategy and cycle,
the verdicts and the ranked table (``workbench leaderboard`` writes it, default ``dashboards/leaderboard/``,
``dashboards/leaderboard-quick/`` for the quick profile).

The first screen is the picture and the answers: the bars of every cycle set in one chart, then one line
per claim (supported or not, its p-value, the row tested). The verdicts in full (the test behind each
p-value, the means and final SOCs) fold below in a ``<details>`` element, then the ranked tables and the
figure pages. The page is drawn from :class:`~workbench.studies.board_verdicts.Standings` (what the command
ranked), so it shows exactly the printed numbers; every number's run is in MLflow under the leaderboard
run, linked at the top. Plotly.js is bundled once per folder
(:func:`workbench.figures.pages.write_figure_page`).
"""

from __future__ import annotations

import html
import math
from collections.abc import Sequence
from pathlib import Path

import plotly.colors
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from workbench.figures.pages import FigurePage, write_figure_page, write_index
from workbench.figures.study_page import DEFAULT_MLFLOW_UI_URL, _mean_ci, _table
from workbench.studies.board_spec import CYCLE_SETS
from workbench.studies.board_verdicts import ROW_METRICS, Row, Standings, ranked_by_set

SET_TITLES = {
    "target": "the two targets (TDC1, TDC2)",
    "held_out": "held-out CMAP cycles (zero-shot: the experts; no agent trained on them)",
    "certification": "certification cycles",
}
METRIC_TITLES = {
    "gap_to_dp_pct": "fuel gap to DP at own final SOC (%)",
    "reward_gap_to_dp_pct": "reward gap to the eq. (7) DP (%)",
    "final_soc": "final SOC (-)",
}


def _errors(rows: Sequence[Row], metric: str) -> tuple[list[float], list[float]]:
    plus, minus = [], []
    for r in rows:
        ci = r.stats[metric]
        ok = math.isfinite(ci.low) and math.isfinite(ci.high)
        plus.append(ci.high - ci.mean if ok else 0.0)
        minus.append(ci.mean - ci.low if ok else 0.0)
    return plus, minus


# The zoomed figure's ceiling: this many times the rule's largest mean gap in the set. The rule is the
# weakest causal baseline, so every bar cut there loses to it; without the zoom one such row (SAC at
# 30-40 %) flattens the rows that matter (DP's neighbours at 0-2 %) to the axis.
ZOOM_OVER_RULE = 1.25


def set_figure(
    rows: Sequence[Row], cycle_set: str, metric: str = "gap_to_dp_pct", ceiling: float | None = None
) -> go.Figure:
    """Grouped bars: one group per cycle of ``cycle_set``, one bar per strategy, 95 % CI error bars.

    ``ceiling``: the y axis ends there; a bar above it is drawn cut at the ceiling, hatched, without its
    error bar and with its value written on it (and in its hover text), so no number is hidden."""
    in_set = [r for r in rows if r.cycle_set == cycle_set]
    cycles = list(dict.fromkeys(r.cycle for r in in_set))
    fig = go.Figure()
    for strategy in dict.fromkeys(r.strategy for r in in_set):
        mine = {r.cycle: r for r in in_set if r.strategy == strategy}
        shown = [mine[c] for c in cycles if c in mine and math.isfinite(mine[c].stats[metric].mean)]
        plus, minus = _errors(shown, metric)
        means = [r.stats[metric].mean for r in shown]
        cut = [ceiling is not None and m > ceiling for m in means]
        causal = shown[0].causal if shown else True
        fig.add_trace(
            go.Bar(
                name=strategy + ("" if causal else " (not causal)"),
                x=[r.cycle for r in shown],
                y=[ceiling if c else m for m, c in zip(means, cut, strict=True)],
                error_y={
                    "type": "data",
                    "array": [0.0 if c else e for e, c in zip(plus, cut, strict=True)],
                    "arrayminus": [0.0 if c else e for e, c in zip(minus, cut, strict=True)],
                    "visible": True,
                },
                text=[f"{m:.3g} (cut)" if c else "" for m, c in zip(means, cut, strict=True)],
                textposition="inside",
                marker_pattern_shape=["/" if c else "" for c in cut],
                hovertext=[f"n = {r.n}, mean {m:.4g}" for r, m in zip(shown, means, strict=True)],
            )
        )
    title = f"{METRIC_TITLES.get(metric, metric)}: {SET_TITLES.get(cycle_set, cycle_set)}"
    if ceiling is not None:
        title += f" (axis cut at {ceiling:.3g}; hatched bars are above it)"
        fig.update_yaxes(range=[min(0.0, *(_lows(in_set, metric))), ceiling])
    fig.update_layout(
        title=title,
        barmode="group",
        xaxis_title="cycle",
        yaxis_title=METRIC_TITLES.get(metric, metric),
        template="plotly_white",
        legend_title="strategy",
    )
    return fig


def _lows(rows: Sequence[Row], metric: str) -> list[float]:
    return [r.stats[metric].low for r in rows if math.isfinite(r.stats[metric].low)]


def zoom_ceiling(rows: Sequence[Row], cycle_set: str) -> float | None:
    """The zoomed gap figure's ceiling for ``cycle_set`` (:data:`ZOOM_OVER_RULE` x the rule's largest
    mean gap there), or None when the set has no rule row or no bar above it (nothing to zoom)."""
    in_set = [r for r in rows if r.cycle_set == cycle_set and math.isfinite(r.gap)]
    rule = [r.gap for r in in_set if not r.learned and r.key == "rule"]
    if not rule or max(rule) <= 0.0:
        return None
    ceiling = ZOOM_OVER_RULE * max(rule)
    return ceiling if any(r.gap > ceiling for r in in_set) else None


# The overview's height: its margins, its legend's lines (entries of about OVERVIEW_LEGEND_CHAR_PX per
# character of the name plus a symbol, wrapped at OVERVIEW_LEGEND_WIDTH_PX) and this much per cycle set
# (one row of bars each); small enough that the one-line claims follow on the first screen (1280 x 800)
# of a small board.
OVERVIEW_BASE_PX = 70
OVERVIEW_LEGEND_LINE_PX = 29
OVERVIEW_LEGEND_CHAR_PX = 6.3
OVERVIEW_LEGEND_WIDTH_PX = 1000
OVERVIEW_SET_PX = 150
OVERVIEW_ID = "leaderboard-overview"  # the overview chart's element id on the page (a stable anchor)


def overview_figure(rows: Sequence[Row]) -> go.Figure:
    """Every cycle set's ``gap_to_dp_pct`` bars in one chart, a row of bars per set: the bars and 95 %
    CIs of :func:`set_figure`, cut at :func:`zoom_ceiling` where one applies (the full bars are on the
    set's own figure page), one colour and one legend entry per strategy across the sets."""
    sets = [s for s in CYCLE_SETS if any(r.cycle_set == s for r in rows)]
    titles = []
    ceilings = [zoom_ceiling(rows, s) for s in sets]
    for cycle_set, ceiling in zip(sets, ceilings, strict=True):
        cut = "" if ceiling is None else f" (axis cut at {ceiling:.3g} %; hatched bars are above it)"
        titles.append(f"{SET_TITLES.get(cycle_set, cycle_set)}{cut}")
    names = {r.strategy + ("" if r.causal else " (not causal)") for r in rows if r.cycle_set in sets}
    legend_px = sum(45 + OVERVIEW_LEGEND_CHAR_PX * len(n) for n in names)
    legend_lines = math.ceil(legend_px / OVERVIEW_LEGEND_WIDTH_PX)
    height = int(OVERVIEW_BASE_PX + OVERVIEW_LEGEND_LINE_PX * legend_lines + OVERVIEW_SET_PX * len(sets))
    spacing = min(0.3, 62 / height)  # room for the set's tick labels and the next set's title
    fig = make_subplots(rows=max(1, len(sets)), cols=1, subplot_titles=titles, vertical_spacing=spacing)
    palette = plotly.colors.qualitative.Dark24
    colours: dict[str, str] = {}
    for i, (cycle_set, ceiling) in enumerate(zip(sets, ceilings, strict=True), start=1):
        for trace in set_figure(rows, cycle_set, ceiling=ceiling).data:
            name = str(trace.name)
            first = name not in colours
            colours.setdefault(name, palette[len(colours) % len(palette)])
            trace.update(legendgroup=name, showlegend=first, marker_color=colours[name], textfont_size=9)
            fig.add_trace(trace, row=i, col=1)
        if ceiling is not None:
            fig.update_yaxes(range=[min(0.0, *_lows(rows, "gap_to_dp_pct")), ceiling], row=i, col=1)
        fig.update_yaxes(title_text="gap to DP (%)", row=i, col=1)
    fig.update_annotations(font_size=13)  # the subplot titles
    fig.update_layout(
        barmode="group",
        template="plotly_white",
        height=height,
        margin={"t": 28, "b": 10, "l": 60, "r": 10},
        legend={"orientation": "h", "yanchor": "top", "y": -0.08, "x": 0.0, "font": {"size": 11}},
    )
    return fig


def overview_html(fig: go.Figure) -> str:
    """The overview chart as an element of the page (plotly.js from the folder's bundle)."""
    height = int(fig.layout.height or 600)
    chart = fig.to_html(
        full_html=False,
        include_plotlyjs="directory",
        div_id=OVERVIEW_ID,
        default_height=f"{height}px",
        config={"displaylogo": False, "responsive": True},
    )
    title = f"{METRIC_TITLES['gap_to_dp_pct']}: mean and 95 % CI per strategy and cycle"
    return f'<h2>{html.escape(title)}</h2><div class="chart">{chart}</div>'


def claims_summary_html(standings: Standings) -> str:
    """One line per claim: supported or not, the claim and its cycle, the p-value and the row tested."""
    rows, css = [], []
    for v in standings.verdicts:
        word, cls = _supported(v.supported)
        p = "-" if v.p_value is None else f"{v.p_value:.3g}"
        cells = [word, html.escape(v.claim), html.escape(v.cycle), p, html.escape(v.strategy or "-")]
        rows.append(cells)
        css.append([cls, "", "", "num", ""])
    header = ["supported", "claim", "cycle", "p-value", "best learned row tested"]
    return "<h2>Claims at 95 %</h2>" + _table(header, rows, css, kind="results claims")


def _supported(value: bool | None) -> tuple[str, str]:
    if value is None:
        return "undecidable", "undecided"
    return ("yes", "yes") if value else ("no", "no")


def table_html(rows: Sequence[Row]) -> str:
    """The ranked rows per cycle set: cycle, rank, strategy, causal, n, mean [95 % CI] per metric."""
    out = []
    for cycle_set, ranked in ranked_by_set(rows):
        body = []
        for rank, r in ranked:
            stats = [_mean_ci(r.stats[m].mean, r.stats[m].low, r.stats[m].high) for m in ROW_METRICS]
            causal = "yes" if r.causal else "no"
            cells = [html.escape(r.cycle), str(rank), html.escape(r.strategy), causal, str(r.n)]
            body.append([*cells, *(html.escape(s) for s in stats)])
        header = ["cycle", "rank", "strategy", "causal", "n", *(METRIC_TITLES[m] for m in ROW_METRICS)]
        out.append(f"<h2>{html.escape(SET_TITLES[cycle_set])}</h2>" + _table(header, body))
    return "".join(out)


def verdicts_html(standings: Standings) -> str:
    """The verdicts in full (claim, cycle, best learned, p-value, supported, the verdict's text: the means,
    final SOCs and test behind it), folded in a ``<details>`` element under the one-line claims."""
    rows, css = [], []
    for v in standings.verdicts:
        word, cls = _supported(v.supported)
        p = "-" if v.p_value is None else f"{v.p_value:.3g}"
        best = html.escape(v.strategy or "-")
        rows.append([html.escape(v.claim), html.escape(v.cycle), best, p, word, html.escape(v.text)])
        css.append(["", "", "", "num", cls, ""])
    header = ["claim", "cycle", "best learned", "p-value", "supported", "verdict"]
    summary = (
        f"Verdicts at 95 % in full: the means, final SOCs and test behind each of the {len(rows)} claims"
    )
    return f"<details><summary>{html.escape(summary)}</summary>{_table(header, rows, css)}</details>"


def write_leaderboard_page(
    standings: Standings,
    folder: Path,
    png: bool = True,
    experiment_id: str | None = None,
    mlflow_ui_url: str = DEFAULT_MLFLOW_UI_URL,
) -> Path:
    """Write the figures (the overview, then one per cycle set and metric) and ``index.html``, which opens
    with the overview chart and the one-line claims (module docstring); returns the index path."""
    pages: list[FigurePage] = []
    sets = [s for s in CYCLE_SETS if any(r.cycle_set == s for r in standings.rows)]
    overview = overview_figure(standings.rows) if sets else None
    if overview is not None:
        caption = (
            "Every cycle set in one chart: mean and 95 % CI over seeds per strategy and cycle (the baselines "
            "are one run each); a set's axis is cut where a bar loses to the rule by far (its own page "
            "shows it whole)."
        )
        title = f"Overview: {METRIC_TITLES['gap_to_dp_pct']} per cycle set"
        height = int(overview.layout.height)
        page = write_figure_page(overview, folder, "overview", title, caption, png=png, png_height=height)
        pages.append(page)
    for cycle_set in sets:
        for metric in ("gap_to_dp_pct", "final_soc"):
            fig = set_figure(standings.rows, cycle_set, metric)
            caption = (
                f"Mean and 95 % CI over seeds per strategy and cycle; the baselines are one run each. "
                f"{METRIC_TITLES[metric]}."
            )
            title = f"{SET_TITLES[cycle_set]}: {METRIC_TITLES[metric]}"
            pages.append(write_figure_page(fig, folder, f"{cycle_set}-{metric}", title, caption, png=png))
            ceiling = zoom_ceiling(standings.rows, cycle_set) if metric == "gap_to_dp_pct" else None
            if ceiling is not None:
                fig = set_figure(standings.rows, cycle_set, metric, ceiling)
                caption = (
                    f"The same bars with the axis cut at {ZOOM_OVER_RULE} x the rule's largest gap "
                    f"({ceiling:.3g} %): the bars above it (every one loses to the rule) are hatched, cut "
                    "and labelled with their value, so the rows near DP can be told apart."
                )
                name = f"{cycle_set}-{metric}-zoomed"
                pages.append(write_figure_page(fig, folder, name, f"{title}, zoomed", caption, png=png))
    link = ""
    if standings.run_id:
        if experiment_id:
            url = f"{mlflow_ui_url.rstrip('/')}/#/experiments/{experiment_id}/runs/{standings.run_id}"
            link = f'<a href="{html.escape(url)}">{html.escape(standings.run_id[:12])}</a>'
        else:
            link = html.escape(standings.run_id[:12])
        link = f"; leaderboard run in MLflow: {link} (the strategies' studies nest under it)"
    on = ""
    if standings.vehicle:
        v = standings.vehicle
        on = (
            f"; vehicle {html.escape(v['name'])} (content hash <code>{html.escape(v['content_hash'])}</code>)"
        )
    meta = f"<p class='meta'>Profile {html.escape(standings.profile)}{on}{link}.</p>"
    chart = "" if overview is None else overview_html(overview)
    notes = "".join(f"<p class='note'>Note: {html.escape(n)}</p>" for n in standings.notes)
    terms = (
        "<p class='meta'>gap_to_dp_pct: fuel above the least fuel the model reaches on the cycle ending at "
        "the rollout's own final SOC; reward_gap_to_dp_pct: eq. (7) against the eq. (7) DP. DP and ECMS "
        "know the whole cycle (not causal).</p>"
    )
    blocks = [
        meta,
        chart,
        claims_summary_html(standings),
        notes,
        terms,
        verdicts_html(standings),
        table_html(standings.rows),
    ]
    return write_index(folder, standings.title, pages, blocks=blocks)
