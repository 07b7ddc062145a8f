"""Study results: mean and 95 % CI over seeds per condition, each of the paper's claims with a verdict,
and the deterministic baselines beside them.

Conditions are the design points without the seed. Metrics: the evaluated ``total_reward``,
``fuel_l_per_100km``, ``soc_corrected_fuel_l_per_100km``, ``final_soc``, ``gap_to_dp_pct`` and
``reward_gap_to_dp_pct`` (both defined in :mod:`workbench.metrics`), the expert's zero-shot
``expert_*`` and the learning-efficiency metrics.

Baselines (:mod:`workbench.studies.baselines`): per target DP (eq. (7)), ECMS (tuned on the known cycle,
not causal), A-ECMS and the rule-based EMS in the same metrics, one deterministic run each. Two more
claims per target (:data:`BASELINE_CLAIMS`): the learned EMS uses less fuel than A-ECMS, and than the
rule. The learned side is the *best-mean condition* on that target: the condition with the lowest mean
``gap_to_dp_pct`` over its seeds, chosen on the same seeds it is then tested with (which favours the
learned EMS); its seeds' ``gap_to_dp_pct`` are tested against the baseline's one value with a one-sided
one-sample t-test at 95 % (:func:`workbench.stats.below`).

Files under ``studies/results/<name>/``: ``trials.csv|parquet`` (one row per recorded trial),
``summary.csv|parquet`` (one row per condition and metric), ``baselines.csv|parquet`` (one row per
target and baseline) and ``claims.json`` (everything, as ``workbench study summary --json`` prints it).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import optuna
import polars as pl

from workbench.paths import studies_dir
from workbench.stats import below, greater, mean_ci95
from workbench.studies import storage as st
from workbench.studies.baselines import BASELINE_METRICS, LABELS, baseline_rows, stored
from workbench.studies.context import RunSpec
from workbench.studies.definition import (
    VEHICLE_SOURCE,
    Claim,
    Design,
    evaluated_targets,
    level_str,
    target_label,
    vehicle_source,
)
from workbench.studies.records import load_study, trials_table
from workbench.studies.tuning import to_env, to_ppo
from workbench.tags import REFERENCE, RETRY_BELOW

SUMMARY_METRICS = (
    "total_reward",
    "fuel_l_per_100km",
    "soc_corrected_fuel_l_per_100km",
    "final_soc",
    "gap_to_dp_pct",
    "reward_gap_to_dp_pct",
    "expert_total_reward",
    "expert_gap_to_dp_pct",
    "expert_reward_gap_to_dp_pct",
    "jumpstart_reward",
    "final_reward",
    "episodes_to_95pct",
    "seconds_to_95pct",
    "normalized_auc",
)
DESIGN_KEYS = tuple(f.name for f in dataclasses.fields(Design))


@dataclasses.dataclass(frozen=True)
class Verdict:
    """A claim on one target: its pairwise tests and the overall verdict."""

    statement: str
    target: str
    metric: str
    supported: bool | None  # None: undecidable (fewer than 2 seeds per group)
    text: str
    tests: tuple[dict[str, Any], ...]
    condition: str = ""  # the baseline claims: the learned condition tested (its design levels)
    # "greater" (supported or not) or "not_less" (a >= b: not contradicted or contradicted)
    relation: str = "greater"


@dataclasses.dataclass(frozen=True)
class Summary:
    """A study's per-trial table, per-condition statistics and claim verdicts."""

    study: str
    name: str  # the Optuna study name (<name>-<profile>)
    trials: pl.DataFrame
    table: pl.DataFrame
    verdicts: tuple[Verdict, ...]
    failed: tuple[dict[str, Any], ...]
    best: dict[str, Any] | None = None  # tune studies: best trial vs the paper defaults
    baselines: tuple[dict[str, Any], ...] = ()  # one row per target and baseline (baseline_rows)

    def claims_json(self) -> list[dict[str, Any]]:
        return [dataclasses.asdict(v) for v in self.verdicts]

    def to_json(self) -> dict[str, Any]:
        return {
            "study": self.study,
            "optuna_study": self.name,
            "conditions": self.table.to_dicts(),
            "claims": self.claims_json(),
            "baselines": list(self.baselines),
            "failed": list(self.failed),
            "best": self.best,
        }


