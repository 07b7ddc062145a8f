"""The leaderboard's rows and verdicts: per strategy and cycle the seeds' statistics, and the claims
tested on them.

Rows (:class:`Row`): per strategy and cycle, mean and 95 % CI over seeds of ``gap_to_dp_pct`` (fuel above
the least fuel at the rollout's own final SOC), ``reward_gap_to_dp_pct`` (eq. (7) against the eq. (7)
DP) and ``final_soc``; the baselines (DP, ECMS tuned on the known cycle, A-ECMS, rule) from the runner's
per-target baselines, one run each (n = 1, low = high = mean).

Verdicts (:func:`verdicts`), "best learned < A-ECMS" and "best learned < rule" in ``gap_to_dp_pct``:

* per target: the causal learned strategy with the lowest mean on that cycle, its seeds against the
  baseline's one value, one-sided one-sample t-test at 95 % (:func:`workbench.stats.below`);
* over the held-out set (``cycle = "held_out"``): the causal learned strategy with the lowest mean over
  the held-out cycles of its per-cycle seed means, paired over cycles: the differences (its seed mean
  minus the baseline, per cycle) against 0, one-sided one-sample t-test (a paired t-test).

The best strategy is chosen on the numbers it is then tested with, which favours the learned side: the
p-value is therefore Bonferroni-adjusted for the choice, ``min(1, m p)`` over the ``m`` causal learned
strategies it was chosen from, and a claim is supported when that is below 0.05. Adding strategies to
the board makes each claim harder to support, as it should.
Fewer than two seeds (or cycles) leave a verdict undecidable: ``supported`` and ``p_value`` null.

Charge-sustaining verdicts (:class:`ChargeRule`), "best charge-sustaining learned < A-ECMS" and "< rule":
the same tests over only the learned rows whose mean final SOC is at least the initial SOC minus the
board's ``charge_tolerance_soc`` (over the held-out set: on every held-out cycle). ``gap_to_dp_pct`` is
fair to a strategy that ends low (its yardstick is the least fuel to that same final SOC), but a
controller that drains the battery is not a charge-sustaining HEV EMS, and a claim it wins says nothing
about one that is. The Bonferroni factor stays the number of all causal learned strategies: the choice
ranged over all of them, the SOC filter included.

Goal verdicts (the project's goal: "within 1 % of DP" on each target), "best learned < 1 % above DP"
and "best charge-sustaining learned < 1 % above DP" per target, with the board's ``goal_gap_pct``: the
same best row's seeds against that number, one-sided one-sample t-test, Bonferroni as above. Supported
means the mean is below it at 95 %, not only the point estimate, so a row at 0.99 % on 5 seeds may not
be.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any

from workbench.stats import MeanCI, below, mean_ci95
from workbench.studies.board_spec import CYCLE_SETS, CycleSet, Leaderboard, Strategy
from workbench.studies.context import RunSpec

ROW_METRICS = ("gap_to_dp_pct", "reward_gap_to_dp_pct", "final_soc")
VERDICT_METRIC = "gap_to_dp_pct"
# The runner's baselines (workbench.studies.baselines) as leaderboard strategies: key, name, causal.
BASELINE_STRATEGIES: tuple[tuple[str, str, bool], ...] = (
    ("dp", "DP", False),
    ("ecms", "ECMS", False),
    ("aecms", "A-ECMS", True),
    ("rule", "rule", True),
)
VERDICT_BASELINES = ("aecms", "rule")
ALPHA = 0.05  # level of every verdict, after the Bonferroni adjustment (module docstring)
HELD_OUT_CYCLE = "held_out"  # the ``cycle`` of a verdict over the held-out set


@dataclasses.dataclass(frozen=True)
class Row:
    """One strategy on one cycle: mean and 95 % CI over seeds of :data:`ROW_METRICS`."""

    strategy: str
    key: str
    causal: bool
    learned: bool
    cycle: str
    cycle_set: CycleSet
    stats: dict[str, MeanCI]
    values: tuple[float, ...] = ()  # the seeds' gap_to_dp_pct (learned rows), for the verdicts

    @property
    def n(self) -> int:
        return self.stats[VERDICT_METRIC].n if VERDICT_METRIC in self.stats else 0

    @property
    def gap(self) -> float:
        ci = self.stats.get(VERDICT_METRIC)
        return math.nan if ci is None else ci.mean

    @property
    def final_soc(self) -> float:
        """The mean final SOC over seeds (NaN when the row has none)."""
        ci = self.stats.get("final_soc")
        return math.nan if ci is None else ci.mean

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "strategy": self.strategy,
            "causal": self.causal,
            "cycle": self.cycle,
            "cycle_set": self.cycle_set,
            "n": self.n,
        }
        for metric in ROW_METRICS:
            ci = self.stats.get(metric, MeanCI(math.nan, math.nan, math.nan, 0))
            out[metric] = {"mean": _num(ci.mean), "low": _num(ci.low), "high": _num(ci.high)}
        return out


def _num(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def learned_row(
    strategy: Strategy, cycle: str, cycle_set: CycleSet, metrics: Mapping[str, Sequence[float]]
) -> Row:
    """A learned strategy's row from its seeds' values per metric."""
    stats = {m: mean_ci95(list(metrics.get(m, ()))) for m in ROW_METRICS}
    gaps = tuple(float(v) for v in metrics.get(VERDICT_METRIC, ()) if math.isfinite(float(v)))
    return Row(strategy.name, strategy.key, strategy.causal, True, cycle, cycle_set, stats, gaps)


def baseline_row(key: str, cycle: str, cycle_set: CycleSet, metrics: Mapping[str, float | None]) -> Row:
    """A baseline's row from its one run: n = 1, low = high = mean."""
    name, causal = next((n, c) for k, n, c in BASELINE_STRATEGIES if k == key)
    stats: dict[str, MeanCI] = {}
    for m in ROW_METRICS:
        v = metrics.get(m)
        value = math.nan if v is None else float(v)
        stats[m] = (
            MeanCI(value, value, value, 1)
            if math.isfinite(value)
            else MeanCI(math.nan, math.nan, math.nan, 0)
        )
    return Row(name, key, causal, False, cycle, cycle_set, stats)


