"""The published results: every committed snapshot (``studies/published/*.json``) rendered into the docs'
results pages and the README's headline table.

Numbers reach the README and ``docs/results/`` only this way (``workbench report``; ``--check`` says
which file differs from the rendering, and a test runs it on the committed snapshots). Rendering is a
pure function of the snapshots: the same files give the same bytes.

Pages: ``docs/results/index.md`` (one line per snapshot), ``docs/results/leaderboard-<profile>.md``
and ``docs/results/study-<name>-<profile>.md`` (claims first, one short line each, then the tables and
a provenance block). The README's table sits between :data:`START` and :data:`END`: one row per
strategy of the leaderboard snapshot (the paper profile's when published, else the quick one); a cycle
set of at most :data:`PER_CYCLE_MAX` cycles gets a column per cycle (mean [95 % CI] over seeds), a larger
one a column of the mean over its cycles (95 % CI over cycles).

Numbers: :func:`fmt`, three significant digits in fixed point (never fewer than the integer digits);
p-values below 0.001 as ``< 0.001``; run ids and commands as recorded; git shas to 12 characters.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from workbench.paths import project_root
from workbench.stats import mean_ci95
from workbench.studies.published import load_snapshot, page_name, published_dir
from workbench.studies.results import DESIGN_KEYS, EMS_COLUMNS, LEARNING_COLUMNS
from workbench.studies.vehicle_page import KIND as VEHICLES_KIND
from workbench.studies.vehicle_page import render_vehicles

START = "<!-- results:start -->"
END = "<!-- results:end -->"
SIGNIFICANT = 3
P_FLOOR = 0.001
PER_CYCLE_MAX = 2
SET_NAMES = {"target": "targets", "held_out": "held-out cycles", "certification": "certification cycles"}
SET_MEMBER = {"target": "target", "held_out": "held-out", "certification": "certification"}
SET_TITLES = {
    "target": "Targets (a student per seed trained on the cycle)",
    "held_out": "Held-out CMAP cycles (zero-shot: each seed's expert; no agent trained on them)",
    "certification": "Certification cycles (a student per seed trained on the cycle)",
}
ROW_METRICS = {
    "gap_to_dp_pct": "gap to DP % (own final SOC)",
    "reward_gap_to_dp_pct": "reward gap to DP %",
    "final_soc": "final SOC",
}


class ReadmeError(ValueError):
    """README.md without the results markers."""


# --- numbers ---------------------------------------------------------------------------------------------


def fmt(value: float | None) -> str:
    """``value`` to :data:`SIGNIFICANT` significant digits in fixed point; ``-`` for a missing one."""
    if value is None or not math.isfinite(value):
        return "-"
    if value == 0:
        return "0"
    digits = max(0, SIGNIFICANT - 1 - math.floor(math.log10(abs(value))))
    text = f"{value:.{digits}f}"
    return text[1:] if text.startswith("-") and float(text) == 0 else text


def fmt_ci(mean: float | None, low: float | None, high: float | None) -> str:
    """``mean [low, high]``, or the mean alone when there is no interval."""
    if low is None or high is None or not (math.isfinite(low) and math.isfinite(high)) or low == high:
        return fmt(mean)
    return f"{fmt(mean)} [{fmt(low)}, {fmt(high)}]"


def fmt_p(p: float) -> str:
    """``p = 0.0123``, or ``p < 0.001`` below :data:`P_FLOOR`."""
    return f"p < {P_FLOOR:g}" if p < P_FLOOR else f"p = {fmt(p)}"


def _sha(shas: Sequence[str]) -> str:
    return ", ".join(s[:12] + ("-dirty" if s.endswith("-dirty") else "") for s in shas) or "not recorded"


def _cell(text: str) -> str:
    """Text safe in a Markdown table cell."""
    return text.replace("|", "\\|").replace("\n", " ")


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    lines = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    return lines + ["| " + " | ".join(_cell(c) for c in r) + " |" for r in rows]


# --- pages -----------------------------------------------------------------------------------------------


def _source(file: str) -> str:
    return (
        f"Rendered by `workbench report` from `studies/published/{file}`, which `workbench report "
        "snapshot` wrote from the tracked runs; neither is edited by hand."
    )


def _cpu(prov: Mapping[str, Any]) -> str:
    recorded = "; ".join(f"{c['model']}, {c['cores']} cores" for c in prov["cpu"])
    parts = [recorded] if recorded else []
    if prov["runs_without_cpu"]:
        here = prov["cpu_at_snapshot"] or {}
        parts.append(
            f"not recorded by {prov['runs_without_cpu']} runs (the snapshot's machine: "
            f"{here.get('model', 'unknown')}, {here.get('cores')} cores)"
        )
    return "; ".join(parts) or "not recorded"


def _provenance(prov: Mapping[str, Any], runs: Sequence[tuple[str, str]]) -> list[str]:
    wall = prov["wall_clock_s"]
    rows = [
        ("command", "; ".join(f"`{c}`" for c in prov["commands"]) or "not recorded"),
        ("snapshot", f"`{prov['snapshot_command']}`"),
        (
            "date",
            f"{prov['first_run_start'] or '-'} to {prov['last_run_end'] or '-'} (runs' start and end, UTC)",
        ),
        ("git sha", _sha(prov["git_shas"])),
        ("CPU", _cpu(prov)),
        (
            "wall-clock",
            "-" if wall is None else f"{fmt(wall)} s ({fmt(wall / 60)} min), first start to last end",
        ),
        ("profile", prov["profile"]),
        ("seeds", ", ".join(str(s) for s in prov["seeds"]) or "-"),
        ("data hash", ", ".join(prov["data_hash"]) or "not recorded"),
        ("MLflow store", f"`{prov['mlflow_uri']}` ({prov['runs']} runs read)"),
        ("Optuna storage", prov["storage"]),
        *runs,
    ]
    return ["## Provenance", "", *_table(("", ""), [(k, v) for k, v in rows])]


def _verdict_line(v: Mapping[str, Any]) -> str:
    word = {True: "supported", False: "not supported", None: "undecidable"}[v["supported"]]
    line = f"- **{v['claim']}** on {v['cycle']}: {word}"
    if v["p_value"] is not None:
        line += f", {fmt_p(v['p_value'])}"
    if v["strategy"]:
        line += f"; {v['strategy']} {fmt(v['learned'])} % vs {fmt(v['baseline'])} %, n = {v['n']}"
    return line


def render_leaderboard(snap: Mapping[str, Any], file: str) -> str:
    """The page of a leaderboard snapshot."""
    prov = snap["provenance"]
    out = [f"# {snap['title']}: {snap['profile']} profile", "", _source(file), ""]
    vehicle = snap.get("vehicle")
    if vehicle:
        out += [
            f"Vehicle: `{vehicle['name']}` (`{vehicle['file']}`, content hash "
            f"`{vehicle['content_hash'][:12]}`).",
            "",
        ]
    if not snap["complete"]:
        out += [
            "**Incomplete board**: some cells had not run when the snapshot was written (notes below).",
            "",
        ]
    out += [
        "## Claims",
        "",
        "At 95 %, p Bonferroni-adjusted for the choice of the best learned strategy.",
        "",
    ]
    out += [_verdict_line(v) for v in snap["verdicts"]] or ["No claim was tested."]
    for cycle_set, title in SET_TITLES.items():
        rows = [r for r in snap["rows"] if r["cycle_set"] == cycle_set]
        if not rows:
            continue
        out += ["", f"## {title}", "", "Mean [95 % CI] over seeds, ranked per cycle by the gap to DP.", ""]
        body = [
            (
                r["cycle"],
                str(r["rank"]),
                r["strategy"],
                "yes" if r["causal"] else "no",
                str(r["n"]),
                *(fmt_ci(r[m]["mean"], r[m]["low"], r[m]["high"]) for m in ROW_METRICS),
                f"`{r['run_id']}`" if r["run_id"] else "-",
            )
            for r in rows
        ]
        out += _table(("cycle", "rank", "strategy", "causal", "n", *ROW_METRICS.values(), "MLflow run"), body)
    tests = sorted({v["test"] for v in snap["verdicts"]})
    if tests:
        out += ["", "## How each claim is tested", "", *(f"- {t}" for t in tests)]
    if snap["notes"]:
        out += ["", "## Notes", "", *(f"- {n}" for n in snap["notes"])]
    runs = [("leaderboard run", ", ".join(f"`{r}`" for r in prov["leaderboard_run_ids"]) or "-")]
    runs += [(f"study run: {k}", f"`{v}`") for k, v in prov["study_run_ids"].items()]
    out += ["", *_provenance(prov, runs)]
    return "\n".join(out) + "\n"


def _claim_line(c: Mapping[str, Any]) -> str:
    if c["relation"] == "not_less":  # a >= b holds unless b > a is significant
        word = {True: "not contradicted", False: "contradicted", None: "undecidable"}[c["supported"]]
    else:
        word = {True: "supported", False: "not supported", None: "undecidable"}[c["supported"]]
    ps = [p for p in c["p_values"] if p is not None]
    where = f" on {c['target']}" if c["target"] else ""
    line = f"- **{c['statement']}**{where}: {word}"
    if ps:
        line += " (" + ", ".join(fmt_p(p) for p in ps) + ")"
    return line + (f"; {c['condition']}" if c["condition"] else "")


def _condition_tables(snap: Mapping[str, Any]) -> list[str]:
    conditions = snap["conditions"]
    keys = [k for k in DESIGN_KEYS if any(k in c for c in conditions)]
    out: list[str] = []
    for heading, columns in (("EMS metrics", EMS_COLUMNS), ("Learning efficiency", LEARNING_COLUMNS)):
        grid: dict[tuple[str, ...], dict[str, str]] = {}
        for c in conditions:
            level = tuple(str(c.get(k, "-")) for k in keys)
            row = grid.setdefault(level, {"n": str(c["n"])})
            if c["metric"] in columns:
                row[c["metric"]] = fmt_ci(c["mean"], c["ci_low"], c["ci_high"])
        shown = [m for m in columns if any(m in row for row in grid.values())]
        if not shown:
            continue
        body = [(*level, row["n"], *(row.get(m, "-") for m in shown)) for level, row in grid.items()]
        out += ["", f"## {heading}", "", "Mean [95 % CI] over seeds per condition.", ""]
        out += _table((*keys, "n", *(columns[m] for m in shown)), body)
    return out


def render_study(snap: Mapping[str, Any], file: str) -> str:
    """The page of a study snapshot."""
    cells = snap["cells"]
    out = [f"# {snap['title']}: {snap['profile']} profile", "", _source(file), ""]
    if not snap["complete"]:
        out += [f"**Incomplete study**: {cells['done']} of {cells['total']} cells done.", ""]
    out += ["## Claims", "", "One-sided tests at 95 %.", ""]
    out += [_claim_line(c) for c in snap["claims"]] or ["No claim was tested."]
    out += _condition_tables(snap)
    if snap["baselines"]:
        metrics = [m for m in EMS_COLUMNS if any(m in b for b in snap["baselines"])]
        body = [
            (b["target"], b["label"], *(fmt(b.get(m)) for m in metrics), f"`{b['mlflow_run_id']}`")
            for b in snap["baselines"]
        ]
        out += ["", "## Baselines", "", "One deterministic run each.", ""]
        out += _table(("target", "baseline", *(EMS_COLUMNS[m] for m in metrics), "MLflow run"), body)
    best = snap["best"]
    if best:
        body = [
            (k, json.dumps(v, sort_keys=True) if isinstance(v, (dict, list)) else str(v))
            for k, v in sorted(best.items())
        ]
        out += ["", "## Best trial", "", *_table(("", ""), body)]
    if snap["failed"]:
        out += ["", "## Failed cells", "", *(f"- {json.dumps(f, sort_keys=True)}" for f in snap["failed"])]
    prov = snap["provenance"]
    runs = [("study run", f"`{prov['study_run_id']}`" if prov["study_run_id"] else "-")]
    out += ["", *_provenance(prov, runs)]
    return "\n".join(out) + "\n"


def render_index(snaps: Mapping[str, Mapping[str, Any]]) -> str:
    """The overview: one row per snapshot (``snaps``: file name -> snapshot), linking its page."""
    out = ["# Results", ""]
    out += [
        "Every number here is rendered by `workbench report` from a committed snapshot in "
        "`studies/published/`, written from the tracked runs by `workbench report snapshot`.",
        "",
    ]
    if not snaps:
        out += [
            "No snapshot is published yet. After a board or a study ran, write one with "
            "`workbench report snapshot leaderboard --profile paper` (or `workbench report snapshot study "
            "NAME --profile paper`), commit it and run `make report`.",
        ]
        return "\n".join(out) + "\n"
    body = []
    for file, snap in snaps.items():
        title = snap["title"]
        prov = snap["provenance"]
        body.append(
            (
                f"[{title}]({page_name(snap)})",
                snap["kind"],
                snap["profile"],
                prov["date"] or "-",
                _sha(prov["git_shas"]),
                f"`{file}`",
            )
        )
    out += _table(("result", "kind", "profile", "date", "git sha", "snapshot"), body)
    return "\n".join(out) + "\n"


# --- the README's headline table -------------------------------------------------------------------------


def _set_columns(rows: Sequence[Mapping[str, Any]]) -> list[tuple[str, str, list[str]]]:
    """(header, cycle set, its cycles) per column: a column per cycle of a small set, else one per set."""
    out: list[tuple[str, str, list[str]]] = []
    for cycle_set, name in SET_NAMES.items():
        cycles = list(dict.fromkeys(r["cycle"] for r in rows if r["cycle_set"] == cycle_set))
        if not cycles:
            continue
        if len(cycles) <= PER_CYCLE_MAX:
            out += [(f"{c} ({SET_MEMBER[cycle_set]})", cycle_set, [c]) for c in cycles]
        else:
            out.append((f"{name}: mean of {len(cycles)}, CI over cycles", cycle_set, cycles))
    return out


def _headline_cell(rows: Sequence[Mapping[str, Any]], cycles: Sequence[str]) -> tuple[str, float]:
    """The cell of one strategy and column, and its mean gap (NaN when any cycle lacks it)."""
    by_cycle = {r["cycle"]: r for r in rows}
    got = [by_cycle.get(c) for c in cycles]
    if any(r is None or r["gap_to_dp_pct"]["mean"] is None for r in got):
        return "-", math.nan
    present = [r for r in got if r is not None]
    if len(present) == 1:
        gap, soc = present[0]["gap_to_dp_pct"], present[0]["final_soc"]["mean"]
        return f"{fmt_ci(gap['mean'], gap['low'], gap['high'])}; SOC {fmt(soc)}", float(gap["mean"])
    ci = mean_ci95([float(r["gap_to_dp_pct"]["mean"]) for r in present])
    socs = [r["final_soc"]["mean"] for r in present]
    soc = sum(socs) / len(socs) if all(s is not None for s in socs) else None
    return f"{fmt_ci(ci.mean, ci.low, ci.high)}; SOC {fmt(soc)}", ci.mean


def readme_table(snaps: Mapping[str, Mapping[str, Any]]) -> str:
    """The README's block between the markers: the headline board (paper profile first) or a note."""
    boards = {s["profile"]: (f, s) for f, s in snaps.items() if s["kind"] == "leaderboard"}
    chosen = boards.get("paper") or boards.get("quick") or next(iter(boards.values()), None)
    if chosen is None:
        note = "No leaderboard snapshot is published yet (`studies/published/`): see docs/results/index.md."
        return "\n".join(_table(("Results",), [(note,)]))
    file, snap = chosen
    columns = _set_columns(snap["rows"])
    strategies = list(dict.fromkeys(r["strategy"] for r in snap["rows"]))
    body: list[tuple[float, str, list[str]]] = []
    for name in strategies:
        mine = [r for r in snap["rows"] if r["strategy"] == name]
        cells = [_headline_cell(mine, cycles) for _, _, cycles in columns]
        causal = "yes" if mine[0]["causal"] else "no"
        first = cells[0][1] if cells else math.nan
        body.append((first, name, [name, causal, *(c for c, _ in cells)]))
    body.sort(key=lambda b: (not math.isfinite(b[0]), b[0] if math.isfinite(b[0]) else 0.0, b[1]))
    prov = snap["provenance"]
    lines = _table(("strategy", "causal", *(h for h, _, _ in columns)), [b[2] for b in body])
    lines += [
        "",
        f"Fuel gap to DP at the rollout's own final SOC, % (mean [95 % CI]) and final SOC. Rendered from "
        f"`studies/published/{file}`: profile {snap['profile']}, {prov['date'] or 'undated'}, git "
        f"{_sha(prov['git_shas'])}.",
    ]
    return "\n".join(lines)


