"""The top of a study's page: what the study found, before any figure.

The results table (mean and 95 % CI per condition and target, from the study's summary), the claim
verdicts (one line per claim and target: its p-values and whether it is supported; each verdict's full
text folds below them in a ``<details>`` element, so the first screen holds the results and the
verdicts), and every run the figures draw linked to its MLflow UI page
(``<base>/#/experiments/<experiment id>/runs/<run id>``, base :data:`DEFAULT_MLFLOW_UI_URL`, the address
of ``make ui``). The summary is read generically
(:class:`~workbench.figures.tracked.StudyResults`): a metric or claim the runner adds shows up as is.
"""

from __future__ import annotations

import html
import math
from collections.abc import Mapping, Sequence

from workbench.figures.builders import BASELINE_STYLE, StudyData
from workbench.figures.tracked import StudyResults

DEFAULT_MLFLOW_UI_URL = "http://127.0.0.1:5000"  # where `make ui` (workbench ui) serves the MLflow UI

# Summary metrics in display order with their column titles (unit, direction); a metric the summary
# holds beyond these is shown under its own name after them, so new metrics appear without a change here.
EMS_METRICS = {
    "total_reward": "total reward (eq. 7), higher is better",
    "reward_gap_to_dp_pct": "reward gap to DP (%)",
    "gap_to_dp_pct": "fuel gap to DP at own final SOC (%)",
    "soc_corrected_fuel_l_per_100km": "SOC-corrected fuel (L/100 km)",
    "fuel_l_per_100km": "fuel (L/100 km)",
    "final_soc": "final SOC (-)",
}
_STAT_KEYS = ("metric", "mean", "ci_low", "ci_high", "n")


def mlflow_run_url(base_url: str, experiment_id: str, run_id: str) -> str:
    """The MLflow UI page of a run (``<base>/#/experiments/<id>/runs/<run id>``)."""
    return f"{base_url.rstrip('/')}/#/experiments/{experiment_id}/runs/{run_id}"


def _run_link(base_url: str, experiment_id: str | None, run_id: str | None) -> str:
    if not run_id:
        return "computed for these figures (not tracked)"
    if not experiment_id:  # no page address without it
        return html.escape(run_id[:12])
    url = mlflow_run_url(base_url, experiment_id, run_id)
    return f'<a href="{html.escape(url)}">{html.escape(run_id[:12])}</a>'


def _number(value: object) -> float | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(float(value)):
        return float(value)
    return None


def _mean_ci(mean: object, low: object, high: object) -> str:
    """``mean [low, high]`` to two significant digits of the interval's half-width (4 without one)."""
    m, lo, hi = _number(mean), _number(low), _number(high)
    if m is None:
        return "-"
    if lo is None or hi is None or hi <= lo:
        return f"{m:.4g}"
    decimals = max(0, 1 - math.floor(math.log10((hi - lo) / 2)))
    return f"{m:.{decimals}f} [{lo:.{decimals}f}, {hi:.{decimals}f}]"


def _table(
    header: Sequence[str],
    rows: Sequence[Sequence[str]],
    css: Sequence[Sequence[str]] = (),
    kind: str = "results",
) -> str:
    """An HTML table of class ``kind``; cells are HTML already (escape text before), ``css`` their classes."""
    head = "".join(f"<th>{h}</th>" for h in header)
    body = []
    for i, row in enumerate(rows):
        classes = css[i] if i < len(css) else ()
        cells = "".join(
            f'<td class="{classes[j]}">{cell}</td>' if j < len(classes) and classes[j] else f"<td>{cell}</td>"
            for j, cell in enumerate(row)
        )
        body.append(f"<tr>{cells}</tr>")
    return f'<div class="scroll"><table class="{kind}"><tr>{head}</tr>{"".join(body)}</table></div>'


def results_html(results: StudyResults | None) -> str:
    """The results table: one row per condition (and target), ``mean [95 % CI]`` per metric, then the
    study's metrics beyond :data:`EMS_METRICS` in a second table."""
    if results is None:
        return (
            "<h2>Results</h2><p class='note'>No summary yet: the study is not complete (its runner writes "
            "the results table and verdicts when the last trial ends).</p>"
        )
    keys: list[str] = []
    metrics: list[str] = []
    for row in results.conditions:
        keys.extend(k for k in row if k not in _STAT_KEYS and k not in keys)
        if row["metric"] not in metrics:
            metrics.append(str(row["metric"]))
    cells: dict[tuple[str, ...], dict[str, tuple[str, object]]] = {}
    for row in results.conditions:
        key = tuple("" if row.get(k) is None else str(row.get(k)) for k in keys)
        cells.setdefault(key, {})[str(row["metric"])] = (
            _mean_ci(row.get("mean"), row.get("ci_low"), row.get("ci_high")),
            row.get("n"),
        )
    ems = [m for m in EMS_METRICS if m in metrics]
    other = [m for m in metrics if m not in EMS_METRICS]
    out = [
        f"<h2>Results: mean [95 % CI] over seeds</h2><p class='meta'>From {html.escape(results.source)}.</p>"
    ]
    for group, titles in ((ems, [EMS_METRICS[m] for m in ems]), (other, other)):
        if not group:
            continue
        rows = []
        for key, by_metric in cells.items():
            n = next((v[1] for v in by_metric.values() if v[1] is not None), "")
            shown = [html.escape(by_metric[m][0]) if m in by_metric else "-" for m in group]
            rows.append([*(html.escape(k) or "(all)" for k in key), html.escape(str(n)), *shown])
        header = [*(html.escape(k) for k in keys), "n", *(html.escape(t) for t in titles)]
        out.append(_table(header, rows, [["", *[""] * len(keys), *["num"] * len(group)] for _ in rows]))
    if results.failed:
        out.append(f"<p class='note'>{len(results.failed)} failed trial(s) are not in the table.</p>")
    return "".join(out)