def trial_rows(study: optuna.Study) -> tuple[pl.DataFrame, list[dict[str, Any]]]:
    """Recorded trials (done, pruned and failed ones that hold their slot) as a flat table."""
    rows: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    below = int(study.user_attrs.get(RETRY_BELOW, -1))
    for r in trials_table(study):
        if r["status"] not in ("done", "failed", "pruned"):
            continue
        if r["status"] == "failed" and r["number"] < below:
            continue
        row: dict[str, Any] = {"trial": r["number"], "status": r["status"], "reason": r["reason"]}
        cell = r["cell"] or {}
        for key in DESIGN_KEYS:
            if key in (cell.get("levels") or {}):
                row[key] = level_str(cell["levels"][key])
        source = vehicle_source(dict(cell.get("levels") or {}))
        if source is not None:
            row[VEHICLE_SOURCE] = source
        row["seed"] = cell.get("seed", r["params"].get("seed"))
        row["value"] = r["value"]
        row.update({k: v for k, v in r["params"].items() if k not in row})
        for k, v in r["metrics"].items():
            row[k] = math.nan if v is None else float(v)
        for k, v in r["timings"].items():
            row[f"time_{k}"] = float(v)
        row["mlflow_run_id"] = r["run_id"]
        rows.append(row)
        if r["status"] == "failed":
            failed.append({"trial": r["number"], "slot": r["slot"], "reason": r["reason"]})
    return pl.DataFrame(rows, infer_schema_length=None) if rows else pl.DataFrame(), failed


def condition_table(trials: pl.DataFrame, factors: Sequence[str]) -> pl.DataFrame:
    """Mean and 95 % CI over seeds per condition (factor levels) and metric, over done trials."""
    if trials.is_empty() or "status" not in trials.columns:
        return pl.DataFrame()
    done = trials.filter(pl.col("status") == "done")
    keys = [f for f in factors if f in trials.columns]
    out: list[dict[str, Any]] = []
    groups = done.partition_by(keys, as_dict=True, maintain_order=True) if keys else {(): done}
    for level, frame in groups.items():
        for metric in SUMMARY_METRICS:
            if metric not in frame.columns:
                continue
            ci = mean_ci95(frame[metric].cast(pl.Float64).to_list())
            row = dict(zip(keys, level, strict=True))
            row.update({"metric": metric, "mean": ci.mean, "ci_low": ci.low, "ci_high": ci.high, "n": ci.n})
            out.append(row)
    return pl.DataFrame(out) if out else pl.DataFrame()


def _on_vehicle(done: pl.DataFrame, vehicle: str | None) -> pl.DataFrame:
    """The rows of target vehicle ``vehicle`` (all rows for None)."""
    if vehicle is None or "target_vehicle" not in done.columns:
        return done
    return done.filter(pl.col("target_vehicle") == vehicle)


def _values(done: pl.DataFrame, factor: str, level: str, target: str | None, metric: str) -> list[float]:
    if factor not in done.columns:
        return []
    frame = done.filter(pl.col(factor) == level)
    if target is not None and "target" in frame.columns:
        frame = frame.filter(pl.col("target") == target)
    if metric not in frame.columns:
        return []
    return [float(v) for v in frame[metric].to_list() if v is not None]


