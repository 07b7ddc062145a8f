"""The learning algorithm of an agent, by ``cfg.agent.algo``: its SB3 class, building and expert init.

One dispatch for the training path and the loaders: :func:`build_agent` and :func:`init_agent_from_expert`
send PPO to :mod:`workbench.agents.ppo` (the paper) and SAC or TD3 to :mod:`workbench.agents.offpolicy`;
:data:`ALGORITHM_CLASSES` maps the name ``model/model.json`` records (``"algorithm"``) to the class
that loads its ``model.zip``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Literal

from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.vec_env import VecEnv

from workbench.agents.guided import GuidedPPO
from workbench.agents.offline import TD3BC
from workbench.agents.offpolicy import build_offpolicy_model, init_offpolicy_from_expert
from workbench.agents.ppo import build_model, init_from_expert
from workbench.agents.residual import ResidualPolicy
from workbench.config import WorkbenchConfig

Agent = PPO | SAC | TD3

# model.json's "algorithm" (the class name) -> the SB3 class; "agent.algo" is its lower-case name
# (GuidedPPO: PPO fine-tuned with the [guided] options, workbench.agents.guided)
# (TD3BC: TD3 after an offline phase on the DP demonstrations, workbench.agents.offline)
ALGORITHM_CLASSES: Mapping[str, type[Agent]] = {
    "PPO": PPO,
    "GuidedPPO": GuidedPPO,
    "SAC": SAC,
    "TD3": TD3,
    "TD3BC": TD3BC,
}


def algorithm_class(name: str) -> type[Agent]:
    """The SB3 class of an ``"algorithm"`` name of ``model/model.json`` (``PPO``, ``SAC``, ``TD3``)."""
    try:
        return ALGORITHM_CLASSES[name]
    except KeyError:
        known = ", ".join(ALGORITHM_CLASSES)
        raise ValueError(f"model.json algorithm {name!r} is not one of {known}") from None


def build_agent(cfg: WorkbenchConfig, env: VecEnv, seed: int) -> Agent:
    """A fresh, seeded agent of ``cfg.agent.algo`` on ``env`` (see the two builders; the DP clone's
    policy is a PPO policy)."""
    if cfg.agent.algo in ("ppo", "dp-clone"):
        return build_model(cfg.ppo, env, seed)
    return build_offpolicy_model(cfg, env, seed)


def init_agent_from_expert(student: Agent, expert: Agent, init: Literal["expert", "hidden"]) -> list[str]:
    """Section 3.3's transfer for any algorithm: the expert's parameters into ``student`` (``init``
    expert: all of them; hidden: the hidden layers), fresh optimizer state; returns the copied names."""
    if isinstance(student, PPO) and isinstance(expert, PPO):
        if isinstance(expert.policy, ResidualPolicy) and not isinstance(student.policy, ResidualPolicy):
            raise ValueError(
                "a residual expert (guided.residual = true) cannot initialise a student: the student is a "
                "plain PPO policy and the expert's correction has no place in it; transfer from an expert "
                "without guided.residual"
            )
        return init_from_expert(student, expert, init)
    if isinstance(student, SAC | TD3) and isinstance(expert, SAC | TD3):
        return init_offpolicy_from_expert(student, expert, init)
    raise ValueError(
        f"a {type(expert).__name__} expert cannot initialise a {type(student).__name__} student; "
        "train the student with the expert's agent.algo"
    )
