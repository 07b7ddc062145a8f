"""What a group of agents trained at once hands back: one :class:`AgentResult` per agent, built from
the trainers' per-agent bookkeeping, shared by the vectorised PPO trainer
(:mod:`workbench.agents.vectorised`) and the vectorised TD3/SAC trainer
(:mod:`workbench.agents.vectorised_offpolicy`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Literal, Protocol

from stable_baselines3 import PPO, SAC, TD3

from workbench.config import WorkbenchConfig
from workbench.cycles import Cycle
from workbench.data import load_cycle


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
