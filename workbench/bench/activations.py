"""``python -m workbench.bench activations``: the stacked trainers' tanh, torch's kernel against numpy's.

Two tables from one run on CPU with one torch thread. First the activation alone, forward and backward,
at the shapes the trainers use (K = 5 agents: an off-policy minibatch of 256, a PPO minibatch of 64, an
acting step of 8 envs; 64 hidden units): microseconds per call with each kernel, the ratio, and the
largest difference from float64's tanh in units in the last place (ulp) of float32. Then whole trainers
with each kernel (:func:`workbench.agents.activations.tanh_kernel`): PPO (the vectorised trainer,
``studies/configs/ppo_tuned.toml``), TD3 and SAC (the vectorised off-policy trainer, power action map)
on the source cycles of split ``n20-incl-s0``, CPU seconds of this process and the ratio.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from typing import Literal

import numpy as np
import torch

from workbench.agents.activations import tanh, tanh_kernel
from workbench.agents.group_results import resolve_cycles
from workbench.agents.vectorised import VectorisedPPO
from workbench.agents.vectorised_offpolicy import VectorisedOffPolicy
from workbench.bench.offpolicy import OVERRIDES, _cycles, _timed
from workbench.config import WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.paths import project_root

SHAPES = {"off-policy minibatch": (5, 256, 64), "PPO minibatch": (5, 64, 64), "acting step": (5, 8, 64)}
Kernel = Literal["torch", "numpy"]


def _per_call_us(shape: tuple[int, ...], kernel: Kernel, calls: int) -> float:
    x0 = torch.randn(*shape)
    grad = torch.ones(*shape)

    def once() -> None:
        x = x0.detach().requires_grad_(True)
        torch.autograd.backward(tanh(x), grad)

    with tanh_kernel(kernel):
        for _ in range(20):
            once()
        t0 = time.process_time()
        for _ in range(calls):
            once()
        return (time.process_time() - t0) / calls * 1e6


def _max_ulp(kernel: Kernel) -> float:
    x = torch.from_numpy(np.random.default_rng(0).normal(0.0, 2.0, 1_000_000).astype(np.float32))
    with tanh_kernel(kernel):
        y = tanh(x).numpy().astype(np.float64)
    exact = np.tanh(x.numpy().astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    return float(np.max(np.abs(y - exact) / ulp))


def _cpu_s(work: Callable[[], None], kernel: Kernel) -> float:
    with tanh_kernel(kernel):
        return _timed(work)[1]


def _offpolicy(cfg: WorkbenchConfig, cycles: list[Cycle], seeds: list[int], steps: int) -> Callable[[], None]:
    return lambda: VectorisedOffPolicy(cfg, [cycles] * len(seeds), seeds).learn(steps)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m workbench.bench activations", description=__doc__)
    parser.add_argument("--calls", type=int, default=2000, help="calls per shape and kernel")
    parser.add_argument("--ppo-steps", type=int, default=20_480, help="PPO env steps per agent")
    parser.add_argument("--offpolicy-steps", type=int, default=8000, help="TD3/SAC env steps per agent")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"tanh, forward + backward, 1 torch thread (torch {torch.__version__}, numpy {np.__version__})")
    print(f"{'shape':32s} {'torch us':>9s} {'numpy us':>9s} {'ratio':>7s}")
    for name, shape in SHAPES.items():
        slow, fast = (_per_call_us(shape, k, args.calls) for k in ("torch", "numpy"))
        print(f"{name + ' ' + str(list(shape)):32s} {slow:9.1f} {fast:9.1f} {slow / fast:6.2f}x")
    errors = {k: _max_ulp(k) for k in ("torch", "numpy")}
    print(f"largest error against float64: torch {errors['torch']:.2f} ulp, numpy {errors['numpy']:.2f} ulp")

    base = project_root() / "studies" / "configs" / "ppo_tuned.toml"
    seeds = list(range(5))
    ppo_cfg = load_config(base, [])
    ppo_cycles = resolve_cycles(ppo_cfg, [_cycles(None, ppo_cfg)] * len(seeds))
    trainers: list[tuple[str, Callable[[], None]]] = [
        (
            f"PPO, 5 agents x {args.ppo_steps} steps",
            lambda: VectorisedPPO(ppo_cfg, ppo_cycles, seeds).learn(args.ppo_steps),
        )
    ]
    for algo in ("td3", "sac"):
        cfg = load_config(base, [f"agent.algo={algo}", *OVERRIDES])
        cycles = _cycles(None, cfg)
        VectorisedOffPolicy(cfg, [cycles], [0]).learn(2 * cfg.ppo.n_envs)  # compile and warm the env kernels
        trainers.append(
            (
                f"{algo.upper()}, 5 agents x {args.offpolicy_steps} steps",
                _offpolicy(cfg, cycles, seeds, args.offpolicy_steps),
            )
        )
    print(f"\n{'trainer':32s} {'torch CPU s':>12s} {'numpy CPU s':>12s} {'ratio':>7s}")
    for name, work in trainers:
        slow, fast = _cpu_s(work, "torch"), _cpu_s(work, "numpy")
        print(f"{name:32s} {slow:12.2f} {fast:12.2f} {slow / fast:6.2f}x")
