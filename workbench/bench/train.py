"""``python -m workbench.bench train``: end-to-end PPO training throughput: SB3 (batched env, DummyVecEnv)
and the vectorised trainer.

PPO with the paper's hyperparameters (``PPOConfig`` defaults: K = 512 steps per env and rollout,
minibatch 64, 10 epochs, 64x64 tanh networks, ``n_envs`` = 8) learns for ``--steps`` env steps per
agent on the source cycles of split ``n20-incl-s0`` (or ``--cycles``). SB3's PPO runs once through
:class:`BatchedHybridEnv` and once through SB3's ``DummyVecEnv`` over the same number of single
:class:`HybridEnergyEnv` (each in SB3's ``Monitor``, which is what gives SB3 episode statistics),
both with the divergence guard. Then :class:`workbench.agents.vectorised.VectorisedPPO` trains
``--agents`` agents at once (default 5 and 10; seeds 0..K-1, each on the same cycles) for the same
steps per agent. Everything runs on CPU with one torch thread, as the project runs one process per
core; ``--two-threads`` adds the largest group on two threads, for information. Printed per
variant: aggregate env steps per wall-clock second (best of ``--repeats``), per CPU second of this
process (robust when other jobs share the machine) and the share of time spent collecting rollouts
(the rest is the gradient updates). Then one full ``workbench.agents.train`` run (MLflow logging
into a temporary store included) on the batched env. Targets: SB3 with the batched env >= 2,500
steps/s; the last line, ``speed-up over SB3 PPO: X.XXx``, is the best 1-thread vectorised group's
aggregate steps per wall second over SB3's with the batched env (target >= 4x).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from workbench.agents.callbacks import DivergenceGuard
from workbench.agents.ppo import build_model
from workbench.agents.vectorised import VectorisedPPO
from workbench.config import WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.envs import BatchedHybridEnv, HybridEnergyEnv

TARGET_STEPS_PER_S = 2500.0
TARGET_SPEED_UP = 4.0


class PhaseTimer(BaseCallback):
    """Wall-clock seconds spent collecting rollouts (between rollout start and end)."""

    def __init__(self) -> None:
        super().__init__(verbose=0)
        self.rollout_s = 0.0
        self._start = 0.0

    def _on_rollout_start(self) -> None:
        self._start = time.perf_counter()

    def _on_rollout_end(self) -> None:
        self.rollout_s += time.perf_counter() - self._start

    def _on_step(self) -> bool:
        return True


def _cycles(spec: str | None, cfg: WorkbenchConfig) -> list[Cycle]:
    if spec:
        return [load_cycle(c.strip(), cfg.data.dataset) for c in spec.split(",") if c.strip()]
    from workbench.agents.splits import split_from_spec

    split = split_from_spec("n20-incl-s0", cfg.data.pool_manifest)
    return [load_cycle(c, cfg.data.dataset) for c in split.source_ids]


def _batched(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> VecEnv:
    return BatchedHybridEnv.from_pool(list(cycles), cfg.ppo.n_envs, cfg.env)


def _dummy(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> VecEnv:
    def make() -> Monitor:
        return Monitor(HybridEnergyEnv(list(cycles), config=cfg.env))

    return DummyVecEnv([make] * cfg.ppo.n_envs)


def measure(
    make_env: Callable[[Sequence[Cycle], WorkbenchConfig], VecEnv],
    cycles: Sequence[Cycle],
    cfg: WorkbenchConfig,
    steps: int,
) -> tuple[float, float, float]:
    """(steps per wall second, steps per CPU second, rollout share of the wall time) of one PPO learn."""
    model = build_model(cfg.ppo, make_env(cycles, cfg), seed=0)
    model.set_logger(Logger(folder=None, output_formats=[]))
    timer = PhaseTimer()
    wall0, cpu0 = time.perf_counter(), time.process_time()
    model.learn(steps, callback=CallbackList([DivergenceGuard(), timer]))
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    done = int(model.num_timesteps)
    return done / wall, done / cpu, timer.rollout_s / wall


def measure_vectorised(
    cycles: Sequence[Cycle], cfg: WorkbenchConfig, steps: int, n_agents: int, threads: int
) -> tuple[float, float, float]:
    """(aggregate env steps per wall second, per CPU second, rollout share) of one group's learn."""
    trainer = VectorisedPPO(cfg, [list(cycles)] * n_agents, list(range(n_agents)))
    torch.set_num_threads(threads)  # after build_model, which sets one thread
    try:
        wall0, cpu0 = time.perf_counter(), time.process_time()
        trainer.learn(steps)
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    finally:
        torch.set_num_threads(1)
    failed = [r.failure_reason for r in trainer.results() if r.status == "FAILED"]
    if failed:
        print(f"    ({len(failed)} of {n_agents} agents diverged: {failed[0]})")
    done = trainer.num_timesteps * n_agents
    return done / wall, done / cpu, trainer.rollout_s / wall