def verdict(claim: Claim, done: pl.DataFrame, target: str | None, vehicle: str | None = None) -> Verdict:
    """Test one claim on one target (adjacent pairs of ``claim.levels``; all must hold), on target
    vehicle ``vehicle`` when the study has target vehicles (the verdict's target is then
    ``vehicle/target``)."""
    sign = 1.0 if claim.better == "higher" else -1.0
    done = _on_vehicle(done, vehicle)
    tests: list[dict[str, Any]] = []
    decided: list[bool | None] = []
    for a, b in zip(claim.levels, claim.levels[1:], strict=False):
        xa = [sign * v for v in _values(done, claim.factor, a, target, claim.metric)]
        xb = [sign * v for v in _values(done, claim.factor, b, target, claim.metric)]
        if claim.relation == "greater":
            cmp = greater(f"{claim.factor}={a} > {claim.factor}={b}", xa, xb)
            ok: bool | None = None if math.isnan(cmp.p_value) else cmp.supported
        else:  # a >= b is contradicted when b > a is significant
            cmp = greater(f"{claim.factor}={b} > {claim.factor}={a}", xb, xa)
            ok = None if math.isnan(cmp.p_value) else not cmp.supported
        decided.append(ok)
        tests.append({**dataclasses.asdict(cmp), "verdict": cmp.verdict, "better": claim.better})
    label = None if target is None else target_label(target, vehicle)
    where = f" on {label}" if label else ""
    if any(d is None for d in decided):
        supported, word = None, "undecidable (needs >= 2 seeds per group)"
    elif claim.relation == "greater":
        supported = all(d is True for d in decided)
        word = "supported at 95 %" if supported else "not supported at 95 %"
    else:
        supported = all(d is True for d in decided)
        word = "not contradicted at 95 %" if supported else "contradicted at 95 %"
    ps = ", ".join(f"p = {t['p_value']:.3g}" for t in tests if not math.isnan(t["p_value"]))
    text = f"{claim.statement}{where}: {word}" + (f" ({ps})" if ps else "")
    return Verdict(
        claim.statement, label or "", claim.metric, supported, text, tuple(tests), relation=claim.relation
    )


@dataclasses.dataclass(frozen=True)
class BaselineClaim:
    """The learned EMS against one deterministic baseline: lower ``gap_to_dp_pct`` (module docstring)."""

    statement: str
    baseline: str


BASELINE_CLAIMS = (
    BaselineClaim(
        "the learned EMS uses less fuel than A-ECMS (gap to the yardstick, the best-mean condition's "
        "seeds vs A-ECMS's one run)",
        "aecms",
    ),
    BaselineClaim(
        "the learned EMS uses less fuel than the rule-based EMS (gap to the yardstick, the best-mean "
        "condition's seeds vs the rule's one run)",
        "rule",
    ),
)
BASELINE_CLAIM_METRIC = "gap_to_dp_pct"


def best_condition(
    done: pl.DataFrame, target: str, metric: str = BASELINE_CLAIM_METRIC
) -> tuple[str, list[float]] | None:
    """The condition with the lowest mean ``metric`` on ``target``: its name and its seeds' values.

    The name lists its design levels (``n_source=20, include_targets=true, init=expert``); None when no
    done trial on ``target`` has a finite value.
    """
    if done.is_empty() or metric not in done.columns:
        return None
    frame = done.filter(pl.col("target") == target) if "target" in done.columns else done
    keys = [k for k in DESIGN_KEYS if k in frame.columns and k not in ("target", "target_vehicle")]
    groups = frame.partition_by(keys, as_dict=True, maintain_order=True) if keys else {(): frame}
    best: tuple[float, str, list[float]] | None = None
    for level, group in groups.items():
        values = [float(v) for v in group[metric].to_list() if v is not None and math.isfinite(float(v))]
        if not values:
            continue
        mean = sum(values) / len(values)
        if best is None or mean < best[0]:
            # a scratch cell has no source vehicle: no "source_vehicle=None" in its name
            name = ", ".join(f"{k}={v}" for k, v in zip(keys, level, strict=True) if v is not None)
            best = (mean, name, values)
    return None if best is None else (best[1], best[2])


def baseline_verdict(
    claim: BaselineClaim,
    done: pl.DataFrame,
    record: dict[str, Any] | None,
    target: str,
    vehicle: str | None = None,
) -> Verdict:
    """Test ``claim`` on ``target`` (on target vehicle ``vehicle``, if the study has them): the best-mean
    condition's seeds against the baseline's value."""
    label = LABELS.get(claim.baseline, claim.baseline)
    where = target_label(target, vehicle)
    run = ((record or {}).get("targets", {}).get(where) or {}).get("runs", {}).get(claim.baseline)
    value = None if run is None else run["metrics"].get(BASELINE_CLAIM_METRIC)
    best = best_condition(_on_vehicle(done, vehicle), target)
    head = f"{claim.statement} on {where}"
    target = where
    if value is None or best is None:
        missing = "no baseline run on this target" if value is None else "no learned result on this target"
        return Verdict(
            claim.statement, target, BASELINE_CLAIM_METRIC, None, f"{head}: undecidable ({missing})", ()
        )
    condition, values = best
    cmp = below(f"{condition} < {claim.baseline}", values, float(value))
    if math.isnan(cmp.p_value):
        supported, word = None, "undecidable (needs >= 2 seeds)"
    else:
        supported = cmp.supported
        word = "supported at 95 %" if supported else "not supported at 95 %"
        word += f" (p = {cmp.p_value:.3g})"
    text = (
        f"{head}: {word}; best-mean condition {condition}: {cmp.mean_a:.3g} % over {cmp.n_a} seed(s), "
        f"{label}: {float(value):.3g} %"
    )
    test = {
        **dataclasses.asdict(cmp),
        "verdict": cmp.verdict,
        "better": "lower",
        "baseline": claim.baseline,
        "condition": condition,
    }
    return Verdict(claim.statement, target, BASELINE_CLAIM_METRIC, supported, text, (test,), condition)


