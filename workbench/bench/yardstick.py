"""``make bench-yardstick``: the yardstick per evaluated trajectory, cold and cached, on an 1800 s cycle.

Evaluates a few trajectories that end at different final SOCs (rule, A-ECMS, ECMS, a constant 60 Nm
request; producing them is not timed) with :func:`workbench.baselines.yardstick.yardstick`, first with an
empty cache (one DP solve with the trajectory's terminal bound, the env replay of its policy and the
cache files), then again (a cache read). A plain DP solve of the same cycle is timed next to it: the
target is a cold yardstick within one DP solve plus its replay, i.e. at most
:data:`TARGET_RATIO` solves, and a cached one in milliseconds. Same cycle choice as ``bench dp``
(WLTC class 3b, else a synthetic 1800 s trace). Times are wall clock and CPU time of this process (the
second discounts other load on a shared machine).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from collections.abc import Callable

from workbench.baselines._actions import build_action_table, run_controller
from workbench.baselines.dp import solve
from workbench.baselines.ecms import aecms_controller, ecms_controller, tune_ecms
from workbench.baselines.rule import rule_controller
from workbench.baselines.yardstick import Yardstick, yardstick
from workbench.bench.dp import problem, problem_parser
from workbench.envs import rollout

TARGET_RATIO = 1.5  # cold yardstick / one DP solve: the solve plus its replay and two small files


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall s, CPU s) of ``fn()``."""
    t0, c0 = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t0, time.process_time() - c0


def main(argv: list[str]) -> None:
    """Run the benchmark; ``argv`` are the arguments after ``python -m workbench.bench yardstick``."""
    parser = problem_parser("yardstick", __doc__)
    parser.add_argument("--repeat", type=int, default=5, help="cached reads per trajectory (default 5)")
    args = parser.parse_args(argv)
    env, pt, cycle, grid = problem(args)
    table = build_action_table(pt, cycle, grid.torque_step_nm)
    tuning = tune_ecms(table, "fuel", env)
    trajectories = {
        "rule": run_controller(cycle, rule_controller(table, env.initial_soc), env, pt),
        "aecms": run_controller(cycle, aecms_controller(table, "fuel", env), env, pt),
        "ecms": run_controller(cycle, ecms_controller(table, tuning.factor, "fuel", env), env, pt),
        "constant-60": rollout(cycle, lambda obs, t: 60.0, config=env, action_in_nm=True),
    }
    solve(cycle, env, grid, "fuel", pt)  # warm-up (imports, first-touch allocations)
    solves = [_timed(lambda: solve(cycle, env, grid, "fuel", pt)) for _ in range(3)]
    solve_wall = statistics.median(w for w, _ in solves)
    solve_cpu = statistics.median(c for _, c in solves)
    print(
        f"bench-yardstick: cycle {cycle.cycle_id} ({cycle.duration_s} steps), vehicle {env.vehicle}, "
        f"SOC step {grid.soc_step}, torque step {grid.torque_step_nm} Nm; "
        f"one DP solve: median {solve_wall:.3f} s wall, {solve_cpu:.3f} s CPU"
    )
    cold: list[tuple[float, float]] = []
    cached: list[float] = []
    with tempfile.TemporaryDirectory(prefix="workbench-bench-yardstick-") as tmp:
        previous = os.environ.get("WORKBENCH_DP_CACHE")
        os.environ["WORKBENCH_DP_CACHE"] = tmp  # an empty cache: every first evaluation is cold
        try:
            for name, traj in trajectories.items():
                soc0, soc_n = float(traj["soc"][0]), float(traj["soc_next"][-1])

                def evaluate(soc0: float = soc0, soc_n: float = soc_n) -> Yardstick:
                    return yardstick(cycle, env, soc0, soc_n, grid)

                wall, cpu = _timed(evaluate)
                cold.append((wall, cpu))
                cached.append(statistics.median(_timed(evaluate)[0] for _ in range(args.repeat)))
                ys = evaluate()
                gap = (float(traj["fuel_g"].sum()) / ys.fuel_g - 1.0) * 100
                print(
                    f"  {name:12s} final SOC {soc_n:.4f}, bin {ys.final_soc_bin:.3f}: cold {wall:.3f} s wall "
                    f"({cpu:.3f} s CPU), cached {cached[-1] * 1000:.1f} ms; yardstick {ys.fuel_g:.2f} g, "
                    f"gap {gap:+.2f} %, charge value {ys.charge_value_g_per_soc:.1f} g/SOC"
                )
        finally:
            if previous is None:
                os.environ.pop("WORKBENCH_DP_CACHE", None)
            else:
                os.environ["WORKBENCH_DP_CACHE"] = previous
    cold_wall = statistics.median(w for w, _ in cold)
    cold_cpu = statistics.median(c for _, c in cold)
    ratio = cold_cpu / solve_cpu
    verdict = "within" if ratio <= TARGET_RATIO else "ABOVE"
    print(
        f"yardstick per trajectory: cold median {cold_wall:.3f} s wall ({cold_cpu:.3f} s CPU = "
        f"{ratio:.2f} DP solves), cached median {statistics.median(cached) * 1000:.1f} ms; "
        f"{verdict} the {TARGET_RATIO} solve target"
    )
