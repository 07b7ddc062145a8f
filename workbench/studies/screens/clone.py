"""The clone screen: DP behaviour clones alone (no PPO), zero-shot on the leaderboard's cycles.

Why: the options of the clone (``clone.*``) are screened before they become leaderboard rows, on the
same expert splits and seeds as the board (n_source 20, targets excluded, split seed = network seed),
at a fraction of a row's cost: no PPO, no student, no MLflow. A clone-only row of the board (``agent.algo =
"dp-clone"``) trains the same clone, so its experts' numbers are these.

Per seed it clones the expert of that split (:func:`~workbench.agents.pretrain.pretrain` into a fresh
:func:`~workbench.agents.ppo.build_model`), rolls the clone's deterministic action out on every cycle of
the board's profile (targets, held-out, certification; :func:`~workbench.studies.board_spec.board_cycles`)
and reports :func:`~workbench.baselines.yardstick.evaluation_metrics`' ``gap_to_dp_pct``,
``reward_gap_to_dp_pct`` and ``final_soc``, plus the training-side SOC tracking: the mean
``|final SOC - initial SOC|`` of the clone closed loop on its own 20 source cycles (no evaluated cycle is
involved, so a choice made on it is not made on the numbers it is judged by).

    python -m workbench.studies.screens.clone --config studies/configs/ppo_tuned.toml \\
        --set env.action_map=power --set agent.algo=dp-clone --set clone.action_loss=l1 \\
        --seeds 5 --workers 2 --out screen.json

With ``--against OTHER.json`` (another screen's output) it prints the paired per-seed differences
(this minus the other) and their two-sided paired t-test per target and over the held-out cycles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats as sps

METRICS = ("gap_to_dp_pct", "reward_gap_to_dp_pct", "final_soc")


@dataclasses.dataclass(frozen=True)
class SeedResult:
    """One seed's clone: its metrics per evaluated cycle and its training-side SOC tracking."""

    seed: int
    metrics: dict[str, dict[str, float]]  # cycle -> metric -> value
    source_soc_deviation: float  # mean |final SOC - initial| over its source cycles
    action_rmse: float
    pretrain_s: float


def screen_seed(config: str | None, overrides: Sequence[str], seed: int, profile: str) -> SeedResult:
    """Clone the seed-``seed`` expert of the board's split and evaluate it (module docstring)."""
    import torch

    torch.set_num_threads(1)
    from workbench.agents.ppo import build_model
    from workbench.agents.pretrain import pretrain
    from workbench.agents.training import training_env
    from workbench.baselines.yardstick import evaluation_metrics
    from workbench.config import load_config
    from workbench.data import load_cycle, make_split
    from workbench.envs import rollout
    from workbench.studies.board_spec import board_cycles, load_leaderboard
    from workbench.studies.definition import resolve_target, study_pool

    cfg = load_config(config, list(overrides))
    if cfg.agent.algo != "dp-clone" and cfg.ppo.pretrain != "dp-bc":
        raise SystemExit(
            f"clone screen: needs agent.algo = 'dp-clone' or ppo.pretrain = 'dp-bc', got "
            f"{cfg.agent.algo!r} and {cfg.ppo.pretrain!r}"
        )
    board = load_leaderboard()
    pool = study_pool(cfg)
    split = make_split(pool, board.n_source, False, pool.targets, seed)
    sources = [load_cycle(c, cfg.data.dataset) for c in split.source_ids]
    model = build_model(cfg.ppo, training_env(sources, cfg), seed)
    t0 = time.perf_counter()
    clone = pretrain(model, sources, cfg, seed)
    pretrain_s = time.perf_counter() - t0

    def act(obs: np.ndarray[Any, Any], t_s: int) -> np.ndarray[Any, Any]:
        del t_s
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action)

    out: dict[str, dict[str, float]] = {}
    for level, _ in board_cycles(board, profile):
        cycle = load_cycle(resolve_target(pool, level), cfg.data.dataset)
        metrics = evaluation_metrics(rollout(cycle, act, config=cfg.env), cycle, cfg.env)
        out[level] = {m: float(metrics[m]) for m in METRICS}

    s0 = cfg.env.initial_soc
    last = [float(rollout(c, act, config=cfg.env)["soc_next"][-1]) for c in sources]
    deviation = statistics.fmean(abs(s - s0) for s in last)
    return SeedResult(seed, out, deviation, clone.action_rmse, pretrain_s)