def _row(name: str, runs: Sequence[tuple[float, float, float]]) -> tuple[float, float, float]:
    best = max(runs)
    print(
        f"  {name:<26} {best[0]:8.0f} steps/s wall   {max(r[1] for r in runs):8.0f} steps/CPU-s   "
        f"rollouts {best[2]:5.1%} of the time"
    )
    return best[0], max(r[1] for r in runs), best[2]


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m workbench.bench train", description=__doc__)
    parser.add_argument("--steps", type=int, default=8 * 4096, help="env steps per agent and measurement")
    parser.add_argument("--repeats", type=int, default=2, help="measurements per variant (best is shown)")
    parser.add_argument("--cycles", default=None, help="comma-separated cycle ids (default: n20-incl-s0)")
    parser.add_argument("--agents", default="5,10", help="group sizes K of the vectorised trainer")
    parser.add_argument(
        "--two-threads", action="store_true", help="also the largest group with two torch threads"
    )
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="config override")
    args = parser.parse_args(list(argv) if argv is not None else None)
    cfg = load_config(None, args.overrides)
    cycles = _cycles(args.cycles, cfg)
    group_sizes = [int(k) for k in args.agents.split(",") if k.strip()]
    p = cfg.ppo
    print(
        f"PPO training throughput: {len(cycles)} cycles, n_envs={p.n_envs}, n_steps={p.n_steps}, "
        f"batch={p.batch_size}, epochs={p.n_epochs}, net={p.net_arch} {p.activation}, lr={p.learning_rate}, "
        f"{args.steps} steps per agent x {args.repeats}"
    )
    rows: dict[str, tuple[float, float, float]] = {}
    for name, make_env in (("BatchedHybridEnv", _batched), ("DummyVecEnv", _dummy)):
        rows[name] = _row(
            f"SB3 PPO, {name}", [measure(make_env, cycles, cfg, args.steps) for _ in range(args.repeats)]
        )
    ratio = rows["BatchedHybridEnv"][0] / rows["DummyVecEnv"][0]
    print(f"  batched / dummy: {ratio:.2f}x")

    from workbench import agents

    with tempfile.TemporaryDirectory(prefix="bench-train-") as tmp:
        tracked = load_config(
            None, [*args.overrides, f"tracking.mlflow_uri=sqlite:///{Path(tmp) / 'mlflow.db'}"]
        )
        result = agents.train(tracked, cycles, seed=0, steps=args.steps)
    e2e = result.metrics["steps_per_s"]
    print(f"  agents.train (batched, MLflow logging): {e2e:8.0f} steps/s wall ({result.status})")
    wall, per_cpu = rows["BatchedHybridEnv"][0], rows["BatchedHybridEnv"][1]

    def verdict(value: float) -> str:
        return "meets" if value >= TARGET_STEPS_PER_S else "misses"

    load = os.getloadavg()[0]
    print(
        f"  target {TARGET_STEPS_PER_S:.0f} steps/s, batched env: wall {verdict(wall)} it, per CPU second "
        f"{verdict(per_cpu)} it (1-min load average {load:.1f} on {os.cpu_count()} cores; wall numbers "
        "drop when other jobs share the cores)"
    )

    variants = [(k, 1) for k in group_sizes]
    if args.two_threads and group_sizes:
        variants.append((max(group_sizes), 2))
    best_k, best = 0, (0.0, 0.0, 0.0)
    for k, threads in variants:
        runs = [measure_vectorised(cycles, cfg, args.steps, k, threads) for _ in range(args.repeats)]
        label = f"vectorised K={k}" + (f", {threads} threads" if threads > 1 else "")
        row = _row(label, runs)
        if threads == 1 and row[0] > best[0]:
            best_k, best = k, row
    if best_k:
        load = os.getloadavg()[0]
        cpu_ratio = best[1] / per_cpu
        print(
            f"  best 1-thread group K={best_k}: {cpu_ratio:.2f}x SB3 per CPU second; target "
            f"{TARGET_SPEED_UP:.0f}x (1-min load average {load:.1f})"
        )
        print(f"speed-up over SB3 PPO: {best[0] / wall:.2f}x")


if __name__ == "__main__":
    main()
