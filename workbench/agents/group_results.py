"""What the two group trainers share: the vectorised PPO trainer (:mod:`workbench.agents.vectorised`)
and the vectorised TD3/SAC trainer (:mod:`workbench.agents.vectorised_offpolicy`). Their arguments'
checks, the one batched env of a group with SB3's per-env seeds, the global RNG states kept across SB3's
seeding, the per-agent episode records, and one :class:`AgentResult` per agent at the end."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import random
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal, Protocol

import numpy as np
import torch
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.vec_env import VecEnv

from workbench.agents.reward import with_training_reward
from workbench.config import WorkbenchConfig
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.envs import BatchedHybridEnv


def check_group(
    cycles_per_agent: Sequence[Sequence[Cycle]], seeds: Sequence[int], experts: Sequence[object] | None
) -> None:
    """One non-empty cycle list per seed, at least one seed, and one expert entry (or None) per seed."""
    if len(seeds) == 0 or len(cycles_per_agent) != len(seeds):
        raise ValueError(
            f"need one cycle list per seed and at least one seed, got {len(cycles_per_agent)} cycle "
            f"lists for {len(seeds)} seeds"
        )
    for k, cycles in enumerate(cycles_per_agent):
        if len(cycles) == 0:
            raise ValueError(f"agent {k} (seed {seeds[k]}) has no cycles")
    if experts is not None and len(experts) != len(seeds):
        raise ValueError(
            f"experts: need one entry (or None) per seed, got {len(experts)} for {len(seeds)} seeds"
        )


def group_env(
    cfg: WorkbenchConfig, cycles_per_agent: Sequence[Sequence[Cycle]], seeds: Sequence[int]
) -> tuple[BatchedHybridEnv, VecEnv]:
    """The group's one batched env (``cfg.ppo.n_envs`` envs per agent, agent-major) and it with the
    training reward. SB3's ``VecEnv.seed(seed)`` gives env i ``seed + i``; here per agent, through the
    same attribute."""
    n_envs = cfg.ppo.n_envs
    env = BatchedHybridEnv([list(c) for c in cycles_per_agent for _ in range(n_envs)], cfg.env)
    env_seeds: list[int | None] = [int(s) + i for s in seeds for i in range(n_envs)]
    env._seeds = env_seeds
    return env, with_training_reward(env, cfg.ppo)


@contextlib.contextmanager
def global_rng_kept() -> Iterator[None]:
    """Restore the caller's global RNG states (python, numpy, torch) after the block: SB3's seeding of
    each agent's model resets them."""
    saved = (random.getstate(), np.random.get_state(), torch.get_rng_state())
    try:
        yield
    finally:
        random.setstate(saved[0])
        np.random.set_state(saved[1])
        torch.set_rng_state(saved[2])


@dataclasses.dataclass(frozen=True)
class AgentResult:
    """What one agent of a group produced.

    ``model`` is the trained agent as a standard SB3 ``PPO`` (``TD3`` or ``SAC`` from
    :mod:`workbench.agents.vectorised_offpolicy`) and ``model_path`` its saved zip (with
    ``save_dir``); both None for a FAILED agent, whose ``failure_reason`` says what diverged.
    Episodes are listed in the order they ended, each with the agent's env steps (over its
    ``n_envs`` envs) at its end, for learning curves. ``last_losses`` holds the last update's values
    under SB3's ``train/*`` names without the prefix. ``timesteps`` are the env steps the agent
    learned from (when an episode budget stops SB3, its ``num_timesteps`` also counts the one step
    of the rollout it then abandons).
    """

    seed: int
    status: Literal["FINISHED", "FAILED"]
    failure_reason: str | None
    model: PPO | SAC | TD3 | None
    model_path: Path | None
    timesteps: int
    episode_rewards: list[float]
    episode_end_timesteps: list[int]
    episode_end_wall_s: list[float]
    episode_fuel_g: list[float]
    episode_final_soc: list[float]
    episode_cycle_ids: list[str]
    last_losses: dict[str, float]


class AgentRecord(Protocol):
    """What :func:`group_results` reads of one agent's bookkeeping (PPO's or the off-policy trainer's)."""

    @property
    def seed(self) -> int: ...
    @property
    def model(self) -> PPO | SAC | TD3: ...
    @property
    def running(self) -> bool: ...
    @property
    def failure(self) -> str | None: ...
    @property
    def timesteps(self) -> int: ...
    @property
    def rewards(self) -> list[float]: ...
    @property
    def end_timesteps(self) -> list[int]: ...
    @property
    def end_wall_s(self) -> list[float]: ...
    @property
    def fuel_g(self) -> list[float]: ...
    @property
    def final_soc(self) -> list[float]: ...
    @property
    def cycle_ids(self) -> list[str]: ...
    @property
    def last_losses(self) -> dict[str, float]: ...


def record_episode(agent: AgentRecord, info: Mapping[str, Any], now_s: float) -> None:
    """Append the episode that ``info`` (a Monitor's ``info["episode"]``) ended to ``agent``'s records."""
    agent.rewards.append(float(info["episode"]["r"]))
    agent.end_timesteps.append(agent.timesteps)
    agent.end_wall_s.append(now_s)
    agent.fuel_g.append(float(info.get("episode_fuel_g", math.nan)))
    agent.final_soc.append(float(info.get("episode_final_soc", math.nan)))
    agent.cycle_ids.append(str(info.get("episode_cycle_id", "")))


def group_results(
    agents: Sequence[AgentRecord], max_episodes: int | None, save_dir: str | Path | None
) -> list[AgentResult]:
    """One :class:`AgentResult` per agent of a finished group, episodes capped at ``max_episodes``;
    FINISHED models saved to ``save_dir`` (``agent<k>-seed<seed>.zip``) if given."""
    out = []
    for k, agent in enumerate(agents):
        if agent.running:
            raise RuntimeError(f"agent {k} is still training: call learn() first")
        failed = agent.failure is not None
        path: Path | None = None
        if not failed and save_dir is not None:
            path = Path(save_dir) / f"agent{k}-seed{agent.seed}.zip"
            path.parent.mkdir(parents=True, exist_ok=True)
            agent.model.save(path)
        n = max_episodes if max_episodes is not None else len(agent.rewards)
        out.append(
            AgentResult(
                seed=agent.seed,
                status="FAILED" if failed else "FINISHED",
                failure_reason=agent.failure,
                model=None if failed else agent.model,
                model_path=path,
                timesteps=agent.timesteps,
                episode_rewards=agent.rewards[:n],
                episode_end_timesteps=agent.end_timesteps[:n],
                episode_end_wall_s=agent.end_wall_s[:n],
                episode_fuel_g=agent.fuel_g[:n],
                episode_final_soc=agent.final_soc[:n],
                episode_cycle_ids=agent.cycle_ids[:n],
                last_losses=dict(agent.last_losses),
            )
        )
    return out


def resolve_cycles(
    cfg: WorkbenchConfig, cycles_per_agent: Sequence[Sequence[Cycle | str]]
) -> list[list[Cycle]]:
    """Each agent's cycles as :class:`Cycle` objects: ids of ``cfg.data.dataset`` are loaded once each."""
    loaded: dict[str, Cycle] = {}

    def resolve(ref: Cycle | str) -> Cycle:
        if isinstance(ref, Cycle):
            return ref
        if ref not in loaded:
            loaded[ref] = load_cycle(ref, cfg.data.dataset)
        return loaded[ref]

    return [[resolve(r) for r in refs] for refs in cycles_per_agent]