def _supported(value: object) -> tuple[str, str]:
    if value is True:
        return "yes", "yes"
    if value is False:
        return "no", "no"
    return "undecidable", "undecided"


def claims_html(results: StudyResults | None) -> str:
    """The claim verdicts, one line each (claim, target, metric, each pairwise test's p-value, supported
    yes/no), then each verdict's full text folded in a ``<details>`` element below them."""
    if results is None or not results.claims:
        return ""
    rows, css, texts = [], [], []
    for claim in results.claims:
        statement = str(claim["statement"])
        target = html.escape(str(claim.get("target") or "all targets"))
        tests = claim.get("tests") or []
        ps = [
            f"{html.escape(str(t.get('claim', '')))}: p = {p:.3g}"
            if (p := _number(t.get("p_value"))) is not None
            else f"{html.escape(str(t.get('claim', '')))}: no test (n < 2)"
            for t in tests
            if isinstance(t, Mapping)
        ]
        word, cls = _supported(claim.get("supported"))
        text = str(claim.get("text", ""))
        verdict = text[len(statement) :].lstrip(" :") if text.startswith(statement) else text
        rows.append(
            [
                html.escape(statement),
                target,
                html.escape(str(claim.get("metric", ""))),
                "<br>".join(ps) or "-",
                word,
            ]
        )
        css.append(["", "", "", "num", cls])
        texts.append([html.escape(statement), target, html.escape(verdict)])
    header = ["claim", "target", "metric", "p-value (one-sided Welch)", "supported"]
    summary = f"The {len(texts)} verdicts in full"
    full = _table(["claim", "target", "verdict"], texts)
    return (
        "<h2>Claims of the paper: verdicts at 95 %</h2>"
        + _table(header, rows, css)
        + f"<details><summary>{html.escape(summary)}</summary>{full}</details>"
    )


def _fmt(value: float | None, spec: str = ".4g") -> str:
    return "-" if value is None or not math.isfinite(value) else format(value, spec)


def runs_html(data: StudyData, mlflow_ui_url: str = DEFAULT_MLFLOW_UI_URL) -> str:
    """Every run the figures draw, linked to its MLflow UI page, with its headline metrics; the
    baselines (tracked, or computed for the page) per target; and the notes of what is missing."""
    rows, css = [], []
    for r in data.runs:
        rows.append(
            [
                html.escape(r.level),
                html.escape(data.label(r.target)),
                str(r.seed),
                _run_link(mlflow_ui_url, r.experiment_id, r.run_id),
                _fmt(r.metrics.get("total_reward")),
                _fmt(data.reward_gap(r.target, r.metrics), ".3g"),
                _fmt(r.metrics.get("final_soc"), ".3f"),
            ]
        )
        css.append(["", "", "num", "", "num", "num", "num"])
    for target in data.targets:
        for trace in data.baselines_on(target):
            rows.append(
                [
                    html.escape(BASELINE_STYLE[trace.name][2]),
                    html.escape(data.label(target)),
                    "-",
                    _run_link(mlflow_ui_url, trace.experiment_id, trace.run_id),
                    _fmt(trace.metrics.get("total_reward")),
                    _fmt(data.reward_gap(target, trace.metrics), ".3g"),
                    _fmt(trace.metrics.get("final_soc"), ".3f"),
                ]
            )
            css.append(["", "", "num", "", "num", "num", "num"])
    header = [
        "condition",
        "target",
        "seed",
        "MLflow run",
        "total reward",
        "reward gap to DP (%)",
        "final SOC",
    ]
    parent = ""
    if data.parent_run_id:
        link = _run_link(mlflow_ui_url, data.parent_experiment_id, data.parent_run_id)
        parent = f"<p>Study parent run: {link} (MLflow UI at {html.escape(mlflow_ui_url)}, `make ui`).</p>"
    notes = "".join(f"<p class='note'>Note: {html.escape(n)}</p>" for n in data.notes)
    return f"<h2>Runs</h2>{parent}{notes}" + _table(header, rows, css, kind="results runs")
