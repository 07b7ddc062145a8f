"""TD3+BC from the DP demonstrations, then TD3 online: ``offline.method = "td3bc"`` (not in the paper).

Why: the DP clone (:mod:`workbench.agents.pretrain`) copies DP but cannot improve on it, and PPO after
the clone unlearns it (``docs/guides/fine-tuning.md``). An off-policy learner can learn its critic from
the demonstrations themselves before it acts, so the first online updates follow a critic that already
values DP's choices.

What is learned from. The DP optimum of every source cycle from each initial SOC of
``clone.initial_socs`` (the clone's demonstrations, :func:`~workbench.agents.pretrain.dp_rollout`),
stepped open loop through the training env (:class:`~workbench.agents.reward.TrainingReward` on the
batched env, as online): transitions ``(obs, a_dp, r, next_obs, done)`` in the env's normalised
observation and action spaces, ``r`` the training reward online TD3 sees, ``done`` at a cycle's last step
(a terminal, as the env's auto-reset says online; the stored next observation there is the last one,
never read: the target is masked).

The offline phase (:meth:`TD3BC.learn_offline`): ``offline.offline_steps`` gradient steps of TD3 on
minibatches of the demonstrations (``offpolicy.batch_size``), the critic as TD3's (clipped double Q,
target smoothing), the actor every ``offpolicy.policy_delay`` steps with TD3+BC's loss (Fujimoto and
Gu, 2021, :func:`td3bc_actor_loss`) ``-lambda mean Q(s, pi(s)) + mean (pi(s) - a_dp)^2``, ``lambda =
offline.alpha / mean |Q(s, pi(s))|`` detached. Then online (:meth:`TD3BC.train`), SB3's TD3 for the run's
budget; with ``offline.online_bc_weight > 0`` the actor loss keeps the BC term on a minibatch of the
demonstrations, weighted ``online_bc_weight x`` the remaining progress; with
``offline.keep_demonstrations`` the demonstrations are in the replay buffer from the start.

Only an expert learns offline (its own source cycles, as ``ppo.pretrain = "dp-bc"``); a student starts
from its expert and trains TD3 online. The model is an SB3 TD3 (:class:`TD3BC`, saved without its
demonstrations), so evaluation, transfer and export load it as any TD3.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.utils import polyak_update
from torch.nn import functional

from workbench.agents.pretrain import dp_rollout
from workbench.config import ConfigError, OfflineConfig, WorkbenchConfig
from workbench.cycles import Cycle

FloatArray = npt.NDArray[np.float32]
Agent = PPO | SAC | TD3  # workbench.agents.algorithms.Agent (which imports this module)


@dataclasses.dataclass(frozen=True)
class Transitions:
    """Demonstration transitions, one row per step: ``observations`` and ``next_observations`` (n,
    obs_dim), ``actions`` (n, 1) the DP's in the action box, ``rewards`` and ``dones`` (n,)."""

    observations: FloatArray
    actions: FloatArray
    rewards: FloatArray
    next_observations: FloatArray
    dones: FloatArray

    @property
    def n_samples(self) -> int:
        return int(self.actions.shape[0])

    def tensors(self) -> dict[str, torch.Tensor]:
        """The rows as CPU tensors, rewards and dones as columns (SB3's replay sample shapes)."""
        return {
            "observations": torch.as_tensor(self.observations),
            "actions": torch.as_tensor(self.actions),
            "rewards": torch.as_tensor(self.rewards).reshape(-1, 1),
            "next_observations": torch.as_tensor(self.next_observations),
            "dones": torch.as_tensor(self.dones).reshape(-1, 1),
        }


