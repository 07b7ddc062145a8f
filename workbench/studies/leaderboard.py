"""The leaderboard: learned strategies and the deterministic baselines ranked on three cycle sets.

Definition: ``studies/leaderboard.toml`` (:class:`Leaderboard`), one entry per learned strategy (a
config overlay under ``studies/configs/``). Cycle sets (:func:`board_cycles`): ``target`` (TDC1, TDC2),
``held_out`` (the first ``held_out`` ids of ``data/leaderboard_held_out.json``, CMAP trips outside the
pool, :mod:`workbench.data.held_out`) and ``certification`` (UDDS, HWFET, US06, WLTC class 3b).

Training goes through the study runner: each learned strategy is one transfer study
(:func:`strategy_definition`: 20 source cycles that exclude the targets, init ``expert``, one cell per
target or certification cycle and seed), run with :func:`workbench.studies.runner.run`, so it resumes,
reuses experts and
students through the registries of the storage and is tracked in MLflow (the studies' parent runs nest
under one leaderboard run per profile and storage). The experts' sources are pool cycles; no evaluated
cycle is among them (the targets are excluded, the held-out cycles lie outside the pool, the
certification cycles are another dataset), which :func:`check_sources` asserts before anything runs.

The held-out cycles are evaluated **zero-shot**: no agent trains on them, neither expert nor student.
Their rows are each seed's expert (the model a transfer starts from, trained on the 20 source cycles),
deterministically rolled out on the cycle (:func:`evaluate_held_out`, logged on the expert's run as
``eval/<cycle>/*``, so it is done once); their baselines are added to the study's record
(:func:`~workbench.studies.baselines.ensure_baselines` with ``extra``). Targets and certification cycles
are transfer cells: a student per seed trains on that cycle for ``student_episodes`` episodes.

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

Goal verdicts (issue 17's goal: "within 1 % of DP" on each target), "best learned < 1 % above DP" and
"best charge-sustaining learned < 1 % above DP" per target, with the board's ``goal_gap_pct``: the same
best row's seeds against that number, one-sided one-sample t-test, Bonferroni as above. Supported means
the mean is below it at 95 %, not only the point estimate, so a row at 0.99 % on 5 seeds may not be.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import polars as pl
from mlflow.entities import Metric, RunTag
from optuna.trial import TrialState

from workbench.baselines.dp import cache_key
from workbench.config import ConfigError, from_mapping, read_file
from workbench.data import CERT_IDS, load_cycle, make_split
from workbench.data.held_out import load_held_out
from workbench.paths import project_root, studies_dir
from workbench.stats import MeanCI, below, mean_ci95
from workbench.studies import mlruns
from workbench.studies import runner as study_runner
from workbench.studies import storage as st
from workbench.studies.baselines import GRID, OBJECTIVE, ensure_baselines, stored
from workbench.studies.context import RunSpec
from workbench.studies.definition import (
    PROFILES,
    StudyDefinition,
    parse_definition,
    resolve_target,
    study_pool,
)
from workbench.studies.records import load_study
from workbench.studies.results import trial_rows
from workbench.tags import (
    CELL,
    INFO,
    LEADERBOARD_STUDIES,
    PARENT_RUN_ID,
    PROFILE,
    ROLE,
    STORAGE,
    TRIAL_STATUS,
    evaluated_tag,
)

CycleSet = Literal["target", "held_out", "certification"]
CYCLE_SETS: tuple[CycleSet, ...] = ("target", "held_out", "certification")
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
_KEY = re.compile(r"^[a-z0-9_]+$")


@dataclasses.dataclass(frozen=True)
class Strategy:
    """A learned strategy: a config overlay (relative to ``studies/``) and optional ``--set`` values."""

    key: str  # stable: it names the strategy's study (a new key trains again)
    name: str
    config: str
    causal: bool = True
    overrides: tuple[str, ...] = ()

    def config_path(self) -> Path:
        path = Path(self.config)
        return path if path.is_absolute() else studies_dir() / path


@dataclasses.dataclass(frozen=True)
class BoardProfile:
    """Budgets of one profile and how many cycles of each set it evaluates."""

    seeds: int = 5
    expert_steps: int | None = None
    expert_episodes: int | None = None
    student_episodes: int = 100
    held_out: int = 10  # the first N ids of the held-out manifest
    certification: tuple[str, ...] = ("udds", "hwfet", "us06", "wltc3b")


@dataclasses.dataclass(frozen=True)
class BoardProfiles:
    quick: BoardProfile = dataclasses.field(default_factory=BoardProfile)
    paper: BoardProfile = dataclasses.field(default_factory=BoardProfile)


@dataclasses.dataclass(frozen=True)
class Leaderboard:
    """``studies/leaderboard.toml``: the strategies, the cycle sets and the profiles."""

    title: str = "Leaderboard"
    n_source: int = 20
    targets: tuple[str, ...] = ("TDC1", "TDC2")
    held_out_file: str = "data/leaderboard_held_out.json"  # relative to the project root
    profiles: BoardProfiles = dataclasses.field(default_factory=BoardProfiles)
    strategies: tuple[Strategy, ...] = ()
    # The charge-sustaining verdicts' tolerance: a learned row sustains the charge when its mean final
    # SOC >= the initial SOC minus this (module docstring, :class:`ChargeRule`).
    charge_tolerance_soc: float = 0.01
    # The goal verdicts' threshold in gap_to_dp_pct (module docstring): issue 17's "within 1 % of DP".
    goal_gap_pct: float = 1.0

    def profile(self, name: str) -> BoardProfile:
        if name not in PROFILES:
            raise ConfigError(f"leaderboard: unknown profile {name!r}; valid profiles are: quick, paper")
        prof: BoardProfile = getattr(self.profiles, name)
        return prof

    def held_out_path(self) -> Path:
        path = Path(self.held_out_file)
        return path if path.is_absolute() else project_root() / path


def leaderboard_path() -> Path:
    """``studies/leaderboard.toml``."""
    return studies_dir() / "leaderboard.toml"


def load_leaderboard(path: Path | str | None = None) -> Leaderboard:
    """Parse and check the leaderboard file (default ``studies/leaderboard.toml``)."""
    p = Path(path) if path is not None else leaderboard_path()
    return parse_leaderboard(read_file(p), str(p))


def parse_leaderboard(data: dict[str, Any], where: str = "leaderboard") -> Leaderboard:
    """Build and check a leaderboard from a mapping; errors name the file, the field and the value."""
    rest = dict(data)
    raw = rest.pop("strategies", [])
    if not isinstance(raw, list) or not raw:
        raise ConfigError(f"{where}: strategies must be a non-empty array of tables ([[strategies]])")
    strategies = tuple(from_mapping(Strategy, s, f"{where}.strategies[{i}]") for i, s in enumerate(raw))
    board = dataclasses.replace(from_mapping(Leaderboard, rest, where), strategies=strategies)
    keys = [s.key for s in strategies]
    for i, s in enumerate(strategies):
        if not _KEY.match(s.key):
            raise ConfigError(f"{where}: strategies[{i}].key {s.key!r} must match [a-z0-9_]+")
        if not s.config_path().is_file():
            raise ConfigError(
                f"{where}: strategies[{i}].config {s.config!r} is not a file ({s.config_path()}); name a "
                "config file relative to studies/, e.g. configs/ppo_tuned.toml"
            )
    dupes = sorted({k for k in keys if keys.count(k) > 1})
    if dupes:
        raise ConfigError(f"{where}: strategies have duplicate keys {dupes}")
    for name in PROFILES:
        prof = board.profile(name)
        if prof.seeds < 1 or prof.student_episodes < 1 or prof.held_out < 0:
            raise ConfigError(
                f"{where}: profiles.{name} needs seeds >= 1, student_episodes >= 1 and held_out >= 0 "
                f"(got {prof.seeds}, {prof.student_episodes}, {prof.held_out})"
            )
        if (prof.expert_steps is None) == (prof.expert_episodes is None):
            raise ConfigError(
                f"{where}: profiles.{name} needs exactly one of expert_steps or expert_episodes"
            )
        bad = [c for c in prof.certification if c not in CERT_IDS]
        if bad:
            raise ConfigError(
                f"{where}: profiles.{name}.certification {bad} are not certification cycles "
                f"({', '.join(sorted(CERT_IDS))})"
            )
    if not board.targets:
        raise ConfigError(f"{where}: targets needs at least one cycle")
    tol = board.charge_tolerance_soc
    if not (math.isfinite(tol) and 0.0 <= tol < 1.0):
        raise ConfigError(f"{where}: charge_tolerance_soc must be a SOC difference in [0, 1), got {tol}")
    goal = board.goal_gap_pct
    if not (math.isfinite(goal) and goal > 0.0):
        raise ConfigError(f"{where}: goal_gap_pct must be a positive percentage, got {goal}")
    return board


def board_cycles(board: Leaderboard, profile: str) -> list[tuple[str, CycleSet]]:
    """The evaluated cycles of ``profile`` as (study target level, cycle set), in display order."""
    prof = board.profile(profile)
    held = load_held_out(board.held_out_path())
    if prof.held_out > len(held):
        raise ConfigError(
            f"leaderboard: profiles.{profile}.held_out = {prof.held_out} but {board.held_out_path()} "
            f"lists only {len(held)} cycles"
        )
    out: list[tuple[str, CycleSet]] = [(t, "target") for t in board.targets]
    out += [(c, "held_out") for c in held[: prof.held_out]]
    out += [(c, "certification") for c in prof.certification]
    return out


def strategy_definition(board: Leaderboard, strategy: Strategy, profile: str) -> StudyDefinition:
    """The transfer study of one strategy: 20 SDC excluding the targets -> each target and certification
    cycle of ``profile`` (the held-out cycles are evaluated zero-shot, :func:`evaluate_held_out`)."""
    cycles = [level for level, cycle_set in board_cycles(board, profile) if cycle_set != "held_out"]

    def budget(name: str) -> dict[str, Any]:
        prof = board.profile(name)
        out: dict[str, Any] = {
            "seeds": prof.seeds,
            "student_episodes": prof.student_episodes,
            "config": str(strategy.config_path()),
        }
        out.update({k: v for k in ("expert_steps", "expert_episodes") if (v := getattr(prof, k)) is not None})
        return out

    data = {
        "name": f"leaderboard_{strategy.key}",
        "title": f"Leaderboard: {strategy.name}",
        "kind": "transfer",
        "metric": "total_reward",
        "design": {
            "n_source": [board.n_source],
            "include_targets": [False],  # no evaluated cycle is a source
            "init": ["expert"],
            "target": cycles,
        },
        "profiles": {name: budget(name) for name in PROFILES},
    }
    return parse_definition(data, f"leaderboard strategy {strategy.key!r}")


def strategy_spec(
    board: Leaderboard,
    strategy: Strategy,
    profile: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    results_root: Path | None = None,
    trainer: str | None = None,
) -> RunSpec:
    """The runner's spec of one strategy's study (its overrides under the command line's ``--set``).

    ``trainer`` (``--trainer``) sets ``ppo.trainer`` of a strategy that trains PPO, under its overrides
    and ``--set``; a SAC or TD3 strategy keeps SB3, their only trainer, so one board-wide choice serves
    every row (``--set ppo.trainer=vectorised`` on a SAC row is refused by the config, naming both)."""
    defn = strategy_definition(board, strategy, profile)
    name = f"{defn.name}-{profile}"
    spec = RunSpec(
        definition=defn,
        profile=profile,
        storage_url=storage_url,
        overrides=(*strategy.overrides, *overrides),
        results_dir=None if results_root is None else str(results_root / name),
    )
    if trainer is None or spec.config().agent.algo != "ppo":
        return spec
    layered = (*strategy.overrides, f"ppo.trainer={trainer}", *overrides)
    return dataclasses.replace(spec, overrides=layered)


def check_sources(board: Leaderboard, specs: Sequence[RunSpec], profile: str) -> None:
    """No evaluated cycle is a source of any expert, and every strategy has the baselines' vehicle.

    Raises :class:`ConfigError` naming the strategy (its study) and what is wrong.
    """
    evaluated = {level for level, _ in board_cycles(board, profile)}
    first_key: tuple[str, str] | None = None
    for spec in specs:
        cfg = spec.config()
        pool = study_pool(cfg)
        load_held_out(board.held_out_path(), pool)  # the held-out ids are outside this pool
        ids = {resolve_target(pool, c) for c in evaluated}
        for seed in range(spec.budget.seeds):
            split = make_split(pool, board.n_source, False, pool.targets, seed)
            shared = sorted(ids & set(split.source_ids))
            if shared:
                raise ConfigError(
                    f"{spec.name}: evaluated cycles {shared} are sources of the seed-{seed} expert"
                )
        cycle = load_cycle(resolve_target(pool, board.targets[0]), cfg.data.dataset)
        key = cache_key(cycle, cfg.env, GRID, OBJECTIVE)
        if first_key is None:
            first_key = (spec.name, key)
        elif key != first_key[1]:
            raise ConfigError(
                f"{spec.name}: its env config describes another vehicle than {first_key[0]}'s (the fields "
                "DP depends on differ), so one set of baselines cannot rank both; give every strategy "
                "the same preset and physical env fields"
            )


# --- rows and verdicts ----------------------------------------------------------------------------------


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
    key :func:`check_sources` compares) and ``charge_tolerance_soc``."""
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

    def to_json(self) -> dict[str, Any]:
        """Exactly ``{"rows": [...], "verdicts": [...]}`` (the ``--json`` contract)."""
        return {"rows": [r.to_json() for r in self.rows], "verdicts": [v.to_json() for v in self.verdicts]}


def study_experts(study: Any) -> dict[int, str]:
    """Seed -> the MLflow run id of that seed's expert, from the study's complete cells."""
    out: dict[int, str] = {}
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        info = t.user_attrs.get(INFO) or {}
        cell = t.user_attrs.get(CELL) or {}
        if info.get("expert_run_id") and cell.get("seed") is not None:
            out.setdefault(int(cell["seed"]), str(info["expert_run_id"]))
    return dict(sorted(out.items()))


def held_out_levels(board: Leaderboard, profile: str) -> list[str]:
    """The held-out cycles of ``profile`` (evaluated zero-shot, never a study target)."""
    return [level for level, cycle_set in board_cycles(board, profile) if cycle_set == "held_out"]


def _expert_eval(run: Any, cycle: str) -> dict[str, float] | None:
    """``eval/<cycle>/*`` of an expert's MLflow run when it was evaluated on ``cycle``, else None."""
    if run.data.tags.get(evaluated_tag(cycle)) != "true":
        return None
    prefix = f"eval/{cycle}/"
    return {k[len(prefix) :]: float(v) for k, v in run.data.metrics.items() if k.startswith(prefix)}


def _expert_runs(spec: RunSpec, study: Any) -> list[Any]:
    """The MLflow runs of the study's experts, one per seed (fetched once per strategy)."""
    cfg = spec.config()
    client, _ = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    return [client.get_run(run_id) for run_id in study_experts(study).values()]


def evaluate_held_out(spec: RunSpec, levels: Sequence[str]) -> int:
    """Roll each seed's expert of ``spec``'s study out on the held-out cycles it was not evaluated on
    yet (logged on the expert's run, so done once); returns how many rollouts ran."""
    from workbench.agents import evaluate_cycles  # the agents stack: only when something is missing

    cfg = spec.config()
    ran = 0
    for run in _expert_runs(spec, load_study(spec)):
        missing = [c for c in levels if _expert_eval(run, c) is None]
        if missing:
            evaluate_cycles(run.info.run_id, missing, cfg=cfg, log=True)
            ran += len(missing)
    return ran


def _held_out_metrics(experts: Sequence[Any], level: str) -> dict[str, list[float]]:
    """The seeds' experts' zero-shot metrics on held-out cycle ``level`` (those evaluated)."""
    out: dict[str, list[float]] = {m: [] for m in ROW_METRICS}
    for run in experts:
        got = _expert_eval(run, level) or {}
        for m in ROW_METRICS:
            if m in got and math.isfinite(got[m]):
                out[m].append(got[m])
    return out


def collect(board: Leaderboard, profile: str, specs: Sequence[RunSpec]) -> tuple[list[Row], list[str]]:
    """Rows from the strategies' study storages (done trials; the experts' zero-shot evaluations on the
    held-out cycles) and the first stored baseline record."""
    cycles = board_cycles(board, profile)
    rows: list[Row] = []
    notes: list[str] = []
    record: dict[str, Any] | None = None
    for strategy, spec in zip(board.strategies, specs, strict=True):
        experts: list[Any] = []
        try:
            study = load_study(spec)
        except KeyError:  # this strategy's study was never started: its rows are empty (n = 0)
            notes.append(f"{spec.name}: not run yet")
            trials = done = pl.DataFrame()
        else:
            record = record or stored(study)
            trials, _ = trial_rows(study)
            done = trials.filter(pl.col("status") == "done") if not trials.is_empty() else trials
            if any(cycle_set == "held_out" for _, cycle_set in cycles):
                experts = _expert_runs(spec, study)
        for level, cycle_set in cycles:
            if cycle_set == "held_out":
                metrics = _held_out_metrics(experts, level)
                rows.append(learned_row(strategy, level, cycle_set, metrics))
                continue
            frame = done.filter(pl.col("target") == level) if "target" in done.columns else done.clear()
            metrics = {
                m: [float(v) for v in frame[m].to_list() if v is not None] if m in frame.columns else []
                for m in ROW_METRICS
            }
            rows.append(learned_row(strategy, level, cycle_set, metrics))
    if record is None:
        notes.append("no baselines yet: a strategy's study must complete before its baselines are computed")
    for level, cycle_set in cycles:
        runs = ((record or {}).get("targets", {}).get(level) or {}).get("runs", {})
        for key, _, _ in BASELINE_STRATEGIES:
            if key in runs:
                rows.append(baseline_row(key, level, cycle_set, runs[key]["metrics"]))
    return ranked(rows), notes


def checked_specs(
    board: Leaderboard,
    profile: str,
    storage_url: str | None,
    overrides: Sequence[str],
    results_root: Path | None,
    trainer: str | None = None,
) -> list[RunSpec]:
    """Every strategy's study spec, checked by :func:`check_sources` (training and ranking alike)."""
    specs = [
        strategy_spec(board, s, profile, storage_url, overrides, results_root, trainer)
        for s in board.strategies
    ]
    check_sources(board, specs, profile)
    return specs


# --- running ---------------------------------------------------------------------------------------------


def _leaderboard_run(spec: RunSpec, profile: str, storage_key: str) -> tuple[Any, str, str]:
    """The MLflow run of this leaderboard (profile, storage): found by its tags, created the first time."""
    cfg = spec.config()
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    flt = (
        f"tags.`{ROLE}` = 'leaderboard' and tags.`{PROFILE}` = '{profile}' "
        f"and tags.`{STORAGE}` = '{storage_key}'"
    )
    found = client.search_runs(
        [exp_id], filter_string=flt, max_results=1, order_by=["attributes.start_time ASC"]
    )
    if found:
        run_id = str(found[0].info.run_id)
        mlruns.set_status(client, run_id, "RUNNING")
    else:
        tags = {ROLE: "leaderboard", PROFILE: profile, STORAGE: storage_key}
        run_id = str(client.create_run(exp_id, run_name=f"leaderboard-{profile}", tags=tags).info.run_id)
    return client, exp_id, run_id


def run_leaderboard(
    board: Leaderboard,
    profile: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    workers: int = 1,
    progress: bool = True,
    results_root: Path | None = None,
    trainer: str | None = None,
) -> Standings:
    """Train what is missing through the study runner (one study per strategy), then rank (module doc).
    ``trainer``: the PPO strategies' trainer (:func:`strategy_spec`)."""
    t0 = time.perf_counter()
    specs = checked_specs(board, profile, storage_url, overrides, results_root, trainer)
    storage_key = st.storage_id(storage_url)
    client, _, run_id = _leaderboard_run(specs[0], profile, storage_key)
    studies: dict[str, str] = {}
    notes: list[str] = []
    complete = True
    try:
        held_out = held_out_levels(board, profile)
        for strategy, spec in zip(board.strategies, specs, strict=True):
            report = study_runner.run(spec, workers=workers, progress=progress)
            client.set_tag(report.parent_run_id, PARENT_RUN_ID, run_id)
            if report.complete and held_out:  # zero-shot: the experts and the baselines on them
                evaluate_held_out(spec, held_out)
                ensure_baselines(spec, load_study(spec), report.parent_run_id, extra=held_out)
            studies[strategy.key] = report.parent_run_id
            complete = complete and report.complete
            notes += [f"{spec.name}: {e}" for e in report.errors]
            if not report.complete:
                p = report.progress
                notes.append(
                    f"{spec.name}: {p.done}/{p.total} cells done ({p.failed} failed); run again to resume"
                )
            if report.interrupted:  # SIGTERM / Ctrl-C inside the runner: resumable, nothing to rank yet
                raise KeyboardInterrupt(f"{spec.name} interrupted")
    except BaseException:
        mlruns.set_status(client, run_id, "KILLED")
        raise
    rows, more = collect(board, profile, specs)
    standings = Standings(
        board.title,
        profile,
        tuple(rows),
        tuple(verdicts(rows, charge_rule(board, specs), board.goal_gap_pct)),
        run_id,
        studies,
        complete,
        time.perf_counter() - t0,
        tuple(notes + more),
    )
    _log(client, run_id, board, standings)
    if complete:
        mlruns.set_status(client, run_id, "FINISHED")
    else:
        client.set_tag(run_id, TRIAL_STATUS, "incomplete")
        mlruns.set_status(client, run_id, "KILLED")
    return standings


def rank_stored(
    board: Leaderboard,
    profile: str,
    storage_url: str | None = None,
    overrides: Sequence[str] = (),
    results_root: Path | None = None,
    trainer: str | None = None,
) -> Standings:
    """Rank what the stores hold now, read-only: nothing is trained, evaluated or logged (``leaderboard
    --no-train``). A paper board takes hours; this shows the finished strategies while others train, or
    after an interruption. Incomplete studies are named in the notes with their cells done. ``trainer``
    as in :func:`run_leaderboard` (it is part of the PPO studies' keys)."""
    t0 = time.perf_counter()
    specs = checked_specs(board, profile, storage_url, overrides, results_root, trainer)
    complete = True
    notes: list[str] = []
    for spec in specs:
        try:
            study = load_study(spec)
        except KeyError:  # collect names it "not run yet"
            complete = False
            continue
        p = study_runner.progress_of(study, spec)
        if p.done < p.total:
            complete = False
            notes.append(f"{spec.name}: {p.done}/{p.total} cells done ({p.failed} failed)")
    rows, more = collect(board, profile, specs)
    return Standings(
        board.title,
        profile,
        tuple(rows),
        tuple(verdicts(rows, charge_rule(board, specs), board.goal_gap_pct)),
        complete=complete,
        wall_s=time.perf_counter() - t0,
        notes=tuple(notes + more),
    )


def _log(client: Any, run_id: str, board: Leaderboard, standings: Standings) -> None:
    """The leaderboard JSON, one metric per row and metric, and the studies' parent runs, on its run."""
    now = int(time.time() * 1000)
    metrics = [
        Metric(f"leaderboard/{r.key}/{r.cycle}/{m}", r.stats[m].mean, now, 0)
        for r in standings.rows
        for m in ROW_METRICS
        if math.isfinite(r.stats[m].mean)
    ]
    client.log_batch(
        run_id,
        metrics=metrics,
        tags=[RunTag(LEADERBOARD_STUDIES, json.dumps(standings.studies, sort_keys=True))],
    )
    client.log_text(run_id, json.dumps(standings.to_json(), indent=2), "leaderboard.json")
    client.log_text(
        run_id, json.dumps(dataclasses.asdict(board), indent=2, default=str), "leaderboard_definition.json"
    )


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
