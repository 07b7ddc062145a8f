"""The budget screen: a board strategy at another training budget, on validation cycles.

Why: a row's budget (expert steps, student episodes) decides most of the board's time, and a smaller
one is a departure that needs evidence the board's cycles must not give. Each budget runs as the row
does, a transfer study of the runner with the strategy's config, overrides and trainer and the board's
expert splits (n_source 20, targets excluded, split seed = network seed), whose transfer cells are
validation cycles (``data/validation.json``, every ``--every``-th in its order, slowest stratum first)
instead of the targets and certification cycles. In a board's storage and MLflow store the board
budget's experts are found in the expert registry, so only their students train.

Per cell it reports the student's ``gap_to_dp_pct`` and ``final_soc`` after fine-tuning and the
expert's zero-shot ``expert_gap_to_dp_pct``; with ``--against OTHER.json`` the paired per-seed
differences of the validation means (this minus the other) with a two-sided paired t-test.

    python -m workbench.studies.screens.budget --strategy td3_tuned_power_map --expert-steps 300000 \\
        --student-episodes 30 --trainer vectorised --storage /tmp/s/studies.journal \\
        --set tracking.mlflow_uri=sqlite:////tmp/s/mlflow.db --out td3-300k.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from scipy import stats as sps

from workbench.stats import mean_ci95
from workbench.studies.board_spec import Leaderboard, RowBudget, Strategy

METRICS = ("gap_to_dp_pct", "final_soc", "expert_gap_to_dp_pct")


def validation_cells(every: int) -> list[str]:
    """Every ``every``-th validation cycle (by the manifest's order), checked disjoint from the pool,
    the targets and the held-out set."""
    from workbench.config import load_config
    from workbench.data.validation import load_validation
    from workbench.studies.definition import study_pool

    if every < 1:
        raise SystemExit(f"budget screen: --every must be >= 1, got {every}")
    return list(load_validation(pool=study_pool(load_config(None, [])))[::every])


def screened(strategy: Strategy, budget: RowBudget, profile: str) -> Strategy:
    """``strategy`` with ``budget`` as its own budget in ``profile`` (fields left None keep the row's)."""
    own = strategy.row_budget(profile)
    merged = RowBudget(
        expert_steps=budget.expert_steps if budget.expert_steps is not None else own.expert_steps,
        expert_episodes=own.expert_episodes if budget.expert_steps is None else None,
        student_episodes=budget.student_episodes or own.student_episodes,
    )
    return dataclasses.replace(strategy, budget=dataclasses.replace(strategy.budget, **{profile: merged}))


def screen_name(strategy: Strategy, budget: dict[str, int], every: int, profile: str) -> str:
    """The validation study's name: the strategy, the budget and the cells (never a board study's)."""
    expert = budget.get("expert_steps", budget.get("expert_episodes"))
    unit = "steps" if "expert_steps" in budget else "episodes"
    cells = f"{budget['student_episodes']}ep_val{every}"
    return f"screen_budget_{strategy.key}_{expert}{unit}_{cells}-{profile}"


def run_screen(
    board: Leaderboard,
    strategy: Strategy,
    every: int,
    storage_url: str | None,
    overrides: Sequence[str],
    trainer: str | None,
    workers: int,
    profile: str = "paper",
) -> dict[str, Any]:
    """Run (or resume) the strategy's validation study at its (screened) budget of ``profile``; its
    cells' numbers per seed."""
    from workbench.studies.board_spec import row_budget, strategy_definition, strategy_spec
    from workbench.studies.records import load_study
    from workbench.studies.results import trial_rows
    from workbench.studies.runner import run

    cells = validation_cells(every)
    budget = row_budget(board, strategy, profile)
    name = screen_name(strategy, budget, every, profile)
    base = strategy_spec(board, strategy, profile, storage_url, overrides, trainer=trainer)
    spec = dataclasses.replace(
        base,
        definition=strategy_definition(board, strategy, profile, cycles=cells, name=name),
        study_name=name,
    )
    t0 = time.perf_counter()
    report = run(spec, workers=workers, progress=False, summarize=False)
    wall_s = time.perf_counter() - t0
    rows, failed = trial_rows(load_study(spec))
    if failed or report.errors:
        raise SystemExit(f"budget screen: {name}: failed trials {failed or report.errors}")
    if not report.complete:
        raise SystemExit(
            f"budget screen: {name}: {report.progress.done} of {report.progress.total} cells done; "
            "run the same command again to finish it"
        )
    seeds: dict[int, dict[str, dict[str, float]]] = {}
    for r in rows.iter_rows(named=True):
        if r["status"] == "done":
            seeds.setdefault(int(r["seed"]), {})[str(r["target"])] = {m: float(r[m]) for m in METRICS}
    return {
        "strategy": strategy.key,
        "study": name,
        "budget": budget,
        "overrides": [*strategy.overrides, *overrides],
        "trainer": trainer,
        "profile": profile,
        "evaluated_on": "validation cycles: for choosing options",
        "cycles": cells,
        "wall_s": wall_s,
        "seeds": {str(s): per for s, per in sorted(seeds.items())},
    }


def _check_complete(payload: dict[str, Any]) -> None:
    """Every seed has every cycle: a mean over what exists would mix seeds and cycles unnoticed."""
    for seed, per in payload["seeds"].items():
        missing = [c for c in payload["cycles"] if c not in per]
        if missing:
            raise ValueError(
                f"{payload['study']}: seed {seed} has no result on validation cycle(s) {', '.join(missing)}"
            )


def means(payload: dict[str, Any]) -> dict[str, dict[str, float]]:
    """Per cycle and over the cycles (``validation_mean``): the mean over seeds of each metric.
    Raises ``ValueError`` naming the seed and cycle when a seed lacks a cycle."""
    _check_complete(payload)
    seeds = list(payload["seeds"].values())
    out = {c: {m: statistics.fmean(s[c][m] for s in seeds) for m in METRICS} for c in payload["cycles"]}
    out["validation_mean"] = {m: statistics.fmean(v[m] for v in out.values()) for m in METRICS}
    return out


def paired(mine: dict[str, Any], other: dict[str, Any]) -> list[str]:
    """Paired per-seed differences (this minus other) of each metric's validation mean; both must be
    complete (``ValueError`` otherwise, as :func:`means`)."""
    _check_complete(mine)
    _check_complete(other)
    cycles = [c for c in mine["cycles"] if c in other["cycles"]]
    shared = sorted(set(mine["seeds"]) & set(other["seeds"]), key=int)
    lines = []
    for m in METRICS:
        d = [
            statistics.fmean(mine["seeds"][s][c][m] - other["seeds"][s][c][m] for c in cycles) for s in shared
        ]
        if not d:
            continue
        ci = mean_ci95(d)
        p = float(sps.ttest_1samp(d, 0.0).pvalue) if ci.n > 1 else math.nan
        lines.append(
            f"{m}: paired difference {ci.mean:+.3f} [{ci.low:+.3f}, {ci.high:+.3f}] over {ci.n} "
            f"seeds and {len(cycles)} validation cycles, p = {p:.2g}"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m workbench.studies.screens.budget", description=__doc__)
    parser.add_argument("--strategy", required=True, help="a strategy key of studies/leaderboard.toml")
    parser.add_argument("--expert-steps", type=int, default=None, help="default: the row's paper budget")
    parser.add_argument("--student-episodes", type=int, default=None, help="default: the row's paper budget")
    parser.add_argument(
        "--every", type=int, default=3, help="every N-th validation cycle (default 3: 4 of 12)"
    )
    parser.add_argument("--storage", default=None, help="study storage URL (default: the journal file)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE")
    parser.add_argument("--trainer", default=None, choices=("sb3", "vectorised"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--profile", default="paper", choices=("quick", "paper"), help="whose budget to start from"
    )
    parser.add_argument("--out", type=Path, required=True, help="JSON file of every cell's numbers")
    parser.add_argument("--against", type=Path, default=None, help="another budget's JSON to pair with")
    args = parser.parse_args(argv)
    from workbench.config import ConfigError
    from workbench.studies.board_spec import load_leaderboard

    board = load_leaderboard()
    try:
        (strategy,) = board.only([args.strategy]).strategies
        budget = RowBudget(expert_steps=args.expert_steps, student_episodes=args.student_episodes)
        if any(v is not None and v < 1 for v in (args.expert_steps, args.student_episodes)):
            raise ConfigError(f"budget screen: budgets must be >= 1, got {budget}")
        payload = run_screen(
            board,
            screened(strategy, budget, args.profile),
            args.every,
            args.storage,
            args.overrides,
            args.trainer,
            args.workers,
            args.profile,
        )
    except ConfigError as exc:
        raise SystemExit(str(exc)) from exc
    try:
        payload["summary"] = means(payload)
        lines = [] if args.against is None else paired(payload, json.loads(args.against.read_text()))
    except ValueError as exc:
        raise SystemExit(f"budget screen: {exc}") from exc
    args.out.write_text(json.dumps(payload, indent=2))
    print(f"{payload['study']}: {payload['evaluated_on']}; budget {payload['budget']}")
    for c, m in payload["summary"].items():
        print(
            f"{c:>16}: student gap {m['gap_to_dp_pct']:.3f} %  final SOC {m['final_soc']:.3f}"
            f"  expert zero-shot gap {m['expert_gap_to_dp_pct']:.3f} %"
        )
    print(f"wall {payload['wall_s']:.0f} s; written {args.out}")
    for line in lines:
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