@dataclasses.dataclass(frozen=True)
class Verdict:
    """A claim on one cycle (or the held-out set) with the test behind it."""

    claim: str
    cycle: str
    supported: bool | None
    p_value: float | None
    strategy: str | None  # the best learned strategy tested
    learned: float  # its mean (per target) or mean of per-cycle means (held-out set)
    baseline: float  # the baseline's value (or mean over the held-out cycles)
    n: int  # seeds (per target) or cycles (held-out set)
    test: str
    # Mean final SOC of the learned strategy and of the baseline (per target, or the mean over the set's
    # cycles): gap_to_dp_pct is at each rollout's own final SOC, so a claim won by a strategy that does
    # not sustain the charge is printed with the SOC it ended at (the text, not the JSON's fixed keys).
    learned_soc: float = math.nan
    baseline_soc: float = math.nan

    def to_json(self) -> dict[str, Any]:
        return {
            "claim": self.claim,
            "cycle": self.cycle,
            "supported": self.supported,
            "p_value": self.p_value,
        }

    @property
    def text(self) -> str:
        if self.supported is None:
            word = "undecidable" + ("" if self.strategy else " (no learned result)")
        else:
            word = ("supported" if self.supported else "not supported") + f" at 95 % (p = {self.p_value:.3g})"
        what = ""
        if self.strategy:
            socs = math.isfinite(self.learned_soc) and math.isfinite(self.baseline_soc)
            mine, theirs = (
                f" (final SOC {x:.3f})" if socs else "" for x in (self.learned_soc, self.baseline_soc)
            )
            what = f"; {self.strategy}: {self.learned:.3g} %{mine} vs {self.baseline:.3g} %{theirs}"
        return f"{self.claim} on {self.cycle}: {word}{what}, n = {self.n} ({self.test})"


@dataclasses.dataclass(frozen=True)
class ChargeRule:
    """Which learned rows sustain the charge: mean final SOC >= ``initial_soc - tolerance_soc``."""

    initial_soc: float
    tolerance_soc: float

    @property
    def min_final_soc(self) -> float:
        return self.initial_soc - self.tolerance_soc

    def sustains(self, row: Row) -> bool:
        return math.isfinite(row.final_soc) and row.final_soc >= self.min_final_soc - 1e-9

    @property
    def description(self) -> str:
        return (
            f"learned rows with mean final SOC >= {self.min_final_soc:.3f} only (initial SOC "
            f"{self.initial_soc:g} minus charge_tolerance_soc {self.tolerance_soc:g})"
        )


def _claim(baseline: str, charge: ChargeRule | None = None) -> str:
    name = next(n for k, n, _ in BASELINE_STRATEGIES if k == baseline)
    return f"best {'charge-sustaining ' if charge else ''}learned < {name}"