def dp_transitions(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> Transitions:
    """The DP demonstrations of ``cycles`` from each of ``cfg.clone.initial_socs`` as transitions (module
    docstring); SOC by SOC, cycles in order within each."""
    if not cycles:
        raise ValueError("td3bc needs at least one source cycle")
    parts: list[tuple[FloatArray, ...]] = []
    for soc in cfg.clone.initial_socs:
        roll = dp_rollout(cycles, cfg, soc)
        for i, cycle in enumerate(roll.cycles):
            length = cycle.duration_s
            obs = roll.observations[:length, i]
            done = np.zeros(length, dtype=np.float32)
            done[-1] = 1.0
            parts.append(
                (
                    obs,
                    roll.actions[:length, i, None].astype(np.float32),
                    roll.rewards[:length, i].astype(np.float32),
                    np.concatenate([obs[1:], obs[-1:]]),
                    done,
                )
            )
    columns = [np.concatenate([p[k] for p in parts]) for k in range(5)]
    return Transitions(*columns)


def td3bc_actor_loss(
    q_values: torch.Tensor,
    actions: torch.Tensor,
    dp_actions: torch.Tensor,
    alpha: float,
    bc_weight: float = 1.0,
) -> tuple[torch.Tensor, float, float]:
    """TD3+BC's actor loss ``-lambda mean(Q) + bc_weight mean((pi - a_dp)^2)`` of the critic's ``q_values``
    (n, 1) at the actor's ``actions`` (n, act_dim), with ``lambda = alpha / mean |Q|`` treated as a
    constant (no gradient through it); returns the loss, lambda and the BC term's value."""
    lam = alpha / float(q_values.abs().mean().detach().clamp_min(1e-8))
    bc = torch.mean((actions - dp_actions) ** 2)
    return -lam * q_values.mean() + bc_weight * bc, lam, float(bc.detach())


@dataclasses.dataclass(frozen=True)
class OfflineStats:
    """The offline phase: the last tenth of its steps' mean critic and actor losses, the fit of the
    actor to the DP actions (RMSE over every demonstration), the mean Q of its actions, lambda, rows,
    steps and wall-clock (transitions and updates)."""

    critic_loss: float
    actor_loss: float
    action_rmse: float
    q_mean: float
    lam: float
    samples: int
    steps: int
    wall_s: float

    def metrics(self) -> dict[str, float]:
        """The MLflow metrics of the offline phase (``offline/*``)."""
        return {f"offline/{k}": float(v) for k, v in dataclasses.asdict(self).items()}


class TD3BC(TD3):
    """SB3's TD3 with an offline phase on demonstrations and an optional online BC term (module
    docstring). The demonstrations are training state: not saved, absent after loading (then it trains
    as TD3)."""

    demonstrations: dict[str, torch.Tensor] | None = None
    td3bc_alpha: float = 2.5
    online_bc_weight: float = 0.0

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "demonstrations"]

    def set_demonstrations(self, demos: Transitions, offline: OfflineConfig) -> None:
        """Learn from ``demos`` with the ``offline`` options; with ``keep_demonstrations`` they are also
        written into the replay buffer (:func:`fill_replay_buffer`)."""
        self.demonstrations = demos.tensors()
        self.td3bc_alpha = offline.alpha
        self.online_bc_weight = offline.online_bc_weight
        if offline.keep_demonstrations:
            fill_replay_buffer(self, demos)

    def _sample_demonstrations(self, batch_size: int, rng: torch.Generator | None) -> dict[str, torch.Tensor]:
        assert self.demonstrations is not None
        n = self.demonstrations["actions"].shape[0]
        idx = torch.randint(0, n, (batch_size,), generator=rng)
        return {k: v[idx] for k, v in self.demonstrations.items()}

    def _critic_step(self, batch: Any) -> float:
        """One TD3 critic update on ``batch`` (a replay sample or a demonstration minibatch: fields
        observations, actions, rewards, next_observations, dones); SB3's TD3 arithmetic."""
        with torch.no_grad():
            noise = batch["actions"].clone().normal_(0, self.target_policy_noise)
            noise = noise.clamp(-self.target_noise_clip, self.target_noise_clip)
            next_actions = (self.actor_target(batch["next_observations"]) + noise).clamp(-1, 1)
            next_q = torch.cat(self.critic_target(batch["next_observations"], next_actions), dim=1)
            next_q, _ = torch.min(next_q, dim=1, keepdim=True)
            target_q = batch["rewards"] + (1 - batch["dones"]) * self.gamma * next_q
        current = self.critic(batch["observations"], batch["actions"])
        critic_loss = sum(functional.mse_loss(q, target_q) for q in current)
        assert isinstance(critic_loss, torch.Tensor)
        self.critic.optimizer.zero_grad()
        critic_loss.backward()  # type: ignore[no-untyped-call]
        self.critic.optimizer.step()
        return float(critic_loss.detach())

    def _actor_step(
        self, obs: torch.Tensor, bc_obs: torch.Tensor, bc_actions: torch.Tensor, bc_weight: float
    ) -> tuple[float, float, float]:
        """One actor update with :func:`td3bc_actor_loss` (Q term on ``obs``, BC term on ``bc_obs``),
        then the Polyak updates of both targets; returns (loss, lambda, BC term)."""
        actions = self.actor(obs)
        q_values = self.critic.q1_forward(obs, actions)
        if bc_obs is obs:
            loss, lam, bc = td3bc_actor_loss(q_values, actions, bc_actions, self.td3bc_alpha, bc_weight)
        else:  # the Q term on obs, the BC term on other rows: the same loss, its two means on two batches
            q_term, lam, _ = td3bc_actor_loss(q_values, actions, actions.detach(), self.td3bc_alpha, 0.0)
            bc_term = torch.mean((self.actor(bc_obs) - bc_actions) ** 2)
            loss, bc = q_term + bc_weight * bc_term, float(bc_term.detach())
        self.actor.optimizer.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        self.actor.optimizer.step()
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
        polyak_update(self.actor.parameters(), self.actor_target.parameters(), self.tau)
        return float(loss.detach()), lam, bc

    def learn_offline(self, steps: int, seed: int) -> OfflineStats:
        """The offline phase: ``steps`` gradient steps on the demonstrations (module docstring); the
        minibatches drawn from a generator of ``seed``. The step count does not enter SB3's timesteps."""
        if self.demonstrations is None:
            raise ValueError("TD3BC.learn_offline needs demonstrations (set_demonstrations)")
        t0 = time.perf_counter()
        rng = torch.Generator().manual_seed(seed)
        self.policy.set_training_mode(True)
        critic_losses, actor_losses, lam = [], [], 0.0
        for step in range(1, steps + 1):
            batch = self._sample_demonstrations(self.batch_size, rng)
            critic_losses.append(self._critic_step(batch))
            if step % self.policy_delay == 0:
                loss, lam, _ = self._actor_step(
                    batch["observations"], batch["observations"], batch["actions"], 1.0
                )
                actor_losses.append(loss)
        self.policy.set_training_mode(False)
        tail = max(1, steps // 10)
        with torch.no_grad():
            obs = self.demonstrations["observations"]
            pi = self.actor(obs)
            rmse = float(torch.sqrt(torch.mean((pi - self.demonstrations["actions"]) ** 2)))
            q_mean = float(self.critic.q1_forward(obs, pi).mean())
        return OfflineStats(
            critic_loss=float(np.mean(critic_losses[-tail:])) if critic_losses else float("nan"),
            actor_loss=float(np.mean(actor_losses[-max(1, len(actor_losses) // 10) :]))
            if actor_losses
            else float("nan"),
            action_rmse=rmse,
            q_mean=q_mean,
            lam=lam,
            samples=int(obs.shape[0]),
            steps=steps,
            wall_s=time.perf_counter() - t0,
        )

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """SB3's TD3 update, or with demonstrations and ``online_bc_weight > 0`` the TD3+BC update: critic
        as TD3's on the replay sample, actor with the BC term on a demonstration minibatch, its weight
        annealed with the remaining progress."""
        weight = self.online_bc_weight * self._current_progress_remaining
        if self.demonstrations is None or weight <= 0.0:
            super().train(gradient_steps, batch_size)
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer])
        critic_losses, actor_losses, bc_losses = [], [], []
        for _ in range(gradient_steps):
            self._n_updates += 1
            sample = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            batch = {
                "observations": sample.observations,
                "actions": sample.actions,
                "rewards": sample.rewards,
                "next_observations": sample.next_observations,
                "dones": sample.dones,
            }
            critic_losses.append(self._critic_step(batch))
            if self._n_updates % self.policy_delay == 0:
                demo = self._sample_demonstrations(batch_size, None)
                loss, _, bc = self._actor_step(
                    batch["observations"], demo["observations"], demo["actions"], weight
                )
                actor_losses.append(loss)
                bc_losses.append(bc)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/critic_loss", np.mean(critic_losses))
        self.logger.record("train/bc_weight", weight)
        if actor_losses:
            self.logger.record("train/actor_loss", np.mean(actor_losses))
            self.logger.record("train/bc_loss", np.mean(bc_losses))


def fill_replay_buffer(model: TD3, demos: Transitions) -> None:
    """Write ``demos`` into ``model``'s empty replay buffer as its first rows (``n_envs`` rows per buffer
    position, the last ``n % n_envs`` rows left out); a :class:`ConfigError` when they do not fit."""
    buffer = model.replay_buffer
    assert buffer is not None
    n_envs = buffer.n_envs
    positions = demos.n_samples // n_envs
    if positions > buffer.buffer_size:
        raise ConfigError(
            f"offpolicy.buffer_size: {buffer.buffer_size * n_envs} transitions cannot hold the "
            f"{demos.n_samples} demonstrations offline.keep_demonstrations = true keeps; raise it or set "
            "offline.keep_demonstrations = false"
        )
    if buffer.pos or buffer.full:
        raise ValueError("the demonstrations go into an empty replay buffer")
    rows = positions * n_envs

    def shaped(values: npt.NDArray[Any], like: npt.NDArray[Any]) -> npt.NDArray[Any]:
        return values[:rows].reshape((positions, n_envs, *like.shape[2:]))

    buffer.observations[:positions] = shaped(demos.observations, buffer.observations)
    buffer.next_observations[:positions] = shaped(demos.next_observations, buffer.next_observations)
    buffer.actions[:positions] = shaped(demos.actions, buffer.actions)
    buffer.rewards[:positions] = shaped(demos.rewards, buffer.rewards)
    buffer.dones[:positions] = shaped(demos.dones, buffer.dones)
    buffer.timeouts[:positions] = 0.0
    buffer.pos = positions % buffer.buffer_size
    buffer.full = positions == buffer.buffer_size


def offline_start(model: Agent, cycles: Sequence[Cycle], cfg: WorkbenchConfig, seed: int) -> OfflineStats:
    """``offline.method = "td3bc"`` on ``model`` (a fresh :class:`TD3BC` of ``cfg``): the DP transitions of
    ``cycles``, set as its demonstrations, then the offline phase with ``seed``."""
    if not isinstance(model, TD3BC):
        raise ValueError(f"offline.method = 'td3bc' trains a TD3BC model, got {type(model).__name__}")
    t0 = time.perf_counter()
    model.set_demonstrations(dp_transitions(cycles, cfg), cfg.offline)
    stats = model.learn_offline(cfg.offline.offline_steps, seed)
    return dataclasses.replace(stats, wall_s=time.perf_counter() - t0)
