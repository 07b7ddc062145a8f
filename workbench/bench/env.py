"""``python -m workbench.bench env``: single-env steps/s and batched env-steps/s, random actions.

Targets: single env >= 20,000 steps/s, batched env >= 1,000,000 env-steps/s at N = 256, on 2 CPU
cores. Runs on UDDS when the data layer has it, else on a synthetic 1370 s cycle.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

from workbench.cycles import Cycle


def _cycle() -> Cycle:
    try:
        from workbench.data import load_cycle

        return load_cycle("udds")
    except Exception:  # data not fetched: a synthetic urban cycle of the same length
        rng = np.random.default_rng(0)
        speed = np.clip(np.cumsum(rng.normal(0.0, 0.8, 1370)), 0.0, 25.0)
        return Cycle.from_speed("synthetic-1370", speed)


def _actions(shape: tuple[int, ...], constant: float | None, seed: int) -> np.ndarray:
    if constant is not None:
        return np.full(shape, constant, dtype=np.float32)
    return np.random.default_rng(seed).uniform(-1.0, 1.0, shape).astype(np.float32)


def _rates(n: int, start: float, cpu: float) -> tuple[float, float]:
    """(per wall-clock second, per CPU second of this process): the second discounts other load."""
    return n / (time.perf_counter() - start), n / max(time.process_time() - cpu, 1e-9)


def bench_single(
    cycle: Cycle, steps: int, seed: int = 0, constant: float | None = None
) -> tuple[float, float]:
    """Steps per second of one :class:`HybridEnergyEnv` (no wrappers); random or constant actions."""
    from workbench.envs import HybridEnergyEnv

    env = HybridEnergyEnv(cycle)
    actions = _actions((steps, 1), constant, seed)
    env.reset(seed=seed)
    start, cpu = time.perf_counter(), time.process_time()
    for k in range(steps):
        _, _, terminated, _, _ = env.step(actions[k])
        if terminated:
            env.reset()
    return _rates(steps, start, cpu)


def bench_batched(
    cycle: Cycle, num_envs: int, steps: int, seed: int = 0, constant: float | None = None
) -> tuple[float, float]:
    """Env-steps per second of :class:`BatchedHybridEnv` (``num_envs`` envs), random or constant actions."""
    from workbench.envs import BatchedHybridEnv

    env = BatchedHybridEnv.from_pool([cycle], num_envs)
    env.seed(seed)
    env.reset()
    actions = _actions((steps, num_envs, 1), constant, seed)
    start, cpu = time.perf_counter(), time.process_time()
    for k in range(steps):
        env.step(actions[k])
    return _rates(num_envs * steps, start, cpu)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m workbench.bench env", description=__doc__)
    parser.add_argument("--single-steps", type=int, default=20_000)
    parser.add_argument("--num-envs", type=int, default=256)
    parser.add_argument("--batched-steps", type=int, default=2_000)
    parser.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="runs of each measurement; the best is reported (shared machines)",
    )
    args = parser.parse_args(argv)
    cycle = _cycle()
    print(
        f"cycle: {cycle.cycle_id} ({cycle.duration_s} s), vehicle paper; rates per wall-clock s (per CPU s)"
    )
    n = max(args.repeat, 1)

    def best(runs: list[tuple[float, float]]) -> tuple[float, float]:
        return max(r[0] for r in runs), max(r[1] for r in runs)

    print("random actions:")
    single = best([bench_single(cycle, args.single_steps) for _ in range(n)])
    batched = best([bench_batched(cycle, args.num_envs, args.batched_steps) for _ in range(n)])
    _report(single, batched, args)
    # Random actions charge the battery to SOC = 1 and keep it within one step of the bound, where the
    # battery-limited torque bounds must be solved; a charge-sustaining policy stays in the cached regime.
    print("constant action -0.3 (SOC stays away from its bounds, as a charge-sustaining policy):")
    single = best([bench_single(cycle, args.single_steps, constant=-0.3) for _ in range(n)])
    batched = best([bench_batched(cycle, args.num_envs, args.batched_steps, constant=-0.3) for _ in range(n)])
    _report(single, batched, args)


def _report(single: tuple[float, float], batched: tuple[float, float], args: argparse.Namespace) -> None:
    print(f"  single env:  {single[0]:>12,.0f} steps/s ({single[1]:,.0f})          target >= 20,000")
    print(
        f"  batched env: {batched[0]:>12,.0f} env-steps/s ({batched[1]:,.0f}) at N = {args.num_envs}"
        "  target >= 1,000,000"
    )
