"""The clone screen: DP behaviour clones (and PPO fine-tuning after them), on the validation cycles.

Why: the options of the clone (``clone.*``) and of the fine-tuning after it (``guided.*``) are screened
before they become leaderboard rows, on the same expert splits and seeds as the board (n_source 20,
targets excluded, split seed = network seed), at a fraction of a row's cost: no student, no MLflow. A
clone-only row of the board (``agent.algo = "dp-clone"``) trains the same clone, so its experts' numbers
are these.

Which cycles: by default the validation set (``data/validation.json``, :mod:`workbench.data.validation`),
checked disjoint from the targets, the held-out set and the seed's sources before anything trains, so
an option chosen on the screen is not chosen on the numbers the board ranks by. ``--board-cycles``
evaluates the board's profile instead (targets, held-out, certification;
:func:`~workbench.studies.board_spec.board_cycles`): every line it prints and its JSON say "ranking
only, not for choosing options".

Per seed it clones the expert of that split (:func:`~workbench.agents.pretrain.pretrain` into a fresh
:func:`~workbench.agents.ppo.build_model`); with ``--rl-steps N`` (and ``ppo.pretrain = "dp-bc"``) PPO then
trains N steps from the clone on the sources, through :func:`~workbench.agents.guided.fine_tuner` as a
training run does. With ``offline.method = "td3bc"`` (``agent.algo = "td3"``) the expert is TD3+BC's
offline phase on the same DP demonstrations (:func:`~workbench.agents.offline.offline_start`) instead,
and ``--rl-steps N`` trains TD3 online for N steps after it. It rolls the deterministic action out on
every evaluated cycle and reports
:func:`~workbench.baselines.yardstick.evaluation_metrics`' ``gap_to_dp_pct``, ``reward_gap_to_dp_pct``
and ``final_soc``, plus the training-side SOC tracking: the mean ``|final SOC - initial SOC|`` of the
closed loop on its own 20 source cycles.

    python -m workbench.studies.screens.clone --config studies/configs/ppo_tuned.toml \\
        --set env.action_map=power --set agent.algo=dp-clone --set clone.action_loss=l1 \\
        --seeds 5 --workers 2 --out screen.json

With ``--against OTHER.json`` (another screen's output) it prints the paired per-seed differences
(this minus the other) and their two-sided paired t-test per target and over each set of several
cycles (validation, held-out).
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

from workbench.config import WorkbenchConfig

METRICS = ("gap_to_dp_pct", "reward_gap_to_dp_pct", "final_soc")
MEAN_SETS = ("validation", "held_out")  # cycle sets summarised by their mean over cycles
NOT_FOR_CHOOSING = "board cycles: ranking only, not for choosing options"


@dataclasses.dataclass(frozen=True)
class SeedResult:
    """One seed's clone: its metrics per evaluated cycle and its training-side SOC tracking."""

    seed: int
    metrics: dict[str, dict[str, float]]  # cycle -> metric -> value
    source_soc_deviation: float  # mean |final SOC - initial| over its source cycles
    action_rmse: float
    pretrain_s: float


def evaluated_cycles(cfg: WorkbenchConfig, board_cycles_only: bool, profile: str) -> dict[str, str]:
    """The evaluated cycles (study level -> cycle set): the validation set, checked disjoint from the
    targets, the pool and the held-out set (a ``DataError`` naming the ids), or ``board_cycles_only``
    the board's profile."""
    from workbench.data.validation import load_validation
    from workbench.studies.board_spec import board_cycles, load_leaderboard
    from workbench.studies.definition import study_pool

    board = load_leaderboard()
    if board_cycles_only:
        return dict(board_cycles(board, profile))
    pool = study_pool(cfg)
    return dict.fromkeys(load_validation(pool=pool), "validation")