def _goal_claim(goal_pct: float, charge: ChargeRule | None = None) -> str:
    return f"best {'charge-sustaining ' if charge else ''}learned < {goal_pct:g} % above DP"


def _decide(
    claim: str, cycle: str, strategy: str, values: Sequence[float], reference: float, test: str, m: int
) -> Verdict:
    """``below``'s test of the best of ``m`` strategies, its p-value Bonferroni-adjusted for that choice."""
    cmp = below(claim, values, reference)
    test = f"{test}; p Bonferroni-adjusted for the best of {m} learned strategies"
    if math.isnan(cmp.p_value):
        return Verdict(claim, cycle, None, None, strategy, cmp.mean_a, reference, cmp.n_a, test)
    p = min(1.0, m * cmp.p_value)
    return Verdict(claim, cycle, p < ALPHA, p, strategy, cmp.mean_a, reference, cmp.n_a, test)


def _with_rule(test: str, charge: ChargeRule | None) -> str:
    return test if charge is None else f"{test}; {charge.description}"


def cycle_verdict(
    rows: Sequence[Row], cycle: str, baseline: str, charge: ChargeRule | None = None
) -> Verdict:
    """The claim "best learned < baseline" on one cycle: the best causal learned row's seeds against the
    baseline's one value; with ``charge``, the best of the rows that sustain the charge."""
    claim = _claim(baseline, charge)
    test = _with_rule("one-sided one-sample t-test of the seeds against the baseline's one run", charge)
    here = [r for r in rows if r.cycle == cycle]
    ref = next((r.gap for r in here if not r.learned and r.key == baseline), math.nan)
    ref_soc = next((r.final_soc for r in here if not r.learned and r.key == baseline), math.nan)
    return _best_below(here, claim, cycle, ref, test, charge, ref_soc)


def goal_verdict(
    rows: Sequence[Row], cycle: str, goal_pct: float, charge: ChargeRule | None = None
) -> Verdict:
    """The claim "best learned < ``goal_pct`` % above DP" on one cycle: the best causal learned row's
    seeds against ``goal_pct``; with ``charge``, the best of the rows that sustain the charge."""
    claim = _goal_claim(goal_pct, charge)
    test = _with_rule(f"one-sided one-sample t-test of the seeds against {goal_pct:g} %", charge)
    return _best_below([r for r in rows if r.cycle == cycle], claim, cycle, goal_pct, test, charge)


def _best_below(
    here: Sequence[Row],
    claim: str,
    cycle: str,
    ref: float,
    test: str,
    charge: ChargeRule | None,
    ref_soc: float = math.nan,
) -> Verdict:
    """The best causal learned row of ``here`` (one cycle; with ``charge``, of those that sustain it),
    its seeds against ``ref`` (:func:`_decide`, Bonferroni over every causal learned row)."""
    learned = [r for r in here if r.learned and r.causal and math.isfinite(r.gap)]
    eligible = [r for r in learned if charge is None or charge.sustains(r)]
    if not eligible or not math.isfinite(ref):
        return Verdict(claim, cycle, None, None, None, math.nan, ref, 0, test)
    best = min(eligible, key=lambda r: r.gap)
    verdict = _decide(claim, cycle, best.strategy, best.values, ref, test, len(learned))
    return dataclasses.replace(verdict, learned=best.gap, learned_soc=best.final_soc, baseline_soc=ref_soc)


def set_verdict(
    rows: Sequence[Row],
    cycle_set: CycleSet,
    baseline: str,
    label: str = HELD_OUT_CYCLE,
    charge: ChargeRule | None = None,
) -> Verdict:
    """The claim "best learned < baseline" over a cycle set, paired over its cycles (module docstring);
    with ``charge``, among the strategies that sustain the charge on every cycle of the set."""
    claim = _claim(baseline, charge)
    test = _with_rule(
        "paired over cycles: one-sided t-test of the per-cycle seed means minus the baseline", charge
    )
    in_set = [r for r in rows if r.cycle_set == cycle_set]
    ref = {r.cycle: r.gap for r in in_set if not r.learned and r.key == baseline and math.isfinite(r.gap)}
    per_strategy: dict[str, dict[str, float]] = {}
    drains: set[str] = set()
    for r in in_set:
        if r.learned and r.causal and math.isfinite(r.gap) and r.cycle in ref:
            per_strategy.setdefault(r.strategy, {})[r.cycle] = r.gap
            if charge is not None and not charge.sustains(r):
                drains.add(r.strategy)
    eligible = {s: v for s, v in per_strategy.items() if s not in drains}
    if not eligible:
        return Verdict(claim, label, None, None, None, math.nan, math.nan, 0, test)
    best = min(eligible, key=lambda s: sum(eligible[s].values()) / len(eligible[s]))
    means = eligible[best]
    diffs = [means[c] - ref[c] for c in means]
    base_mean = sum(ref[c] for c in means) / len(means)
    verdict = _decide(claim, label, best, diffs, 0.0, test, len(per_strategy))
    socs = {(r.learned, r.strategy if r.learned else r.key, r.cycle): r.final_soc for r in in_set}
    return dataclasses.replace(
        verdict,
        learned=sum(means.values()) / len(means),
        baseline=base_mean,
        learned_soc=sum(socs.get((True, best, c), math.nan) for c in means) / len(means),
        baseline_soc=sum(socs.get((False, baseline, c), math.nan) for c in means) / len(means),
    )


