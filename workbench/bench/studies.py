"""Benchmark: wall-clock of the paper studies (``make studies``) and where the time goes.

``python -m workbench.bench studies [--profile paper|quick] [--workers 2] [--studies a,b,c]`` runs the
studies one after the other, as ``make studies`` does, on fresh temporary stores (a journal and a SQLite
MLflow store; ``--keep`` leaves them) so that nothing is cached from earlier runs, except that the
studies share experts and students with each other as they do in the project. It prints, per study and
in total: wall-clock; the summed worker time in expert training, waiting for an expert another worker
trains, student training, waiting for (or reusing) a student another study shares, and evaluation; the
per-trial bookkeeping (MLflow and Optuna calls); and the remaining overhead (process start-up, idle
workers at the end of a study). Per condition: total reward, gap to DP and the experts' zero-shot gap
to DP (mean [95 % CI]). The experts' learning curves are summarised (mean episode reward per fifth of
training) to show whether the budget plateaus, and each expert is evaluated (deterministically) on its
own source cycles against the DP optimum of each, to show how close the experts get.
``--report DIR`` prints the curves and the own-cycle table of the stores a ``--keep`` run left in DIR,
without running anything.

``--stores DIR`` runs on lasting stores in DIR instead (kept; one folder per leg with ``--trainers``), so an
interrupted benchmark resumes where it stopped: the studies resume as ``make studies`` does,
and each invocation appends each study's wall-clock (also of a run stopped by SIGTERM or Ctrl-C) to
``walls.jsonl`` in the leg's folder. The printed wall-clock of a study is the sum over the invocations,
with their count, so a leg measured over several invocations is reported as such.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

from workbench.tags import REGISTRY_RUN_ID

PAPER_STUDIES = ("source_count", "target_inclusion", "transfer_vs_scratch")
PARTS = ("expert_s", "expert_wait_s", "student_s", "student_wait_s", "eval_s")


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m workbench.bench studies", description=__doc__)
    ap.add_argument("--profile", choices=("quick", "paper"), default="paper")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--studies", default=",".join(PAPER_STUDIES), help="comma-separated study names")
    ap.add_argument("--seeds", type=int, default=None, help="override the profile's seeds (a cheaper sample)")
    ap.add_argument(
        "--trainers",
        default=None,
        help="legs one after the other, e.g. sb3:5,vectorised:10 (trainer[:seeds]); default: the config's",
    )
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    ap.add_argument("--keep", action="store_true", help="keep the temporary stores and print where")
    ap.add_argument("--report", type=Path, default=None, help="only report on the stores kept in DIR")
    ap.add_argument(
        "--stores", type=Path, default=None, help="lasting, resumable stores in DIR (wall-clock summed)"
    )
    return ap.parse_args(argv)


def _times(spec: Any) -> dict[str, float]:
    """Worker seconds per part, summed over the study's trials plus its group phases (the vectorised
    trainer's grouped experts and students, :func:`workbench.studies.groups.group_times`), which also
    count as busy time in ``trial_s``."""
    from workbench.studies import runner
    from workbench.studies import storage as st
    from workbench.studies.groups import group_times

    totals = dict.fromkeys((*PARTS, "trial_s"), 0.0)
    totals["trials"] = 0.0
    for row in runner.trials_table(runner.load_study(spec)):
        if row["status"] not in ("done", "failed", "pruned"):
            continue
        totals["trials"] += 1
        for key in totals:
            if key != "trials":
                totals[key] += float(row["timings"].get(key, 0.0))
    for key, seconds in group_times(st.open_storage(spec.storage_url), spec.name).items():
        totals[key] += seconds
        totals["trial_s"] += seconds
    return totals


def _expert_runs(spec: Any) -> list[str]:
    """The MLflow run ids of the experts in the spec's storage, in the order they were claimed."""
    from workbench.studies import experts as ex
    from workbench.studies import storage as st

    reg = ex.registry(st.open_storage(spec.storage_url))
    return [
        str(t.user_attrs[REGISTRY_RUN_ID])
        for t in reg.get_trials(deepcopy=False)
        if REGISTRY_RUN_ID in t.user_attrs
    ]