def screen_seed(
    config: str | None,
    overrides: Sequence[str],
    seed: int,
    cycle_sets: Mapping[str, str],
    rl_steps: int = 0,
) -> SeedResult:
    """Clone the seed-``seed`` expert of the board's split, fine-tune it for ``rl_steps`` PPO steps, and
    evaluate it on ``cycle_sets``' cycles (module docstring)."""
    import torch

    torch.set_num_threads(1)
    from workbench.agents.algorithms import Agent, build_agent
    from workbench.agents.guided import fine_tuner
    from workbench.agents.offline import offline_start
    from workbench.agents.ppo import build_model
    from workbench.agents.pretrain import pretrain
    from workbench.agents.training import training_env
    from workbench.baselines.yardstick import evaluation_metrics
    from workbench.config import load_config
    from workbench.data import load_cycle, make_split
    from workbench.envs import rollout
    from workbench.studies.board_spec import load_leaderboard
    from workbench.studies.definition import resolve_target, study_pool

    cfg = load_config(config, list(overrides))
    check_options(cfg, rl_steps)
    board = load_leaderboard()
    pool = study_pool(cfg)
    split = make_split(pool, board.n_source, False, pool.targets, seed)
    evaluated = {resolve_target(pool, level) for level in cycle_sets}
    shared = sorted(evaluated & set(split.source_ids))
    if shared:
        raise SystemExit(f"clone screen: evaluated cycles {shared} are sources of the seed-{seed} expert")
    sources = [load_cycle(c, cfg.data.dataset) for c in split.source_ids]
    model: Agent
    t0 = time.perf_counter()
    if cfg.offline.method == "td3bc":  # TD3+BC offline on the DP demonstrations, then TD3 online
        model = build_agent(cfg, training_env(sources, cfg), seed)
        action_rmse = offline_start(model, sources, cfg, seed).action_rmse
        if rl_steps:
            model.learn(rl_steps)
    else:
        model = build_model(cfg.ppo, training_env(sources, cfg), seed)
        action_rmse = pretrain(model, sources, cfg, seed).action_rmse
        if rl_steps:
            model = fine_tuner(model, cfg, seed)
            model.learn(rl_steps)
    pretrain_s = time.perf_counter() - t0

    def act(obs: np.ndarray[Any, Any], t_s: int) -> np.ndarray[Any, Any]:
        del t_s
        action, _ = model.predict(obs, deterministic=True)
        return np.asarray(action)

    out: dict[str, dict[str, float]] = {}
    for level in cycle_sets:
        cycle = load_cycle(resolve_target(pool, level), cfg.data.dataset)
        metrics = evaluation_metrics(rollout(cycle, act, config=cfg.env), cycle, cfg.env)
        out[level] = {m: float(metrics[m]) for m in METRICS}

    s0 = cfg.env.initial_soc
    last = [float(rollout(c, act, config=cfg.env)["soc_next"][-1]) for c in sources]
    deviation = statistics.fmean(abs(s - s0) for s in last)
    return SeedResult(seed, out, deviation, action_rmse, pretrain_s)


def check_options(cfg: WorkbenchConfig, rl_steps: int) -> None:
    """Refuse a screen that clones nothing (nor learns offline from DP), or fine-tunes what is not PPO
    after a clone or TD3 after TD3+BC."""
    if cfg.offline.method != "none":
        if rl_steps < 0:
            raise SystemExit(f"clone screen: --rl-steps must be a number >= 0, got {rl_steps}")
        return
    if cfg.agent.algo != "dp-clone" and cfg.ppo.pretrain != "dp-bc":
        raise SystemExit(
            f"clone screen: needs agent.algo = 'dp-clone', ppo.pretrain = 'dp-bc' or offline.method = "
            f"'td3bc', got {cfg.agent.algo!r}, {cfg.ppo.pretrain!r} and {cfg.offline.method!r}"
        )
    if rl_steps < 0 or (rl_steps and cfg.ppo.pretrain != "dp-bc"):
        raise SystemExit(
            f"clone screen: --rl-steps {rl_steps} needs ppo.pretrain = 'dp-bc' (PPO after the clone) and "
            f"a number >= 0; got agent.algo = {cfg.agent.algo!r}, ppo.pretrain = {cfg.ppo.pretrain!r}"
        )


def summary(results: Sequence[SeedResult], cycle_sets: Mapping[str, str]) -> dict[str, Any]:
    """Per cycle the seeds' mean of each metric, the mean over each set of :data:`MEAN_SETS` present
    (``validation_mean``, ``held_out_mean``), and the training-side tracking."""
    cycles = list(results[0].metrics)
    per_cycle = {c: {m: statistics.fmean(r.metrics[c][m] for r in results) for m in METRICS} for c in cycles}
    out: dict[str, Any] = {"cycles": per_cycle}
    for name in MEAN_SETS:
        members = [c for c in cycles if cycle_sets[c] == name]
        if members:
            out[f"{name}_mean"] = {m: statistics.fmean(per_cycle[c][m] for c in members) for m in METRICS}
    out["source_soc_deviation"] = statistics.fmean(r.source_soc_deviation for r in results)
    return out