def summarize_study(spec: RunSpec, study: optuna.Study | None = None) -> Summary:
    """The summary of a study from its storage (complete or not: missing cells just lower ``n``)."""
    study = study or load_study(spec)
    trials, failed = trial_rows(study)
    defn = spec.definition
    best = None
    rows: tuple[dict[str, Any], ...] = ()
    if defn.kind == "tune":
        table = pl.DataFrame()
        best = best_vs_defaults(study)
        verdicts: tuple[Verdict, ...] = ()
    else:
        factors = [*defn.factors()]
        table = condition_table(trials, factors)
        done = trials.filter(pl.col("status") == "done") if not trials.is_empty() else trials
        pairs = evaluated_targets(defn)
        named = len(pairs) > 1 or pairs[0][1] is not None  # a single target needs no "on TDC1"
        verdicts = tuple(verdict(c, done, t if named else None, v) for c in defn.claims for t, v in pairs)
        record = stored(study)
        verdicts += tuple(baseline_verdict(c, done, record, t, v) for c in BASELINE_CLAIMS for t, v in pairs)
        rows = tuple(baseline_rows(record))
    return Summary(defn.name, spec.name, trials, table, verdicts, tuple(failed), best, rows)


def best_vs_defaults(study: optuna.Study) -> dict[str, Any] | None:
    """The best complete tune trial against the paper-defaults reference trial."""
    done = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        return None
    best = max(done, key=lambda t: float(t.value or -math.inf))
    ref = next((t for t in done if t.user_attrs.get(REFERENCE)), None)
    out: dict[str, Any] = {
        "best_trial": best.number,
        "best_value": best.value,
        "best_ppo": {k: list(v) if isinstance(v, tuple) else v for k, v in to_ppo(dict(best.params)).items()},
        "best_env": to_env(dict(best.params)),
        "defaults_trial": None if ref is None else ref.number,
        "defaults_value": None if ref is None else ref.value,
        "n_complete": len(done),
    }
    if ref is not None and ref.value is not None and best.value is not None:
        out["improvement"] = best.value - ref.value
    return out


def results_dir(study: str) -> Path:
    return studies_dir() / "results" / study


def write_results(summary: Summary, folder: Path | None = None) -> dict[str, str]:
    """CSV + Parquet of the trials and the condition table, and ``claims.json``; returns the paths."""
    folder = folder or results_dir(summary.name)
    folder.mkdir(parents=True, exist_ok=True)
    files: dict[str, str] = {}
    baselines = pl.DataFrame(list(summary.baselines)) if summary.baselines else pl.DataFrame()
    for stem, frame in (("trials", summary.trials), ("summary", summary.table), ("baselines", baselines)):
        if frame.is_empty():
            continue
        flat = frame.select([c for c in frame.columns if frame[c].dtype != pl.Object])
        flat.write_csv(folder / f"{stem}.csv")
        flat.write_parquet(folder / f"{stem}.parquet")
        files[f"{stem}.csv"] = str(folder / f"{stem}.csv")
        files[f"{stem}.parquet"] = str(folder / f"{stem}.parquet")
    claims = folder / "claims.json"
    claims.write_text(json.dumps(summary.to_json(), indent=2, default=_json_default))
    files["claims.json"] = str(claims)
    return files