def _curves(spec: Any) -> list[str]:
    """One line per expert: mean episode reward in each fifth of its training."""
    import mlflow

    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    lines = []
    for run_id in _expert_runs(spec):
        hist = sorted(client.get_metric_history(run_id, "episode/total_reward"), key=lambda m: m.step)
        values = [m.value for m in hist]
        if len(values) < 5:  # too short for fifths: every episode, so that no expert goes unreported
            listed = " ".join(f"{v:9.2f}" for v in values)
            lines.append(f"  expert {run_id[:8]} ({len(values)} episodes, fewer than 5): {listed}")
            continue
        fifths = [values[i * len(values) // 5 : (i + 1) * len(values) // 5] for i in range(5)]
        means = " ".join(f"{sum(f) / len(f):9.2f}" for f in fifths)
        lines.append(f"  expert {run_id[:8]} ({len(values)} episodes): {means}")
    return lines


def _own_cycles(spec: Any) -> list[str]:
    """One line per expert: its total reward over DP's on each of its own source cycles (mean, median,
    worst) and the mean SOC-corrected fuel gap, plus one line over all experts."""
    import statistics

    from workbench.agents import evaluate_cycles, load_spec

    cfg = spec.config()
    lines: list[str] = []
    all_ratios: list[float] = []
    all_gaps: list[float] = []
    for run_id in _expert_runs(spec):
        evals = evaluate_cycles(run_id, load_spec(run_id, cfg)["cycle_ids"], cfg=cfg, log=False)
        ratios = [ev.metrics["total_reward"] / ev.metrics["dp_total_reward"] for ev in evals]
        gaps = [ev.metrics["gap_to_dp_pct"] for ev in evals]
        all_ratios += ratios
        all_gaps += gaps
        lines.append(
            f"  expert {run_id[:8]} ({len(ratios)} cycles): reward / DP mean {statistics.fmean(ratios):.3f}, "
            f"median {statistics.median(ratios):.3f}, worst {max(ratios):.3f}; "
            f"SOC-corrected fuel gap {statistics.fmean(gaps):.2f} %"
        )
    if all_ratios:
        share = sum(r <= 1.25 for r in all_ratios) / len(all_ratios) * 100
        lines.append(
            f"  all {len(all_ratios)} expert-cycle pairs: "
            f"reward / DP mean {statistics.fmean(all_ratios):.3f}, "
            f"median {statistics.median(all_ratios):.3f}, {share:.0f} % within 1.25x; "
            f"SOC-corrected fuel gap mean {statistics.fmean(all_gaps):.2f} %"
        )
    return lines


OLD_CHARGE_VALUE_G_PER_SOC = 8.1 * 3600.0 * 150.0 / (42_600.0 * 0.30)  # the fixed price, 342.25 g


def old_gap_pct(fuel_g: float, initial_soc: float, final_soc: float, dp: dict[str, float]) -> float:
    """The fixed-price gap, scored without the yardstick: fuel SOC-corrected at a fixed 342 g per
    unit SOC (fuel-to-battery efficiency 0.30, the paper's 8.1 Ah / 150 V battery), above the eq. (7) DP's
    fuel corrected the same way. Kept to re-score stores against numbers recorded with this gap."""

    def corrected(fuel: float, soc_0: float, soc_n: float) -> float:
        return fuel + OLD_CHARGE_VALUE_G_PER_SOC * (soc_0 - soc_n)

    ref = corrected(dp["fuel_g"], dp["initial_soc"], dp["final_soc"])
    return (corrected(fuel_g, initial_soc, final_soc) / ref - 1.0) * 100.0


def _rescore_lines(spec: Any) -> list[str]:
    """Per study condition and target, and per baseline: the old gap beside the yardstick's (mean [CI])."""
    import mlflow

    from workbench.baselines.dp import dp_reference
    from workbench.data import load_cycle
    from workbench.stats import mean_ci95
    from workbench.studies import runner
    from workbench.studies.baselines import GRID, stored
    from workbench.studies.results import trial_rows

    cfg = spec.config()
    study = runner.load_study(spec)
    record = stored(study) or {"targets": {}}
    client = mlflow.MlflowClient(cfg.tracking.mlflow_uri)
    trials, _failed = trial_rows(study)
    lines: list[str] = []

    def ci(values: list[float]) -> str:
        m = mean_ci95(values)
        return f"{m.mean:6.2f} [{m.low:6.2f}, {m.high:6.2f}]" if m.n > 1 else f"{m.mean:6.2f}"

    for target, entry in record["targets"].items():
        cycle = load_cycle(entry["cycle_id"], cfg.data.dataset)
        dp = dp_reference(cycle, cfg, "reward", GRID)
        done = trials.filter(trials["status"] == "done") if trials.height else trials
        if done.height and "target" in done.columns:
            factors = [f for f in spec.definition.factors() if f != "target" and f in done.columns]
            for key, group in done.filter(done["target"] == target).group_by(factors, maintain_order=True):
                levels = " ".join(f"{f}={v}" for f, v in zip(factors, key, strict=True))
                rows = group.to_dicts()
                old = [old_gap_pct(r["fuel_g"], r["initial_soc"], r["final_soc"], dp) for r in rows]
                new = [float(r["gap_to_dp_pct"]) for r in rows]
                lines.append(f"  {target} {levels} (n={len(rows)}): old {ci(old)} -> new {ci(new)}")
        for name, run in entry["runs"].items():
            m = client.get_run(run["run_id"]).data.metrics
            old_b = old_gap_pct(m["fuel_g"], m["initial_soc"], m["final_soc"], dp)
            lines.append(f"  {target} baseline {name}: old {old_b:6.2f} -> new {m['gap_to_dp_pct']:6.2f}")
    return lines


def _print_expert_report(spec: Any) -> None:
    """The learning curves and the own-cycle gaps to DP of every expert in the spec's storage."""
    curves = _curves(spec)
    if curves:
        print("\nexpert learning curves: mean episode reward per fifth of training")
        print("\n".join(curves))
    own = _own_cycles(spec)
    if own:
        print("\nexperts on their own source cycles (deterministic policy) vs the DP optimum of eq. (7)")
        print("\n".join(own))


def _spec(name: str, args: argparse.Namespace, root: Path, overrides: tuple[str, ...]) -> Any:
    from workbench.studies import RunSpec, load_definition

    defn = load_definition(name)
    if args.seeds is not None:
        prof = dataclasses.replace(defn.profile(args.profile), seeds=args.seeds)
        defn = dataclasses.replace(defn, profiles=dataclasses.replace(defn.profiles, **{args.profile: prof}))
    return RunSpec(
        definition=defn,
        profile=args.profile,
        storage_url=str(root / "studies.journal"),
        overrides=overrides,
        results_dir=str(root / "results" / name),
    )


GAP_COLUMNS = {
    "total_reward": "reward",
    "gap_to_dp_pct": "gap to DP %",
    "expert_total_reward": "expert reward",
    "expert_gap_to_dp_pct": "expert gap to DP %",
    "final_soc": "final SOC",
}


def _print_conditions(summary: Any) -> None:
    """One line per condition: the student's and the expert's (zero-shot) reward and gap to DP."""
    from workbench.studies.results import table_rows

    for row in table_rows(summary, GAP_COLUMNS):
        levels = " ".join(f"{k}={v}" for k, v in row.items() if k not in (*GAP_COLUMNS.values(), "n"))
        values = "; ".join(f"{label} {row[label]}" for label in GAP_COLUMNS.values() if label in row)
        print(f"  {levels} (n={row['n']}): {values}")


def _print_baselines(summary: Any) -> None:
    """One line per target and baseline, in the learned cells' metrics (the yardstick's gap first)."""
    from workbench.studies.results import baseline_table_rows

    for row in baseline_table_rows(summary):
        values = "; ".join(f"{k} {v}" for k, v in row.items() if k not in ("target", "baseline"))
        print(f"  baseline {row['baseline']} on {row['target']}: {values}")


def _fmt(seconds: float) -> str:
    return f"{seconds:8.1f} s" if math.isfinite(seconds) else "       -"


def _legs(spec: str | None) -> list[tuple[str | None, int | None]]:
    """``--trainers sb3:5,vectorised:10`` as ``[("sb3", 5), ("vectorised", 10)]``; None: one leg as
    configured (the config's trainer, ``--seeds`` or the profile's seeds)."""
    if not spec:
        return [(None, None)]
    legs: list[tuple[str | None, int | None]] = []
    for item in spec.split(","):
        name, _, seeds = item.strip().partition(":")
        if name not in ("sb3", "vectorised") or (seeds and not seeds.isdigit()):
            raise SystemExit(f"--trainers: {item!r} is not sb3|vectorised[:SEEDS]")
        legs.append((name, int(seeds) if seeds else None))
    return legs


WALLS_FILE = "walls.jsonl"


def _append_wall(root: Path, study: str, wall_s: float) -> None:
    """One invocation's wall-clock of ``study`` on the lasting stores in ``root`` (``--stores``)."""
    record = {"study": study, "wall_s": round(wall_s, 3), "at": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    with (root / WALLS_FILE).open("a") as fh:
        fh.write(json.dumps(record) + "\n")


def _walls(root: Path, study: str) -> list[float]:
    """The recorded wall-clock of every invocation of ``study`` on the stores in ``root``."""
    path = root / WALLS_FILE
    if not path.is_file():
        return []
    out: list[float] = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        try:
            record = json.loads(line)
            if record["study"] == study:
                out.append(float(record["wall_s"]))
        except (ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"{path}: line {n} is not a wall-clock record ({exc}): {line!r}") from None
    return out


def _run_leg(
    args: argparse.Namespace, names: list[str], root: Path, overrides: tuple[str, ...]
) -> tuple[float, list[Any]]:
    """Run the studies one after the other on the stores in ``root``; print them; total wall-clock."""
    from workbench.studies import run

    seeds = "" if args.seeds is None else f", seeds overridden to {args.seeds}"
    trainer = _spec(names[0], args, root, overrides).config().ppo.trainer if names else "-"
    print(
        f"studies benchmark: profile {args.profile}{seeds}, trainer {trainer}, {args.workers} workers, "
        f"stores in {root}"
    )
    grand = dict.fromkeys((*PARTS, "trial_s", "wall", "baselines_s"), 0.0)
    specs = []
    for name in names:
        spec = _spec(name, args, root, overrides)
        specs.append(spec)
        t0 = time.perf_counter()
        try:
            report = run(spec, workers=args.workers, progress=False)
        finally:
            if args.stores is not None:
                _append_wall(root, name, time.perf_counter() - t0)
        wall = time.perf_counter() - t0
        invocations = ""
        if args.stores is not None:
            walls = _walls(root, name)
            wall, invocations = sum(walls), f" (summed over {len(walls)} invocations)"
        t = _times(spec)
        busy = sum(t[p] for p in PARTS)
        bookkeeping = t["trial_s"] - busy
        overhead = args.workers * wall - t["trial_s"]
        print(
            f"\n{name}: {int(t['trials'])} trials, complete={report.complete}, wall-clock {wall:.1f} s"
            + invocations
        )
        for part in PARTS:
            print(f"  {part:<14}{_fmt(t[part])}  (summed over workers)")
        print(f"  {'bookkeeping':<14}{_fmt(bookkeeping)}  (MLflow/Optuna calls inside trials)")
        print(f"  {'overhead':<14}{_fmt(overhead)}  (workers x wall - trial time: start-up, idle tail)")
        share = report.baselines_s / wall * 100 if wall > 0 else math.nan
        print(
            f"  {'baselines':<14}{_fmt(report.baselines_s)}  ({share:.1f} % of wall: DP, ECMS, A-ECMS, rule)"
        )
        grand["baselines_s"] += report.baselines_s
        for key in (*PARTS, "trial_s"):
            grand[key] += t[key]
        grand["wall"] += wall
        if report.summary is not None:
            _print_conditions(report.summary)
            _print_baselines(report.summary)
            for v in report.summary.verdicts:
                print(f"  - {v.text}")
    print(f"\ntotal wall-clock {grand['wall']:.1f} s ({grand['wall'] / 60:.1f} min) for {', '.join(names)}")
    busy_total = sum(grand[p] for p in PARTS)
    for part in PARTS:
        share = grand[part] / (args.workers * grand["wall"]) * 100 if grand["wall"] else math.nan
        print(f"  {part:<14}{_fmt(grand[part])}  {share:5.1f} % of worker time")
    base_share = grand["baselines_s"] / grand["wall"] * 100 if grand["wall"] else math.nan
    print(f"  {'baselines':<14}{_fmt(grand['baselines_s'])}  {base_share:5.1f} % of wall-clock")
    other = args.workers * grand["wall"] - busy_total
    print(f"  {'other':<14}{_fmt(other)}  (bookkeeping + start-up + idle)")
    return grand["wall"], specs


def main(argv: list[str] | None = None) -> None:
    """Run the benchmark and print the numbers."""

    args = _parse(list(argv or []))
    if args.stores is not None and args.report is not None:
        raise SystemExit("--stores and --report: give one (--report DIR only reads the stores in DIR)")
    if args.stores is not None:
        args.stores.mkdir(parents=True, exist_ok=True)
    root = args.report or args.stores or Path(tempfile.mkdtemp(prefix="wb-bench-studies-"))
    overrides = (
        f"tracking.mlflow_uri=sqlite:///{root / 'mlflow.db'}",
        "tracking.experiment=bench-studies",
        *args.overrides,
    )
    names = [n.strip() for n in args.studies.split(",") if n.strip()]
    if args.report is not None:
        if not (root / "studies.journal").is_file():
            raise SystemExit(f"--report {root}: no studies.journal there (a --keep run's store folder)")
        print(f"studies benchmark report on the stores in {root}")
        print("\ngap_to_dp_pct, old (342 g/SOC, vs the eq. (7) DP) -> new (the yardstick), % mean [95 % CI]")
        for name in names:
            print(f"{name}:")
            print("\n".join(_rescore_lines(_spec(name, args, root, overrides))))
        _print_expert_report(_spec(names[0], args, root, overrides))
        return
    legs = _legs(args.trainers)
    walls: list[tuple[str, int | None, float]] = []
    for trainer_name, leg_seeds in legs:
        leg_args = args if leg_seeds is None else argparse.Namespace(**{**vars(args), "seeds": leg_seeds})
        leg_root = root if len(legs) == 1 else root / f"{trainer_name or 'config'}-{leg_seeds or 'profile'}"
        leg_root.mkdir(parents=True, exist_ok=True)
        leg_overrides = (
            f"tracking.mlflow_uri=sqlite:///{leg_root / 'mlflow.db'}",
            *overrides[1:],
            *((f"ppo.trainer={trainer_name}",) if trainer_name else ()),
        )
        wall, specs = _run_leg(leg_args, names, leg_root, leg_overrides)
        used = str(specs[0].config().ppo.trainer) if specs else str(trainer_name)
        walls.append((used, leg_args.seeds, wall))
        if specs:
            _print_expert_report(specs[0])
    if len(walls) > 1:
        print("\nwall-clock per trainer, same machine, one after the other:")
        first = walls[0][2]
        for trainer_name, leg_seeds, wall in walls:
            seeds_text = "the profile's seeds" if leg_seeds is None else f"{leg_seeds} seeds"
            print(f"  {trainer_name} ({seeds_text}): {wall / 60:.1f} min, {wall / first:.2f}x the first")
    if args.keep or args.stores is not None:
        print(f"\nstores kept in {root}")
    else:
        shutil.rmtree(root, ignore_errors=True)