def replace_block(readme: str, block: str, where: str = "README.md") -> str:
    """``readme`` with the text between :data:`START` and :data:`END` replaced by ``block``."""
    start, end = readme.find(START), readme.find(END)
    if start < 0 or end < start:
        raise ReadmeError(
            f"{where}: the headline results table needs the markers {START} and {END} (in that order, "
            "each on its own line) where the table goes"
        )
    return readme[: start + len(START)] + "\n" + block + "\n" + readme[end:]


# --- all files -------------------------------------------------------------------------------------------


def results_dir(root: Path | None = None) -> Path:
    return (root or project_root()) / "docs" / "results"


def load_published(root: Path | None = None) -> dict[str, dict[str, Any]]:
    """Every committed snapshot, by file name (sorted)."""
    folder = published_dir(root)
    return {p.name: load_snapshot(p) for p in sorted(folder.glob("*.json"))} if folder.is_dir() else {}


def rendered(root: Path | None = None) -> dict[Path, str]:
    """Every file ``workbench report`` writes, with its content: the pages and the README."""
    root = root or project_root()
    snaps = load_published(root)
    folder = results_dir(root)
    out: dict[Path, str] = {folder / "index.md": render_index(snaps)}
    for file, snap in snaps.items():
        kinds = {"leaderboard": render_leaderboard, VEHICLES_KIND: render_vehicles}
        out[folder / page_name(snap)] = kinds.get(snap["kind"], render_study)(snap, file)
    readme = root / "README.md"
    if not readme.is_file():
        raise ReadmeError(f"{readme}: no README.md to write the headline results table into")
    out[readme] = replace_block(readme.read_text(), readme_table(snaps), str(readme))
    return out


def stale_pages(root: Path | None = None, keep: Sequence[Path] = ()) -> list[Path]:
    """Pages under ``docs/results/`` that no snapshot renders (a snapshot was removed)."""
    folder = results_dir(root)
    return sorted(p for p in folder.glob("*.md") if p not in set(keep)) if folder.is_dir() else []


def differing(root: Path | None = None) -> list[Path]:
    """The files whose content differs from the rendering (missing ones included), and stale pages."""
    files = rendered(root)
    bad = [p for p, text in files.items() if not p.is_file() or p.read_text() != text]
    return sorted(bad + stale_pages(root, list(files)))


def write_report(root: Path | None = None) -> list[Path]:
    """Render every snapshot: write the pages and the README block, remove stale pages; returns the
    files that changed."""
    files = rendered(root)
    changed: list[Path] = []
    for path, text in files.items():
        if not path.is_file() or path.read_text() != text:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            changed.append(path)
    for path in stale_pages(root, list(files)):
        path.unlink()
        changed.append(path)
    return sorted(changed)