def verdicts(
    rows: Sequence[Row], charge: ChargeRule | None = None, goal_pct: float | None = None
) -> list[Verdict]:
    """Per target and over the held-out set, against A-ECMS and the rule (module docstring); with
    ``charge``, each followed by the same claims over the charge-sustaining learned rows; with
    ``goal_pct``, then per target the goal claims (plain, then charge-sustaining with ``charge``)."""
    rules = (None,) if charge is None else (None, charge)
    targets = list(dict.fromkeys(r.cycle for r in rows if r.cycle_set == "target"))
    out = [cycle_verdict(rows, t, b, c) for t in targets for c in rules for b in VERDICT_BASELINES]
    if any(r.cycle_set == "held_out" for r in rows):
        out += [set_verdict(rows, "held_out", b, charge=c) for c in rules for b in VERDICT_BASELINES]
    if goal_pct is not None:
        out += [goal_verdict(rows, t, goal_pct, c) for t in targets for c in rules]
    return out


def charge_rule(board: Leaderboard, specs: Sequence[RunSpec]) -> ChargeRule:
    """The board's :class:`ChargeRule`: the strategies' initial SOC (one for all: it is in the vehicle
    key :func:`~workbench.studies.board_spec.check_sources` compares) and ``charge_tolerance_soc``."""
    return ChargeRule(specs[0].config().env.initial_soc, board.charge_tolerance_soc)


def ranked(rows: Sequence[Row]) -> list[Row]:
    """Rows by cycle set, cycle (in order of appearance) and mean ``gap_to_dp_pct`` (missing last)."""
    order = {c: i for i, c in enumerate(dict.fromkeys(r.cycle for r in rows))}
    return sorted(
        rows,
        key=lambda r: (
            CYCLE_SETS.index(r.cycle_set),
            order[r.cycle],
            not math.isfinite(r.gap),
            r.gap if math.isfinite(r.gap) else 0.0,
        ),
    )


@dataclasses.dataclass(frozen=True)
class Standings:
    """The leaderboard's result: rows (ranked), verdicts, and what ran."""

    title: str
    profile: str
    rows: tuple[Row, ...]
    verdicts: tuple[Verdict, ...]
    run_id: str | None = None  # the leaderboard's MLflow run
    studies: dict[str, str] = dataclasses.field(default_factory=dict)  # strategy key -> study parent run
    complete: bool = True
    wall_s: float = 0.0
    notes: tuple[str, ...] = ()
    # the vehicle every row ran on: name, file and content hash (workbench.data.vehicles.vehicle_hash)
    vehicle: dict[str, str] = dataclasses.field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """Exactly ``{"rows": [...], "verdicts": [...], "vehicle": {...}}`` (the ``--json`` contract)."""
        return {
            "rows": [r.to_json() for r in self.rows],
            "verdicts": [v.to_json() for v in self.verdicts],
            "vehicle": dict(self.vehicle),
        }


def ranked_by_set(rows: Sequence[Row]) -> list[tuple[CycleSet, list[tuple[int, Row]]]]:
    """Per cycle set that has rows (in :data:`CYCLE_SETS` order), its rows with their rank within
    their cycle (rows come ranked per cycle); the printed table and the page both show this."""
    out: list[tuple[CycleSet, list[tuple[int, Row]]]] = []
    for cycle_set in CYCLE_SETS:
        ranked: list[tuple[int, Row]] = []
        rank, last = 0, ""
        for r in rows:
            if r.cycle_set != cycle_set:
                continue
            rank = 1 if r.cycle != last else rank + 1
            last = r.cycle
            ranked.append((rank, r))
        if ranked:
            out.append((cycle_set, ranked))
    return out
