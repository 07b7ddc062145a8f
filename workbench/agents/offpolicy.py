"""The SB3 SAC and TD3 models of the energy-management agent: built from ``cfg``, initialised from an expert.

Not in the paper: the off-policy learners beside its PPO (:mod:`workbench.agents.ppo`).
:func:`build_offpolicy_model` makes the seeded SAC or TD3 with ``cfg.offpolicy`` and the ``cfg.ppo``
fields that mean the same for them (:class:`~workbench.config.AgentConfig` lists which);
:func:`init_offpolicy_from_expert` is section 3.3's transfer for them, through SB3's own
``policy.load_state_dict`` as for PPO.

The layers, for ``net_arch`` of ``n`` hidden layers (SB3's ``MlpPolicy`` of each algorithm): SAC's
``actor.latent_pi`` (hidden) with the heads ``actor.mu`` and ``actor.log_std`` (the std is an output of the
actor, not a free parameter as in PPO), and its critics ``critic.qf<i>`` and their targets
``critic_target.qf<i>``, ``Sequential`` stacks whose linear layers ``0, 2, ..., 2n - 2`` are hidden and
``2n`` is the Q head. TD3's actor and its target ``actor.mu`` / ``actor_target.mu`` are such stacks too
(hidden layers, the action head at ``2n``, then a tanh), its critics as SAC's.
"""

from __future__ import annotations

import re
from typing import Literal

import numpy as np
import torch
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.vec_env import VecEnv

from workbench.agents.offline import TD3BC
from workbench.config import WorkbenchConfig

OffPolicyModel = SAC | TD3

_ACTIVATIONS: dict[str, type[torch.nn.Module]] = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}
# A parameter of a Sequential stack (an actor's or a critic's, or its target's) and its layer index.
_STACK = re.compile(r"^(?:actor|actor_target)\.mu\.(\d+)\.|^(?:critic|critic_target)\.qf\d+\.(\d+)\.")


def build_offpolicy_model(cfg: WorkbenchConfig, env: VecEnv, seed: int) -> OffPolicyModel:
    """A fresh SB3 SAC or TD3 (``cfg.agent.algo``) on ``env`` (CPU, one torch thread, seeded).

    ``learning_rate``, ``gamma``, ``net_arch`` (the actor's and each critic's hidden layers) and
    ``activation`` come from ``cfg.ppo``, the rest from ``cfg.offpolicy``. Adam keeps SB3's defaults
    (``eps=1e-8``) in torch's fused CPU implementation, as :func:`workbench.agents.ppo.build_model`;
    SAC's entropy-coefficient optimizer is SB3's own. With ``offline.method = "td3bc"`` the TD3 is a
    :class:`~workbench.agents.offline.TD3BC` (TD3 with an offline phase, the same networks).
    """
    torch.set_num_threads(1)
    ppo, off = cfg.ppo, cfg.offpolicy
    arch = list(ppo.net_arch)
    policy_kwargs = {
        "net_arch": {"pi": arch, "qf": arch},
        "activation_fn": _ACTIVATIONS[ppo.activation],
        "optimizer_kwargs": {"fused": True},
    }
    common = {
        "learning_rate": ppo.learning_rate,
        "gamma": ppo.gamma,
        "buffer_size": off.buffer_size,
        "batch_size": off.batch_size,
        "tau": off.tau,
        "learning_starts": off.learning_starts,
        "train_freq": off.train_freq,
        "gradient_steps": off.gradient_steps,
        "policy_kwargs": policy_kwargs,
        "seed": seed,
        "device": "cpu",
        "verbose": 0,
    }
    if cfg.agent.algo == "sac":
        ent_coef = f"auto_{off.ent_coef_value!r}" if off.ent_coef == "auto" else off.ent_coef_value
        return SAC("MlpPolicy", env, ent_coef=ent_coef, **common)  # type: ignore[arg-type]
    if cfg.agent.algo == "td3":
        n_actions = int(np.prod(env.action_space.shape or (1,)))
        noise = None
        if off.action_noise_std > 0.0:
            noise = NormalActionNoise(np.zeros(n_actions), np.full(n_actions, off.action_noise_std))
        cls = TD3BC if cfg.offline.method == "td3bc" else TD3
        return cls(
            "MlpPolicy",
            env,
            action_noise=noise,
            policy_delay=off.policy_delay,
            target_policy_noise=off.target_policy_noise,
            target_noise_clip=off.target_noise_clip,
            **common,  # type: ignore[arg-type]
        )
    raise ValueError(f"agent.algo {cfg.agent.algo!r} is not an off-policy algorithm (sac, td3)")


def _hidden(key: str, n_hidden: int) -> bool:
    """Whether policy tensor ``key`` belongs to a hidden layer (see the module docstring)."""
    if key.startswith("actor.latent_pi."):
        return True
    match = _STACK.match(key)
    if match is None:
        return False
    index = int(match.group(1) or match.group(2))
    return index < 2 * n_hidden


def init_offpolicy_from_expert(
    student: OffPolicyModel, expert: OffPolicyModel, init: Literal["expert", "hidden"]
) -> list[str]:
    """Copy the expert's parameters into ``student`` through SB3's API; returns the copied names.

    ``init="expert"``: every actor, critic and target-network tensor, ``policy.load_state_dict``
    strict (an architecture mismatch is an error), and SAC's learned entropy coefficient
    (``log_ent_coef``, kept by SB3 outside any state dict, hence copied in place so that the student's
    fresh optimizer still holds it): the student starts where the expert ended, as PPO's student
    starts with the expert's ``log_std``. ``init="hidden"``: only the hidden layers of the actor, the
    critics and their targets (``load_state_dict(strict=False)``, checked to have missed none); every
    head, and SAC's entropy coefficient, stays fresh. Either way every optimizer of the student
    (actor, critic, SAC's entropy coefficient) keeps its fresh, empty state, and the replay buffer
    starts empty.
    """
    if isinstance(student, SAC) != isinstance(expert, SAC):  # a TD3BC is a TD3 (workbench.agents.offline)
        raise ValueError(
            f"a {type(expert).__name__} expert cannot initialise a {type(student).__name__} student; "
            "train the student with the expert's agent.algo"
        )
    state = expert.policy.state_dict()
    if init == "expert":
        student.policy.load_state_dict(state, strict=True)
        copied = sorted(state)
        if isinstance(student, SAC) and isinstance(expert, SAC):
            if (student.log_ent_coef is None) != (expert.log_ent_coef is None):
                raise ValueError("expert and student need the same offpolicy.ent_coef (auto or fixed)")
            if student.log_ent_coef is not None and expert.log_ent_coef is not None:
                with torch.no_grad():
                    student.log_ent_coef.copy_(expert.log_ent_coef)
                copied.append("log_ent_coef")
        return copied
    q_net = student.critic.q_networks[0]  # hidden layers and the Q head, all linear
    n_hidden = sum(isinstance(m, torch.nn.Linear) for m in q_net.modules()) - 1
    hidden = {k: v for k, v in state.items() if _hidden(k, n_hidden)}
    result = student.policy.load_state_dict(hidden, strict=False)
    missed = [k for k in result.missing_keys if _hidden(k, n_hidden)]
    if missed or result.unexpected_keys or not hidden:
        raise ValueError(
            f"hidden-layer transfer failed: student lacks {list(result.unexpected_keys)}, "
            f"expert lacks {missed}; expert and student need the same net_arch"
        )
    return sorted(hidden)
