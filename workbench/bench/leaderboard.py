"""Benchmark: the leaderboard's wall-clock per row and where the time goes.

``python -m workbench.bench leaderboard [--profile quick|paper] [--workers 2] [--dir DIR] [--report]``
runs the board (:func:`workbench.studies.leaderboard.run_leaderboard`) on the stores in DIR (a journal
``studies.journal`` and a SQLite MLflow store ``mlflow.db``; default: fresh temporary ones, removed
afterwards unless ``--keep``), then prints, per row (learned strategy) and in total, from the stores:

* ``wall_s``: from its first piece of work to its last in the worker pool, plus its finishing phase
  in the leaderboard process (summary, baselines, the held-out rollouts the workers missed);
* worker seconds in ``experts``, ``students``, ``evaluation`` (the zero-shot, final and held-out
  rollouts), ``waits`` (a worker waiting for an expert or a student another worker holds) and
  ``other`` (the trials' MLflow and Optuna bookkeeping);
* ``baselines``: seconds of the baselines in the leaderboard process (cached per cycle and vehicle);
* total: the board's wall-clock, the pool's, ``idle`` (the pool's worker seconds not spent in any
  piece of work: process start-up, imports, polling while every open cell waits) and the serial phases.

``--report`` reads a board's stores in DIR (the phases of its last invocation, logged on its
leaderboard run as ``leaderboard_timings.json``) without running anything. Of a board that is still
running or was interrupted it prints each row's work so far and says that the totals are missing.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from collections.abc import Sequence
from datetime import datetime
from pathlib import Path
from typing import Any

PARTS = ("experts", "students", "evaluation", "waits", "other", "baselines")


def _parse(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m workbench.bench leaderboard", description=__doc__)
    ap.add_argument("--profile", choices=("quick", "paper"), default="quick")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--file", type=Path, default=None, help="the board's TOML (default studies/leaderboard.toml)"
    )
    ap.add_argument("--dir", type=Path, default=None, help="stores folder (default: fresh temporary)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary stores and print where")
    ap.add_argument("--report", action="store_true", help="only report on the stores in --dir")
    ap.add_argument(
        "--trainer",
        default=None,
        help="ppo.trainer of the PPO, TD3 and SAC strategies (default: the profile's)",
    )
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    return ap.parse_args(argv)


def _span(start: datetime | None, end: datetime | None) -> tuple[float, float] | None:
    if start is None or end is None:
        return None
    return start.timestamp(), end.timestamp()


def row_times(spec: Any, storage: Any, finish: dict[str, float]) -> dict[str, float]:
    """Worker seconds of one strategy's study by part, and its wall-clock (module doc)."""
    from workbench.studies import experts as ex
    from workbench.studies import students as sr
    from workbench.studies.board_schedule import eval_registry
    from workbench.studies.groups import group_times
    from workbench.studies.records import load_study
    from workbench.tags import EVAL_SECONDS, GROUP_TIMING, TIMINGS

    out = dict.fromkeys(PARTS, 0.0)
    spans: list[tuple[float, float]] = []
    for t in load_study(spec, storage).get_trials(deepcopy=False):
        tm = t.user_attrs.get(TIMINGS) or {}
        inner = 0.0
        for part, keys in (
            ("experts", ("expert_s",)),
            ("students", ("student_s",)),
            ("evaluation", ("eval_s",)),
            ("waits", ("expert_wait_s", "student_wait_s")),
        ):
            got = sum(float(tm.get(k) or 0.0) for k in keys)
            out[part] += got
            inner += got
        out["other"] += max(0.0, float(tm.get("trial_s") or 0.0) - inner)
        if (s := _span(t.datetime_start, t.datetime_complete)) is not None:
            spans.append(s)
    grouped = group_times(storage, spec.name)
    out["experts"] += grouped["expert_s"]
    out["students"] += grouped["student_s"]
    out["evaluation"] += grouped["eval_s"]
    for reg in (ex.registry(storage), sr.registry(storage)):
        for t in reg.get_trials(deepcopy=False):
            timing = t.user_attrs.get(GROUP_TIMING)
            mine = isinstance(timing, dict) and timing.get("study") == spec.name
            if mine and (s := _span(t.datetime_start, t.datetime_complete)) is not None:
                spans.append(s)
    for t in eval_registry(storage).get_trials(deepcopy=False):
        if t.user_attrs.get("study") == spec.name and EVAL_SECONDS in t.user_attrs:
            out["evaluation"] += float(t.user_attrs[EVAL_SECONDS])
            if (s := _span(t.datetime_start, t.datetime_complete)) is not None:
                spans.append(s)
    out["baselines"] = float(finish.get("baselines_s", 0.0))
    pool = max(e for _, e in spans) - min(b for b, _ in spans) if spans else 0.0
    out["wall_s"] = pool + float(finish.get("finish_s", 0.0)) + float(finish.get("held_out_s", 0.0))
    return out


