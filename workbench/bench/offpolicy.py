"""``python -m workbench.bench offpolicy``: TD3 or SAC training wall-clock, K agents one by one vs one group.

The leaderboard's TD3 row (``studies/configs/ppo_tuned.toml`` with ``agent.algo = "td3"`` and
``env.action_map = "power"``; SB3's defaults of ``[offpolicy]``: one gradient step of minibatch 256
per step of the 8 envs), or with ``--algo sac`` its SAC row, learns ``--steps`` env steps per agent
on the source cycles of split ``n20-incl-s0`` (or ``--cycles``), seeds 0..K-1 (``--agents``). Three
ways, in one run on CPU with one torch thread: SB3's ``learn`` once per seed in sequence,
:class:`VectorisedOffPolicy` once per seed in sequence (groups of one), and
:class:`VectorisedOffPolicy` with all K at once. Printed side by side: wall seconds, CPU seconds of
this process (robust when other jobs share the machine), aggregate env steps per wall second, and
the last line, ``speed-up over SB3 in sequence: X.XXx`` (wall, and CPU in parentheses), of the group
over SB3.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence

import torch
from stable_baselines3.common.logger import Logger

from workbench.agents.offpolicy import build_offpolicy_model
from workbench.agents.splits import split_from_spec
from workbench.agents.training import training_env
from workbench.agents.vectorised_offpolicy import VectorisedOffPolicy
from workbench.config import WorkbenchConfig, load_config
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.paths import project_root

OVERRIDES = ("env.action_map=power",)


def _cycles(spec: str | None, cfg: WorkbenchConfig) -> list[Cycle]:
    if spec:
        return [load_cycle(c.strip(), cfg.data.dataset) for c in spec.split(",") if c.strip()]
    split = split_from_spec("n20-incl-s0", cfg.data.pool_manifest)
    return [load_cycle(c, cfg.data.dataset) for c in split.source_ids]


def _timed(work: Callable[[], None]) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process) of ``work()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    work()
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m workbench.bench offpolicy", description=__doc__)
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per agent (default 20000)")
    parser.add_argument("--agents", type=int, default=5, help="agents K (seeds 0..K-1, default 5)")
    parser.add_argument("--cycles", default=None, help="comma-separated cycle ids (default: n20-incl-s0)")
    parser.add_argument("--algo", choices=("td3", "sac"), default="td3", help="agent.algo (default td3)")
    parser.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    path = project_root() / "studies" / "configs" / "ppo_tuned.toml"
    cfg = load_config(path, [f"agent.algo={args.algo}", *OVERRIDES, *args.set])
    cycles = _cycles(args.cycles, cfg)
    seeds = list(range(args.agents))
    steps = args.steps
    off = cfg.offpolicy
    print(
        f"{cfg.agent.algo.upper()}, {len(seeds)} agents x {steps} env steps ({cfg.ppo.n_envs} envs each, "
        f"net_arch {list(cfg.ppo.net_arch)}, batch {off.batch_size}, train_freq {off.train_freq}, "
        f"gradient_steps {off.gradient_steps}, learning_starts {off.learning_starts}), {len(cycles)} cycles, "
        "1 torch thread"
    )

    def sb3_in_sequence() -> None:
        for seed in seeds:
            model = build_offpolicy_model(cfg, training_env(cycles, cfg), seed)
            model.set_logger(Logger(folder=None, output_formats=[]))
            model.learn(steps)

    def vectorised_in_sequence() -> None:
        for seed in seeds:
            VectorisedOffPolicy(cfg, [cycles], [seed]).learn(steps)

    def vectorised_group() -> None:
        VectorisedOffPolicy(cfg, [cycles] * len(seeds), seeds).learn(steps)

    VectorisedOffPolicy(cfg, [cycles], [0]).learn(2 * cfg.ppo.n_envs)  # compile and warm the env kernels
    rows = [
        (f"SB3 {cfg.agent.algo.upper()}, one agent after another", _timed(sb3_in_sequence)),
        ("VectorisedOffPolicy, groups of one in sequence", _timed(vectorised_in_sequence)),
        (f"VectorisedOffPolicy, one group of {len(seeds)}", _timed(vectorised_group)),
    ]
    total = steps * len(seeds)
    print(f"{'variant':44s} {'wall s':>9s} {'CPU s':>9s} {'steps/wall s':>13s}")
    for name, (wall, cpu) in rows:
        print(f"{name:44s} {wall:9.1f} {cpu:9.1f} {total / wall:13.0f}")
    (sb3_wall, sb3_cpu), (group_wall, group_cpu) = rows[0][1], rows[2][1]
    print(f"speed-up over SB3 in sequence: {sb3_wall / group_wall:.2f}x ({sb3_cpu / group_cpu:.2f}x CPU)")
