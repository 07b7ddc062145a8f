"""The reward PPO learns from: eq. (7) plus an optional charge credit, scaled (:class:`TrainingReward`).

A floor below :mod:`workbench.agents.training` and :mod:`workbench.agents.vectorised`, which both wrap
their training env with :func:`with_training_reward` (one wrapper rule for both trainers).
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from workbench.config import PPOConfig
from workbench.envs import BatchedHybridEnv


class TrainingReward(VecEnvWrapper):
    """The reward PPO learns from: ``(r + F) * scale``; observations and infos untouched.

    ``r`` is the env's eq. (7) reward and ``F`` the charge credit of ``cfg.ppo.charge_shaping``
    (:class:`~workbench.config.PPOConfig`), with ``k = charge_value_g_per_soc``:

    * ``"potential"``: ``F = gamma * Phi(s') - Phi(s)``, ``Phi(s) = k * SOC`` (Ng, Harada and Russell
      1999). After an episode's last step ``Phi(s') = 0``: the env ends every episode at the cycle's end
      as a termination (``TimeLimit.truncated`` is False), so SB3 does not bootstrap past it and the
      return PPO estimates is the finite sum up to there. With ``Phi = 0`` at the end the shaped return
      from any state ``s_t`` is eq. (7)'s minus ``Phi(s_t)`` (the sum telescopes), a term the actions
      cannot change, so every policy ranks as under eq. (7). The last step pays ``-k * SOC_{T-1}``.
    * ``"difference"``: ``F = k * dSOC`` (:attr:`BatchedHybridEnv.last_soc_change`): over an episode
      ``k * (SOC_T - SOC_0)`` undiscounted, but under ``gamma < 1`` it pays about ``(1 - gamma) / gamma *
      k * SOC`` per step for holding charge, which changes the optimum. Kept to reproduce runs stored with it.

    The episode infos (``episode["r"]``, fuel, final SOC) keep the env's unshaped, unscaled eq. (7), so
    the recorded learning curves and every evaluation are in the paper's units.
    """

    def __init__(
        self,
        venv: BatchedHybridEnv,
        scale: float,
        charge_value_g_per_soc: float,
        charge_shaping: Literal["potential", "difference"],
        gamma: float,
    ) -> None:
        super().__init__(venv)
        self.env = venv
        self.scale = scale
        self.charge_value_g_per_soc = charge_value_g_per_soc
        self.charge_shaping = charge_shaping
        self.gamma = gamma
        self._soc = venv.soc  # SOC_t of each env's current step, for Phi(s)

    def reset(self) -> Any:
        obs = self.venv.reset()
        self._soc = self.env.soc
        return obs

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        k = self.charge_value_g_per_soc
        if k != 0.0:
            if self.charge_shaping == "difference":
                credit = k * self.env.last_soc_change
            else:  # after a done step the env has reset: its SOC is the next episode's initial SOC
                next_soc = self.env.soc
                phi_next = np.where(dones, 0.0, k * next_soc)  # Phi = 0 past the episode's end
                credit = self.gamma * phi_next - k * self._soc
            rewards = (rewards + credit).astype(np.float32)
        self._soc = self.env.soc
        return obs, rewards * np.float32(self.scale), dones, infos


def with_training_reward(env: BatchedHybridEnv, ppo: PPOConfig) -> VecEnv:
    """``env`` in :class:`TrainingReward` when ``ppo`` scales or shapes the reward, else ``env`` itself."""
    if ppo.reward_scale != 1.0 or ppo.charge_value_g_per_soc != 0.0:
        return TrainingReward(
            env, ppo.reward_scale, ppo.charge_value_g_per_soc, ppo.charge_shaping, ppo.gamma
        )
    return env