def summary(results: Sequence[SeedResult], cycle_sets: Mapping[str, str]) -> dict[str, Any]:
    """Per cycle the seeds' mean of each metric, the held-out mean, and the training-side tracking."""
    cycles = list(results[0].metrics)
    per_cycle = {c: {m: statistics.fmean(r.metrics[c][m] for r in results) for m in METRICS} for c in cycles}
    held = [c for c in cycles if cycle_sets[c] == "held_out"]
    out: dict[str, Any] = {"cycles": per_cycle}
    if held:
        out["held_out_mean"] = {m: statistics.fmean(per_cycle[c][m] for c in held) for m in METRICS}
    out["source_soc_deviation"] = statistics.fmean(r.source_soc_deviation for r in results)
    return out


def _gap(r: dict[str, Any], label: str, held: Sequence[str]) -> float:
    """One seed's ``gap_to_dp_pct`` on cycle ``label``, or its mean over ``held`` for ``"held_out"``."""
    cycles = held if label == "held_out" else [label]
    return statistics.fmean(r["metrics"][c]["gap_to_dp_pct"] for c in cycles)


def paired(mine: dict[str, Any], other: dict[str, Any]) -> list[str]:
    """Per target and over the held-out mean: paired per-seed difference of ``gap_to_dp_pct``."""
    a = {r["seed"]: r for r in mine["seeds"]}
    b = {r["seed"]: r for r in other["seeds"]}
    seeds = sorted(set(a) & set(b))
    lines = []
    held = [c for c, s in mine["cycle_sets"].items() if s == "held_out"]
    targets = [c for c, s in mine["cycle_sets"].items() if s == "target"]
    for label in [*targets, "held_out"]:
        d = [_gap(a[s], label, held) - _gap(b[s], label, held) for s in seeds]
        p = float(sps.ttest_1samp(d, 0.0).pvalue) if len(d) > 1 else math.nan
        lines.append(
            f"{label}: paired difference {statistics.fmean(d):+.3f} points over {len(d)} seeds, p = {p:.2g}"
        )
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m workbench.studies.screens.clone", description=__doc__)
    parser.add_argument("--config", default=None, help="config file (e.g. studies/configs/ppo_tuned.toml)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="KEY=VALUE")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (the board's splits)")
    parser.add_argument("--profile", default="paper", choices=("quick", "paper"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="JSON file of every seed's numbers")
    parser.add_argument("--against", type=Path, default=None, help="another screen's JSON to pair with")
    args = parser.parse_args(argv)
    from workbench.studies.board_spec import board_cycles, load_leaderboard

    cycle_sets = dict(board_cycles(load_leaderboard(), args.profile))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futures = [
            pool.submit(screen_seed, args.config, tuple(args.overrides), s, args.profile)
            for s in range(args.seeds)
        ]
        results = [f.result() for f in futures]
    payload = {
        "config": args.config,
        "overrides": args.overrides,
        "profile": args.profile,
        "cycle_sets": cycle_sets,
        "wall_s": time.perf_counter() - t0,
        "seeds": [dataclasses.asdict(r) for r in results],
        "summary": summary(results, cycle_sets),
    }
    args.out.write_text(json.dumps(payload, indent=2))
    s = payload["summary"]
    for c, m in s["cycles"].items():
        lo = min(r.metrics[c]["final_soc"] for r in results)
        hi = max(r.metrics[c]["final_soc"] for r in results)
        print(
            f"{c:>16} ({cycle_sets[c]}): gap {m['gap_to_dp_pct']:.3f} %"
            f"  eq.(7) gap {m['reward_gap_to_dp_pct']:.4g} %"
            f"  final SOC {m['final_soc']:.3f} [{lo:.3f}, {hi:.3f}]"
        )
    if "held_out_mean" in s:
        h = s["held_out_mean"]
        print(f"{'held-out mean':>16}: gap {h['gap_to_dp_pct']:.3f} %  final SOC {h['final_soc']:.3f}")
    print(f"source-cycle SOC tracking, mean |final - initial|: {s['source_soc_deviation']:.4f}")
    print(f"wall {payload['wall_s']:.0f} s; written {args.out}")
    if args.against is not None:
        for line in paired(payload, json.loads(args.against.read_text())):
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