def _timings(spec: Any, profile: str) -> dict[str, Any] | None:
    """The leaderboard run's ``leaderboard_timings.json`` (its last invocation's phases); None when no
    invocation finished (the run is still going, or was interrupted)."""
    from workbench.studies import mlruns
    from workbench.studies import storage as st
    from workbench.studies.leaderboard import TIMINGS_FILE
    from workbench.tags import PROFILE, ROLE, STORAGE

    cfg = spec.config()
    client, exp_id = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    flt = (
        f"tags.`{ROLE}` = 'leaderboard' and tags.`{PROFILE}` = '{profile}' "
        f"and tags.`{STORAGE}` = '{st.storage_id(spec.storage_url)}'"
    )
    found = client.search_runs([exp_id], filter_string=flt, max_results=1)
    if not found:
        raise SystemExit(f"no leaderboard run of profile {profile} in these stores: run the board first")
    run_id = found[0].info.run_id
    if TIMINGS_FILE not in {a.path for a in client.list_artifacts(run_id)}:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        path = client.download_artifacts(run_id, TIMINGS_FILE, tmp)
        data: dict[str, Any] = json.loads(Path(path).read_text())
    return data


def report(board: Any, profile: str, specs: Sequence[Any]) -> str:
    """The table of :func:`row_times` per strategy and the totals (module doc)."""
    from workbench.studies import storage as st

    storage = st.open_storage(specs[0].storage_url)
    timings = _timings(specs[0], profile)
    per = (timings or {}).get("studies", {})
    rows = [
        (s.key, row_times(spec, storage, per.get(s.key, {})))
        for s, spec in zip(board.strategies, specs, strict=True)
    ]
    head = f"{'row':<40} {'wall_s':>8} " + " ".join(f"{p:>10}" for p in PARTS)
    lines = [head, "-" * len(head)]
    for key, r in rows:
        lines.append(f"{key:<40} {r['wall_s']:>8.1f} " + " ".join(f"{r[p]:>10.1f}" for p in PARTS))
    sums = {p: sum(r[p] for _, r in rows) for p in PARTS}
    lines.append(f"{'sum over rows':<40} {'':>8} " + " ".join(f"{sums[p]:>10.1f}" for p in PARTS))
    if timings is None:
        lines += [
            "",
            "no invocation of this board finished in these stores (it is running or was interrupted): "
            "each row's work so far, its wall_s the span of its pieces of work in the pool; no totals",
        ]
        return "\n".join(lines)
    workers, pool_s, wall_s = int(timings["workers"]), float(timings["pool_s"]), float(timings["wall_s"])
    busy = sum(sums[p] for p in PARTS if p != "baselines")
    idle = max(0.0, workers * pool_s - busy)
    finish = sum(float(v.get("finish_s", 0.0)) + float(v.get("held_out_s", 0.0)) for v in per.values())
    lines += [
        "",
        f"board wall-clock {wall_s:.1f} s with {workers} workers: worker pool {pool_s:.1f} s "
        f"({workers * pool_s:.1f} worker seconds, {busy:.1f} in work, idle {idle:.1f}); "
        f"finishing the studies in the leaderboard process {finish:.1f} s "
        f"(baselines {sums['baselines']:.1f} s); "
        f"set-up and ranking {max(0.0, wall_s - pool_s - finish):.1f} s",
    ]
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    args = _parse(argv)
    if args.report and args.dir is None:
        raise SystemExit("--report needs --dir: the stores of a finished board")
    root = args.dir or Path(tempfile.mkdtemp(prefix="workbench-bench-leaderboard-"))
    root.mkdir(parents=True, exist_ok=True)
    overrides = (f"tracking.mlflow_uri=sqlite:///{root / 'mlflow.db'}", *args.overrides)
    storage = str(root / "studies.journal")
    try:
        from workbench.studies.board_spec import checked_specs, load_leaderboard

        board = load_leaderboard(args.file).for_profile(args.profile)
        specs = checked_specs(board, args.profile, storage, overrides, root / "results", args.trainer)
        if not args.report:
            from workbench.studies.leaderboard import run_leaderboard

            standings = run_leaderboard(
                board,
                args.profile,
                storage_url=storage,
                overrides=overrides,
                workers=args.workers,
                results_root=root / "results",
                trainer=args.trainer,
            )
            print(f"leaderboard {args.profile}: complete={standings.complete}, {len(standings.rows)} rows")
        print(report(board, args.profile, specs))
    finally:
        if args.dir is None and not args.keep:
            shutil.rmtree(root, ignore_errors=True)
        elif args.dir is None:
            print(f"stores kept in {root}")
