"""``make bench-dp``: DP on an 1800 s cycle with SOC step 0.001 and 1 Nm torque steps (target <= 2 s).

Times :func:`workbench.baselines.dp.solve` (action table, non-nominal SOC nodes and the backward
recursion, everything after the powertrain maps are loaded) for both objectives, then the closed-loop
replay of the policy through the env once. The cycle is WLTC class 3b (1800 s) when the certification
cycles were fetched, else a synthetic 1800 s urban/extra-urban trace (the run says which).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from workbench.baselines.dp import DpGrid, run_dp, solve
from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.powertrain import Powertrain

TARGET_S = 2.0


def synthetic_cycle(duration_s: int = 1800) -> Cycle:
    """Trapezoidal trips (accelerate, cruise, brake, stop) at 30-110 km/h, ``duration_s`` samples."""
    speeds: list[float] = []
    cruise_kmh = (30.0, 50.0, 70.0, 50.0, 110.0, 40.0, 90.0, 60.0)
    i = 0
    while len(speeds) < duration_s:
        v_top = cruise_kmh[i % len(cruise_kmh)] / 3.6
        ramp = np.linspace(0.0, v_top, int(v_top / 1.0) + 2)  # about 1 m/s2
        speeds += [0.0] * 15 + list(ramp) + [v_top] * 60 + list(ramp[::-1])
        i += 1
    return Cycle.from_speed("synthetic-1800", np.asarray(speeds[:duration_s]))


def _cycle(name: str) -> Cycle:
    if name == "synthetic":
        return synthetic_cycle()
    from workbench.data import DataError, load_cycle

    try:
        return load_cycle(name)
    except DataError as exc:  # the data were not fetched: the benchmark still runs
        print(f"  ({name} unavailable: {exc}; using a synthetic 1800 s cycle)")
        return synthetic_cycle()


def problem_parser(name: str, doc: str | None) -> argparse.ArgumentParser:
    """The options of a DP benchmark ``python -m workbench.bench NAME``: cycle and grid."""
    parser = argparse.ArgumentParser(prog=f"python -m workbench.bench {name}", description=doc)
    parser.add_argument("--cycle", default="wltc3b", help="cycle id, or 'synthetic' (default wltc3b)")
    parser.add_argument("--soc-step", type=float, default=0.001, help="SOC grid step (default 0.001)")
    parser.add_argument("--torque-step", type=float, default=1.0, help="torque grid step in Nm (default 1)")
    return parser


def problem(args: argparse.Namespace) -> tuple[EnvConfig, Powertrain, Cycle, DpGrid]:
    """The paper vehicle's env and powertrain, the cycle and the grid of :func:`problem_parser`'s options."""
    env = EnvConfig()
    grid = DpGrid(soc_step=args.soc_step, torque_step_nm=args.torque_step)
    return env, load_powertrain(env.vehicle), _cycle(args.cycle), grid


def main(argv: list[str]) -> None:
    """Run the benchmark; ``argv`` are the arguments after ``python -m workbench.bench dp``."""
    parser = problem_parser("dp", __doc__)
    parser.add_argument("--repeat", type=int, default=3, help="timed solves per objective (default 3)")
    args = parser.parse_args(argv)
    env, pt, cycle, grid = problem(args)
    sol = solve(cycle, env, grid, "reward", pt)  # warm-up (imports, first-touch allocations)
    n_soc, n_torque = sol.soc_nodes.size, sol.table.requested_nm.size
    cells = cycle.duration_s * n_soc * n_torque
    print(
        f"bench-dp: cycle {cycle.cycle_id} ({cycle.duration_s} steps), vehicle {env.vehicle}, "
        f"SOC step {grid.soc_step} ({n_soc} nodes), "
        f"torque step {grid.torque_step_nm} Nm ({n_torque} torques), "
        f"{cells / 1e6:.0f} M state-action pairs, fast path: {sol.fast_path}"
    )
    medians: list[float] = []
    for objective in ("reward", "fuel"):
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            sol = solve(cycle, env, grid, objective, pt)
            times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        medians.append(med)
        print(
            f"  solve {objective:6s}: best {min(times):.3f} s, median {med:.3f} s "
            f"({cells / med / 1e6:.0f} M pairs/s), DP cost {sol.cost:.3f}"
        )
    t0 = time.perf_counter()
    result = run_dp(cycle, env, grid, "reward", pt)
    replay_s = time.perf_counter() - t0 - result.solution.solve_s
    print(
        f"  replay through the env: {replay_s:.3f} s; DP cost {result.dp_cost:.3f}, "
        f"replayed {result.replayed_cost:.3f} ({(result.replayed_cost / result.dp_cost - 1) * 100:+.3f} %)"
    )
    worst = max(medians)
    verdict = "within" if worst <= TARGET_S else "ABOVE"
    print(f"dp solve: median {worst:.3f} s (slower objective); {verdict} the {TARGET_S:.0f} s target")