def _json_default(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return str(value)


EMS_COLUMNS = {
    "total_reward": "total reward",
    "fuel_l_per_100km": "fuel L/100km",
    "soc_corrected_fuel_l_per_100km": "SOC-corr. fuel",
    "final_soc": "final SOC",
    "gap_to_dp_pct": "gap to DP %",
    "reward_gap_to_dp_pct": "reward gap to DP %",
}
LEARNING_COLUMNS = {
    "expert_total_reward": "expert zero-shot",
    "jumpstart_reward": "jumpstart",
    "final_reward": "final (last 5 ep.)",
    "episodes_to_95pct": "ep. to 95 %",
    "seconds_to_95pct": "s to 95 %",
    "normalized_auc": "norm. AUC",
}


def table_rows(summary: Summary, columns: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """Rows for a printed table: one per condition, ``mean [low, high]`` for each metric in ``columns``."""
    table = summary.table
    if table.is_empty():
        return []
    columns = columns or {m: m for m in SUMMARY_METRICS}
    keys = [c for c in table.columns if c in DESIGN_KEYS]
    rows: dict[tuple[Any, ...], dict[str, Any]] = {}
    for r in table.to_dicts():
        k = tuple(r[c] for c in keys)
        row = rows.setdefault(k, {**{c: r[c] for c in keys}, "n": r["n"]})
        if r["metric"] in columns:
            row[columns[r["metric"]]] = _fmt_ci(r["mean"], r["ci_low"], r["ci_high"])
    return list(rows.values())


def _fmt_ci(mean: float, low: float, high: float) -> str:
    if mean is None or not math.isfinite(mean):
        return "-"
    if low is None or not math.isfinite(low):
        return f"{mean:.4g}"
    return f"{mean:.4g} [{low:.4g}, {high:.4g}]"


def baseline_table_rows(summary: Summary) -> list[dict[str, Any]]:
    """Rows for the printed baseline table: one per target and baseline, :data:`EMS_COLUMNS` headings."""
    rows = []
    for r in summary.baselines:
        row: dict[str, Any] = {"target": r["target"], "baseline": r["label"]}
        for metric in BASELINE_METRICS:
            value = r.get(metric)
            row[EMS_COLUMNS.get(metric, metric)] = (
                "-" if value is None or not math.isfinite(value) else f"{value:.4g}"
            )
        rows.append(row)
    return rows


PROFILES = ("quick", "paper")  # the budget profiles a study name ``<definition>-<profile>`` can end with


def stored_studies(storage_url: str | None, definition: str) -> list[str]:
    """The studies of definition ``definition`` in the storage (names ``<definition>-...``), sorted."""
    names = optuna.get_all_study_names(st.open_storage(storage_url))
    return sorted(n for n in names if n.startswith(f"{definition}-"))


def missing_study_message(spec: RunSpec) -> str:
    """Why ``spec``'s study cannot be read, naming the studies of its definition that the storage holds,
    each with the option that selects it (``--profile quick``, or ``--study-name NAME``), e.g.
    "study 'source_count-paper' does not exist in this storage; stored: source_count-quick (use
    --profile quick)"."""
    defn = spec.definition.name
    others = [n for n in stored_studies(spec.storage_url, defn) if n != spec.name]
    head = f"study {spec.name!r} does not exist in this storage"
    if not others:
        return f"{head}; no study of {defn} is stored yet: start it with `workbench study run {defn}`"

    def option(name: str) -> str:
        suffix = name[len(defn) + 1 :]
        return f"--profile {suffix}" if suffix in PROFILES else f"--study-name {name}"

    return f"{head}; stored: " + ", ".join(f"{n} (use {option(n)})" for n in others)


def missing_board_message(specs: Sequence[RunSpec]) -> str | None:
    """For a board read from the stores (``leaderboard --no-train``): None when any of its strategies'
    studies (``specs``) is stored; else a message naming the profiles under which the storage holds
    them, e.g. "no study of this board's profile 'paper' is in this storage; stored under: quick
    (use --profile quick)"."""
    if not specs:
        return None
    found: set[str] = set()
    for spec in specs:
        names = stored_studies(spec.storage_url, spec.definition.name)
        if spec.name in names:
            return None
        found.update(n[len(spec.definition.name) + 1 :] for n in names)
    head = f"no study of this board's profile {specs[0].profile!r} is in this storage"
    profiles = [p for p in PROFILES if p in found]
    if not profiles:
        return f"{head}; none under another profile either"
    return f"{head}; stored under: " + ", ".join(f"{p} (use --profile {p})" for p in profiles)