def _gap(r: dict[str, Any], label: str, sets: Mapping[str, Sequence[str]]) -> float:
    """One seed's ``gap_to_dp_pct`` on cycle ``label``, or its mean over the cycles of set ``label``."""
    cycles = sets.get(label, [label])
    return statistics.fmean(r["metrics"][c]["gap_to_dp_pct"] for c in cycles)


def paired(mine: dict[str, Any], other: dict[str, Any]) -> list[str]:
    """Per target and over each set of :data:`MEAN_SETS`: paired per-seed difference of
    ``gap_to_dp_pct``."""
    a = {r["seed"]: r for r in mine["seeds"]}
    b = {r["seed"]: r for r in other["seeds"]}
    seeds = sorted(set(a) & set(b))
    lines = []
    cycle_sets: dict[str, str] = mine["cycle_sets"]
    sets = {n: [c for c, s in cycle_sets.items() if s == n] for n in MEAN_SETS}
    sets = {n: members for n, members in sets.items() if members}
    targets = [c for c, s in cycle_sets.items() if s == "target"]
    for label in [*targets, *sets]:
        d = [_gap(a[s], label, sets) - _gap(b[s], label, sets) for s in seeds]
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
    parser.add_argument(
        "--board-cycles",
        action="store_true",
        help="evaluate on the board's cycles of --profile instead of the validation set: ranking only, "
        "the output is labelled not for choosing options",
    )
    parser.add_argument("--profile", default="paper", choices=("quick", "paper"), help="with --board-cycles")
    parser.add_argument(
        "--rl-steps",
        type=int,
        default=0,
        help="RL steps after the start: PPO after the clone (ppo.pretrain = dp-bc), or TD3 after TD3+BC's "
        "offline phase (offline.method = td3bc)",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, required=True, help="JSON file of every seed's numbers")
    parser.add_argument("--against", type=Path, default=None, help="another screen's JSON to pair with")
    args = parser.parse_args(argv)
    from workbench.config import load_config

    cfg = load_config(args.config, list(args.overrides))
    check_options(cfg, args.rl_steps)
    from workbench.data import DataError

    try:
        cycle_sets = evaluated_cycles(cfg, args.board_cycles, args.profile)
    except DataError as exc:
        raise SystemExit(f"clone screen: {exc}") from exc
    purpose = NOT_FOR_CHOOSING if args.board_cycles else "validation cycles: for choosing options"
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
        futures = [
            pool.submit(screen_seed, args.config, tuple(args.overrides), s, cycle_sets, args.rl_steps)
            for s in range(args.seeds)
        ]
        results = [f.result() for f in futures]
    payload = {
        "config": args.config,
        "overrides": args.overrides,
        "evaluated_on": purpose,
        "profile": args.profile if args.board_cycles else None,
        "rl_steps": args.rl_steps,
        "cycle_sets": cycle_sets,
        "wall_s": time.perf_counter() - t0,
        "seeds": [dataclasses.asdict(r) for r in results],
        "summary": summary(results, cycle_sets),
    }
    args.out.write_text(json.dumps(payload, indent=2))
    s = payload["summary"]
    print(purpose.upper() if args.board_cycles else purpose)
    for c, m in s["cycles"].items():
        lo = min(r.metrics[c]["final_soc"] for r in results)
        hi = max(r.metrics[c]["final_soc"] for r in results)
        print(
            f"{c:>16} ({cycle_sets[c]}): gap {m['gap_to_dp_pct']:.3f} %"
            f"  eq.(7) gap {m['reward_gap_to_dp_pct']:.4g} %"
            f"  final SOC {m['final_soc']:.3f} [{lo:.3f}, {hi:.3f}]"
        )
    for name in MEAN_SETS:
        if f"{name}_mean" in s:
            h = s[f"{name}_mean"]
            print(f"{name + ' mean':>16}: gap {h['gap_to_dp_pct']:.3f} %  final SOC {h['final_soc']:.3f}")
    print(f"source-cycle SOC tracking, mean |final - initial|: {s['source_soc_deviation']:.4f}")
    print(f"wall {payload['wall_s']:.0f} s; written {args.out}")
    if args.against is not None:
        other = json.loads(args.against.read_text())
        if other.get("evaluated_on") != payload["evaluated_on"]:
            print(f"note: {args.against} was evaluated on {other.get('evaluated_on', 'board cycles')!r}")
        for line in paired(payload, other):
            print(line if not args.board_cycles else f"{line} ({NOT_FOR_CHOOSING})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
