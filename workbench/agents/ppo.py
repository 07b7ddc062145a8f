"""The SB3 PPO model of the energy-management agent: built from ``cfg.ppo``, initialised from an expert.

:func:`build_model` makes the seeded PPO the agents train (one implementation for experts, students and
runs from scratch), :func:`init_from_expert` is the transfer of section 3.3 through SB3's own
``policy.load_state_dict``, and :func:`probe_observations` is the fixed observation grid whose actions
fingerprint a saved model. See :mod:`workbench.agents` for the API and the MLflow conventions.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Literal, TypeVar

import numpy as np
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.vec_env import VecEnv

from workbench.config import PPOConfig


def _activation(name: str) -> type[torch.nn.Module]:
    return {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[name]


M = TypeVar("M", bound=PPO)


def build_model(ppo: PPOConfig, env: VecEnv, seed: int) -> PPO:
    """A fresh SB3 PPO with ``ppo``'s hyperparameters on ``env`` (CPU, one torch thread, seeded).

    The optimizer is SB3's default, Adam with ``eps=1e-5``, in torch's fused CPU implementation: the
    same algorithm in one kernel instead of a Python loop over tensors, about 25 % faster updates.
    """
    return build_ppo(PPO, ppo, env, seed)


def build_ppo(
    cls: type[M],
    ppo: PPOConfig,
    env: VecEnv,
    seed: int,
    policy: type[ActorCriticPolicy] | str = "MlpPolicy",
    policy_kwargs: Mapping[str, Any] | None = None,
) -> M:
    """:func:`build_model` as an instance of ``cls`` (PPO or a subclass) with ``policy`` (an
    ``ActorCriticPolicy`` class) and more ``policy_kwargs`` (the fine-tuning of
    :mod:`workbench.agents.guided`)."""
    torch.set_num_threads(1)
    arch = list(ppo.net_arch)
    return cls(
        policy,
        env,
        learning_rate=ppo.learning_rate,
        n_steps=ppo.n_steps,
        batch_size=ppo.batch_size,
        n_epochs=ppo.n_epochs,
        gamma=ppo.gamma,
        gae_lambda=ppo.gae_lambda,
        clip_range=ppo.clip_range,
        ent_coef=ppo.ent_coef,
        vf_coef=ppo.vf_coef,
        max_grad_norm=ppo.max_grad_norm,
        policy_kwargs={
            "net_arch": {"pi": arch, "vf": arch},
            "activation_fn": _activation(ppo.activation),
            "log_std_init": ppo.log_std_init,
            "optimizer_kwargs": {"eps": 1e-5, "fused": True},
            **dict(policy_kwargs or {}),
        },
        seed=seed,
        device="cpu",
        verbose=0,
    )


def init_from_expert(student: PPO, expert: PPO, init: Literal["expert", "hidden"]) -> list[str]:
    """Copy the expert's parameters into ``student`` through SB3's API; returns the copied tensor names.

    ``init="expert"`` (the paper): every actor and critic tensor, ``policy.load_state_dict`` strict, so an
    architecture mismatch is an error. ``init="hidden"``: only the hidden layers (``mlp_extractor.*``),
    ``policy.load_state_dict(strict=False)`` checked to have missed nothing else; the action and value
    heads and ``log_std`` stay freshly initialised. Either way the student's Adam optimizer keeps its
    fresh, empty state (the expert's moment estimates belong to another data distribution), so
    optimisation restarts.
    """
    state = expert.policy.state_dict()
    if init == "expert":
        student.policy.load_state_dict(state, strict=True)
        return sorted(state)
    hidden = {k: v for k, v in state.items() if k.startswith("mlp_extractor.")}
    result = student.policy.load_state_dict(hidden, strict=False)
    missed = [k for k in result.missing_keys if k.startswith("mlp_extractor.")]
    if missed or result.unexpected_keys or not hidden:
        raise ValueError(
            f"hidden-layer transfer failed: student lacks {list(result.unexpected_keys)}, "
            f"expert lacks {missed}; expert and student need the same net_arch"
        )
    return sorted(hidden)


def probe_observations(n_features: int = 3) -> np.ndarray[Any, np.dtype[np.float32]]:
    """A fixed grid of normalised observations to fingerprint a policy: speed x acceleration x SOC, and
    for a wider observation (``env.power_history_s > 0``: the power history) each further column at -0.5
    and 0.5, so the fingerprint sees that column too. The 3-column grid is the same for every width."""
    if n_features < 3:
        raise ValueError(f"a policy observation has at least 3 features, got {n_features}")
    grid = np.array(np.meshgrid([-1.0, -0.5, 0.0, 0.5], [-0.4, 0.0, 0.4], [-0.2, 0.3, 0.8]))
    rows = grid.reshape(3, -1).T
    for _ in range(n_features - 3):  # every row so far with the new column at -0.5, then at 0.5
        rows = np.vstack([np.column_stack([rows, np.full(len(rows), v)]) for v in (-0.5, 0.5)])
    return rows.astype(np.float32)
