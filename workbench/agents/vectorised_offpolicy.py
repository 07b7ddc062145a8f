"""Vectorised TD3 and SAC: K independent agents trained at once on stacked tensors, saved as SB3 models.

Why: SB3's TD3 and SAC take one gradient step of three small MLPs per env step (``train_freq = 1``),
and at 64x64 each step costs Python and dispatch overhead besides the arithmetic. Here the parameters
of K agents are stacked along a leading axis ``[K, ...]`` (the two critics ``[K, 2, ...]``,
:mod:`workbench.agents.stacked_offpolicy`): each gradient step is one batched forward and backward
(``torch.baddbmm``) and one Adam step for all K agents. One :class:`~workbench.envs.BatchedHybridEnv`
over ``K * n_envs`` envs feeds them: agent ``k`` owns envs ``k * n_envs`` to ``(k + 1) * n_envs - 1``.

Per agent, the algorithm is SB3's ``TD3`` or ``SAC`` as
:func:`~workbench.agents.offpolicy.build_offpolicy_model` configures it (stable-baselines3 2.x):

* networks: TD3's actor ``mu`` (``net_arch``, ``activation``, a linear head, tanh) and its target;
  SAC's actor ``latent_pi`` with the heads ``mu`` and ``log_std`` (clamped to [-20, 2]), a Gaussian
  squashed by tanh; two critics ``qf0``, ``qf1`` on ``[obs, action]`` and their targets. The initial
  parameters are copied from the SB3 model built with the agent's seed (optionally after
  :func:`~workbench.agents.offpolicy.init_offpolicy_from_expert`).
* acting: below ``learning_starts`` env steps the action space's uniform samples, then the actor
  (SAC: a sample); then SB3's ``scale_action``, for TD3 the Gaussian exploration noise
  (``action_noise_std``) and the clip to [-1, 1], and ``unscale_action`` for the env. The replay
  buffer (``buffer_size // n_envs`` rows of ``n_envs`` transitions) stores the scaled action, the
  terminal observation as next observation of a finished episode, and ``done * (1 - timeout)``.
* update: after every ``train_freq`` steps of each env, once past ``learning_starts``,
  ``gradient_steps`` (-1: the env steps just collected) steps of minibatch ``batch_size``. TD3: the
  clipped double-Q target with target policy smoothing, the sum of the two critics' MSE, and every
  ``policy_delay``-th step the actor loss ``-Q1(s, mu(s))`` and the Polyak updates (``tau``). SAC:
  the entropy coefficient (``ent_coef`` auto: its log learned towards the target entropy
  ``-action_dim``), half the critics' MSE to the soft double-Q target, the actor loss
  ``alpha log pi - min Q``, the critics' Polyak update. Adam is SB3's (``eps = 1e-8``, fused for the
  networks), element-wise, so one Adam over the stacked tensors is K independent ones.
* randomness: agent ``k``'s env ``i`` is seeded ``seed_k + i``. SB3 draws TD3's exploration noise and
  the minibatch indices from numpy's global generator after ``np.random.seed(seed)``, here
  ``np.random.RandomState(seed_k)`` in the same order; the warm-up actions from the action space
  seeded with ``seed_k`` (a copy of the model's); TD3's target policy noise and SAC's action samples
  from torch's generator in the state SB3's global one has after building the model. So agent ``k`` is
  the same agent trained alone, in any group, or by SB3 with the same seed, up to float rounding of
  batched against single matmuls and of the hidden layers' tanh (numpy's kernel,
  :mod:`workbench.agents.activations`). tests/test_agents_vectorised_offpolicy.py bounds that rounding.

Divergence per agent, as :class:`~workbench.agents.callbacks.DivergenceGuard` checks it: a
non-finite action or reward at a step, or a non-finite loss after a gradient step (or parameter at the
end), marks that agent FAILED with the reason; its env actions become 0 and nothing mixes agents, so
the others train on (a stopped agent's slice is not frozen; its model was saved when it stopped).
Each agent's result is a standard SB3 ``TD3`` or ``SAC`` (its zip loads with ``TD3.load`` /
``SAC.load``): parameters through ``policy.load_state_dict``, the Adam moments into its optimizers,
SAC's learned entropy coefficient into ``log_ent_coef``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from stable_baselines3 import SAC, TD3

from workbench.agents.callbacks import raise_if_terminated
from workbench.agents.group_results import (
    AgentResult,
    check_group,
    global_rng_kept,
    group_env,
    group_results,
    record_episode,
    resolve_cycles,
)
from workbench.agents.offpolicy import build_offpolicy_model, init_offpolicy_from_expert
from workbench.agents.stacked_offpolicy import StackedOffPolicy, polyak
from workbench.agents.stacked_replay import StackedReplayBuffer
from workbench.config import WorkbenchConfig
from workbench.cycles import Cycle
from workbench.envs import BatchedHybridEnv

FloatArray = npt.NDArray[np.float32]
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # as torch.distributions.Normal.log_prob
# --- the trainer ----------------------------------------------------------------------------------


@dataclasses.dataclass
class _Agent:
    """Mutable bookkeeping of one agent while the group trains (its SB3 model and random streams)."""

    seed: int
    model: TD3 | SAC
    generator: torch.Generator  # target policy noise (SB3: torch's global generator)
    rng: np.random.RandomState  # exploration noise and minibatch indices (SB3: numpy's global one)
    action_space: gym.spaces.Box  # warm-up actions (SB3: the model's seeded action space)
    running: bool = True
    failure: str | None = None
    timesteps: int = 0
    rewards: list[float] = dataclasses.field(default_factory=list)
    end_timesteps: list[int] = dataclasses.field(default_factory=list)
    end_wall_s: list[float] = dataclasses.field(default_factory=list)
    fuel_g: list[float] = dataclasses.field(default_factory=list)
    final_soc: list[float] = dataclasses.field(default_factory=list)
    cycle_ids: list[str] = dataclasses.field(default_factory=list)
    last_losses: dict[str, float] = dataclasses.field(default_factory=dict)


class VectorisedOffPolicy:
    """K TD3 agents of one config trained as one batch; see the module docstring.

    ``cycles_per_agent[k]`` are the cycles agent ``k``'s envs draw episodes from and ``seeds[k]`` its
    seed; ``experts[k]`` (optional) initialises agent ``k`` as
    :func:`~workbench.agents.offpolicy.init_offpolicy_from_expert` does (``init``). Train with
    :meth:`learn` (once), then read :meth:`results`.
    """

    def __init__(
        self,
        cfg: WorkbenchConfig,
        cycles_per_agent: Sequence[Sequence[Cycle]],
        seeds: Sequence[int],
        *,
        experts: Sequence[TD3 | SAC | None] | None = None,
        init: Literal["expert", "hidden"] = "expert",
    ) -> None:
        if cfg.agent.algo not in ("td3", "sac"):
            raise ValueError(f"VectorisedOffPolicy trains agent.algo 'td3' or 'sac', got {cfg.agent.algo!r}")
        check_group(cycles_per_agent, seeds, experts)
        self.cfg = cfg
        off = cfg.offpolicy
        self.n_agents, self.n_envs = len(seeds), cfg.ppo.n_envs
        self._agents = self._build_agents(cfg, cycles_per_agent, seeds, experts, init)
        self.sac = cfg.agent.algo == "sac"
        states = [a.model.policy.state_dict() for a in self._agents]
        self.nets = StackedOffPolicy(states, cfg.ppo.activation)
        lr = cfg.ppo.learning_rate
        self.actor_optimizer = torch.optim.Adam(self.nets.actor_params(), lr=lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.nets.critic_params(), lr=lr, fused=True)
        # SAC's entropy coefficient: learned (log, [K, 1], SB3's own Adam) or fixed ([K, 1])
        self.log_ent_coef: torch.Tensor | None = None
        self.ent_coef_optimizer: torch.optim.Adam | None = None
        self._ent_coef = torch.ones(len(seeds), 1)
        self._target_entropy = -float(self.action_dim_of(self._agents[0].model))
        self._target_update_interval = 1
        models = [a.model for a in self._agents]
        if all(isinstance(m, SAC) for m in models):
            sac = [m for m in models if isinstance(m, SAC)]
            self._target_update_interval = sac[0].target_update_interval
            if sac[0].log_ent_coef is not None:
                logs = [m.log_ent_coef for m in sac if m.log_ent_coef is not None]
                self.log_ent_coef = torch.stack([t.detach() for t in logs]).clone().requires_grad_(True)
                self.ent_coef_optimizer = torch.optim.Adam([self.log_ent_coef], lr=lr)
            else:
                self._ent_coef = torch.full((len(seeds), 1), float(cfg.offpolicy.ent_coef_value))
        self.n_updates = 0  # SB3's _n_updates: gradient steps done

        env, self.env = group_env(cfg, cycles_per_agent, seeds)
        space = env.action_space
        assert isinstance(space, gym.spaces.Box)  # BatchedHybridEnv's actions are a Box
        self._low: FloatArray = np.asarray(space.low, dtype=np.float32)
        self._high: FloatArray = np.asarray(space.high, dtype=np.float32)
        self.obs_dim = int(np.prod(env.observation_space.shape or (1,)))
        self.action_dim = int(np.prod(space.shape))
        self._noise_mu = np.zeros((self.n_envs, self.action_dim))
        self._noise_sigma = np.full((self.n_envs, self.action_dim), off.action_noise_std)
        self._max_episodes: int | None = None
        self._any_failed = False
        self._obs: FloatArray = np.asarray(self.env.reset(), dtype=np.float32)

        self.buffer = StackedReplayBuffer(
            self.n_agents, off.buffer_size, self.n_envs, self.obs_dim, self.action_dim
        )
        self._t0 = time.perf_counter()  # episode end times count from here
        self.num_timesteps = 0  # env steps of each agent so far (SB3's num_timesteps)
        self.rollout_s = 0.0  # wall seconds spent acting and stepping the envs (the rest is updates)

    @staticmethod
    def action_dim_of(model: TD3 | SAC) -> int:
        return int(np.prod(model.action_space.shape or (1,)))

    @staticmethod
    def _build_agents(
        cfg: WorkbenchConfig,
        cycles_per_agent: Sequence[Sequence[Cycle]],
        seeds: Sequence[int],
        experts: Sequence[TD3 | SAC | None] | None,
        init: Literal["expert", "hidden"],
    ) -> list[_Agent]:
        """One SB3 TD3 or SAC per agent, built as SB3 would (seeded), and the random streams SB3 then uses.

        The caller's global RNG states (python, numpy, torch), which SB3's seeding resets, are restored.
        """
        with global_rng_kept():
            agents = []
            for k, seed in enumerate(seeds):
                spaces_env = BatchedHybridEnv.from_pool(list(cycles_per_agent[k]), cfg.ppo.n_envs, cfg.env)
                model = build_offpolicy_model(cfg, spaces_env, int(seed))
                assert isinstance(model, TD3 | SAC)  # cfg.agent.algo is td3 or sac
                action_space = copy.deepcopy(model.action_space)  # seeded with seed, nothing drawn yet
                assert isinstance(action_space, gym.spaces.Box)
                expert = experts[k] if experts is not None else None
                if expert is not None:
                    init_offpolicy_from_expert(model, expert, init)
                generator = torch.Generator()
                generator.set_state(torch.get_rng_state())
                rng = np.random.RandomState(int(seed))
                agents.append(_Agent(int(seed), model, generator, rng, action_space))
            return agents

    # ------------------------------------------------------------------ status

    @property
    def running(self) -> list[bool]:
        """Per agent: still training (not failed, not stopped by its episode budget)."""
        return [a.running for a in self._agents]

    def _fail(self, k: int, reason: str) -> None:
        agent = self._agents[k]
        if agent.running:
            agent.running = False
            agent.failure = reason
            self._any_failed = True

    def _finish(self, k: int) -> None:
        """Agent ``k`` is done: its parameters and Adam moments go into its SB3 model."""
        agent = self._agents[k]
        if not agent.running:
            return
        bad = self.nets.non_finite()[k]
        if bad is not None:
            self._fail(
                k, f"diverged: {bad} after {self.n_updates} gradient steps (timestep {agent.timesteps})"
            )
            return
        agent.running = False
        model = agent.model
        model.policy.load_state_dict(self.nets.state_dict(k), strict=True)
        model.num_timesteps = agent.timesteps
        model._n_updates = self.n_updates
        actor_moments = [(p, None) for p in self.nets.actor_params()]
        critic = self.nets.critic_params()
        critic_moments = [(critic[i], j) for i, j in self.nets.critic_optimizer_order()]
        for optim, mine, moments in (
            (model.actor.optimizer, self.actor_optimizer, actor_moments),
            (model.critic.optimizer, self.critic_optimizer, critic_moments),
        ):
            state = optim.state_dict()
            for i, (p, j) in enumerate(moments):
                found = mine.state.get(p)
                if found:
                    index = (k,) if j is None else (k, j)
                    state["state"][i] = {
                        "step": found["step"].detach().clone(),
                        "exp_avg": found["exp_avg"][index].detach().clone(),
                        "exp_avg_sq": found["exp_avg_sq"][index].detach().clone(),
                    }
            optim.load_state_dict(state)
        if isinstance(model, SAC) and model.log_ent_coef is not None and self.log_ent_coef is not None:
            with torch.no_grad():
                model.log_ent_coef.copy_(self.log_ent_coef[k])
            assert model.ent_coef_optimizer is not None and self.ent_coef_optimizer is not None
            found = self.ent_coef_optimizer.state.get(self.log_ent_coef)
            if found:
                state = model.ent_coef_optimizer.state_dict()
                state["state"][0] = {
                    "step": found["step"].detach().clone(),
                    "exp_avg": found["exp_avg"][k].detach().clone(),
                    "exp_avg_sq": found["exp_avg_sq"][k].detach().clone(),
                }
                model.ent_coef_optimizer.load_state_dict(state)

    # ------------------------------------------------------------------ acting

    def _scale(self, action: FloatArray) -> FloatArray:
        """SB3's ``policy.scale_action``: [low, high] -> [-1, 1]."""
        low, high = self._low, self._high
        return np.asarray(2.0 * ((action - low) / (high - low)) - 1.0, dtype=np.float32)

    def _unscale(self, scaled: FloatArray) -> FloatArray:
        """SB3's ``policy.unscale_action``: [-1, 1] -> [low, high]."""
        low, high = self._low, self._high
        return np.asarray(low + (0.5 * (scaled + 1.0) * (high - low)), dtype=np.float32)

    def _sample_action(self) -> tuple[FloatArray, FloatArray]:
        """SB3's ``_sample_action`` of every agent: env actions and buffer actions ``[K, n_envs, A]``."""
        k_n, e_n = self.n_agents, self.n_envs
        if self.num_timesteps < self.cfg.offpolicy.learning_starts:
            unscaled = np.stack(
                [np.array([a.action_space.sample() for _ in range(e_n)]) for a in self._agents]
            )
        else:
            obs = torch.from_numpy(self._obs).view(k_n, e_n, self.obs_dim)
            with torch.no_grad():
                actions = self._sac_sample(obs)[0] if self.sac else self.nets.act(obs)
                unscaled = self._unscale(actions.numpy())  # SB3's predict of a squashed policy
        scaled = self._scale(unscaled)
        if not self.sac and self.cfg.offpolicy.action_noise_std > 0.0:
            noise = np.stack(
                [a.rng.normal(self._noise_mu, self._noise_sigma).astype(np.float32) for a in self._agents]
            )
            scaled = np.clip(scaled + noise, -1, 1)
        return self._unscale(scaled), scaled

    def _normal(self, shape: Sequence[int], std: float = 1.0) -> torch.Tensor:
        """``[K, *shape]`` Gaussian noise, agent k's from its generator (SB3: ``tensor.normal_(0, std)``)."""
        return torch.stack(
            [torch.empty(tuple(shape)).normal_(0, std, generator=a.generator) for a in self._agents]
        )

    def _sac_sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """SAC's ``actor.action_log_prob``: squashed actions ``[K, B, A]``, log probs ``[K, B, 1]``."""
        mean, log_std = self.nets.gaussian(obs)
        scale = torch.ones_like(mean) * log_std.exp()
        gaussian = mean + self._normal(mean.shape[1:]) * scale  # Normal.rsample
        actions = torch.tanh(gaussian)
        log_prob = -((gaussian - mean) ** 2) / (2 * scale**2) - scale.log() - _LOG_SQRT_2PI  # Normal.log_prob
        log_prob = log_prob.sum(dim=-1) - torch.log(1 - actions**2 + 1e-6).sum(dim=-1)  # the tanh's Jacobian
        return actions, log_prob.unsqueeze(-1)

    def _mark_non_finite(self, finite_per_env: npt.NDArray[np.bool_], what: str) -> None:
        ok = finite_per_env.reshape(self.n_agents, self.n_envs).all(axis=1)
        for k in np.flatnonzero(~ok).tolist():
            self._fail(
                k,
                f"diverged: {what} hold a NaN or inf at timestep {self._agents[k].timesteps}; "
                "the policy or the environment produced a non-finite number",
            )

    def step(self) -> None:
        """One step of every env: act, step, record finished episodes, store the transitions."""
        t_start = time.perf_counter()
        k_n, e_n = self.n_agents, self.n_envs
        actions, buffer_actions = self._sample_action()
        env_actions = actions.reshape(k_n * e_n, self.action_dim)
        finite: npt.NDArray[np.bool_] = np.asarray(np.isfinite(env_actions).all(axis=1))
        if not finite.all() or self._any_failed:
            self._mark_non_finite(finite, "actions")
            failed = np.array([a.failure is not None for a in self._agents])
            env_actions = env_actions.copy()
            env_actions[np.repeat(failed, e_n)] = 0.0
        step_obs, rewards, dones, infos = self.env.step(env_actions)
        new_obs = np.asarray(step_obs, dtype=np.float32)
        rewards = np.asarray(rewards, dtype=np.float32)
        if not np.isfinite(rewards).all():
            self._mark_non_finite(np.isfinite(rewards), "rewards")
        self.num_timesteps += e_n
        for agent in self._agents:
            if agent.running:
                agent.timesteps += e_n
        next_obs = new_obs.copy()
        timeouts = np.zeros(k_n * e_n, dtype=np.float32)
        if dones.any():
            self._on_dones(dones, infos)
            for i in np.flatnonzero(dones).tolist():
                if infos[i].get("terminal_observation") is not None:
                    next_obs[i] = infos[i]["terminal_observation"]
                timeouts[i] = float(infos[i].get("TimeLimit.truncated", False))
        self.buffer.add(
            self._obs.reshape(k_n, e_n, self.obs_dim),
            next_obs.reshape(k_n, e_n, self.obs_dim),
            buffer_actions,
            rewards,
            dones,
            timeouts,
        )
        self._obs = new_obs
        self.rollout_s += time.perf_counter() - t_start

    def _on_dones(self, dones: npt.NDArray[np.bool_], infos: Sequence[dict[str, Any]]) -> None:
        """Record the finished episodes of running agents."""
        now = time.perf_counter() - self._t0
        for i in np.flatnonzero(dones).tolist():
            info = infos[i]
            agent = self._agents[i // self.n_envs]
            if agent.running and "episode" in info:
                record_episode(agent, info, now)

    # ------------------------------------------------------------------ update

    def replay(self, k: int) -> dict[str, FloatArray]:
        """Agent ``k``'s replay buffer as SB3's ``ReplayBuffer`` arrays (:meth:`StackedReplayBuffer.view`)."""
        return self.buffer.view(k)

    def _sample(self, batch_size: int) -> dict[str, torch.Tensor]:
        """A minibatch of every running agent from its own buffer and generator (SB3's ``sample``)."""
        return self.buffer.sample(batch_size, [a.rng if a.running else None for a in self._agents])

    def train(self, gradient_steps: int) -> dict[str, list[float]]:
        """SB3's ``train(gradient_steps, batch_size)`` (TD3's or SAC's) for every agent; the mean losses
        per agent under SB3's ``train/*`` names."""
        return self._train_sac(gradient_steps) if self.sac else self._train_td3(gradient_steps)

    def _step(
        self, optimizer: torch.optim.Optimizer, loss: torch.Tensor, params: Sequence[torch.Tensor]
    ) -> None:
        """One optimizer step on ``params`` from the per-agent losses ``loss`` ``[K]`` (agent k's gradient is
        its own loss's)."""
        grads = torch.autograd.grad(loss.sum(), list(params))
        for p, g in zip(params, grads, strict=True):
            p.grad = g.contiguous()  # fused Adam reads the gradient in the parameter's layout
        optimizer.step()

    def _train_sac(self, gradient_steps: int) -> dict[str, list[float]]:
        """SB3's ``SAC.train``: entropy coefficient, critics, actor, then the critics' Polyak update."""
        off, gamma, nets = self.cfg.offpolicy, self.cfg.ppo.gamma, self.nets
        actor_params, critic_params = nets.actor_params(), nets.critic_params()
        losses: dict[str, list[torch.Tensor]] = {"critic_loss": [], "actor_loss": [], "ent_coef": []}
        for gradient_step in range(gradient_steps):
            sample = self._sample(off.batch_size)
            obs, actions, next_obs = sample["obs"], sample["actions"], sample["next_obs"]
            actions_pi, log_prob = self._sac_sample(obs)
            if self.log_ent_coef is not None and self.ent_coef_optimizer is not None:
                ent_coef = torch.exp(self.log_ent_coef.detach()).unsqueeze(-1)  # [K, 1, 1]
                target = (log_prob + self._target_entropy).detach().squeeze(-1)
                ent_coef_loss = -(self.log_ent_coef * target).mean(dim=1)
                losses.setdefault("ent_coef_loss", []).append(ent_coef_loss.detach())
                self._step(self.ent_coef_optimizer, ent_coef_loss, [self.log_ent_coef])
            else:
                ent_coef = self._ent_coef.unsqueeze(-1)
            losses["ent_coef"].append(ent_coef.view(-1))
            with torch.no_grad():
                next_actions, next_log_prob = self._sac_sample(next_obs)
                next_q = torch.min(nets.q_values(next_obs, next_actions, target=True), dim=1).values
                next_q = next_q - ent_coef * next_log_prob
                target_q = sample["rewards"] + (1 - sample["dones"]) * gamma * next_q
            current_q = nets.q_values(obs, actions)
            critic_loss = 0.5 * ((current_q - target_q.unsqueeze(1)) ** 2).mean(dim=(2, 3)).sum(dim=1)
            self._step(self.critic_optimizer, critic_loss, critic_params)
            losses["critic_loss"].append(critic_loss.detach())
            min_q_pi = torch.min(nets.q_values(obs, actions_pi), dim=1).values
            actor_loss = (ent_coef * log_prob - min_q_pi).mean(dim=(1, 2))
            self._step(self.actor_optimizer, actor_loss, actor_params)
            losses["actor_loss"].append(actor_loss.detach())
            if gradient_step % self._target_update_interval == 0:
                polyak(critic_params, nets.critic_targets(), off.tau)
        self.n_updates += gradient_steps
        return {
            name: [float(v) for v in torch.stack(values).double().mean(dim=0)]
            for name, values in losses.items()
        }

    def _train_td3(self, gradient_steps: int) -> dict[str, list[float]]:
        """SB3's ``TD3.train``: the critics every step, the actor and Polyak updates every policy_delay."""
        off, gamma = self.cfg.offpolicy, self.cfg.ppo.gamma
        nets = self.nets
        actor_params, critic_params = nets.actor_params(), nets.critic_params()
        critic_losses: list[torch.Tensor] = []
        actor_losses: list[torch.Tensor] = []
        for _ in range(gradient_steps):
            self.n_updates += 1
            sample = self._sample(off.batch_size)
            obs, actions, next_obs = sample["obs"], sample["actions"], sample["next_obs"]
            dones, rewards = sample["dones"], sample["rewards"]
            with torch.no_grad():
                noise = self._normal(actions.shape[1:], off.target_policy_noise)
                noise = noise.clamp(-off.target_noise_clip, off.target_noise_clip)
                next_actions = (nets.act(next_obs, target=True) + noise).clamp(-1, 1)
                next_q = nets.q_values(next_obs, next_actions, target=True)  # [K, 2, B, 1]
                next_q = torch.min(next_q, dim=1).values
                target_q = rewards + (1 - dones) * gamma * next_q
            current_q = nets.q_values(obs, actions)
            critic_loss = ((current_q - target_q.unsqueeze(1)) ** 2).mean(dim=(2, 3)).sum(dim=1)  # [K]
            self._step(self.critic_optimizer, critic_loss, critic_params)
            critic_losses.append(critic_loss.detach())
            if self.n_updates % off.policy_delay == 0:
                actor_loss = -nets.q1(obs, nets.act(obs)).mean(dim=(1, 2))  # [K]
                self._step(self.actor_optimizer, actor_loss, actor_params)
                actor_losses.append(actor_loss.detach())
                polyak(critic_params, nets.critic_targets(), off.tau)
                polyak(actor_params, nets.actor_targets(), off.tau)
        stats = {"critic_loss": [float(v) for v in torch.stack(critic_losses).double().mean(dim=0)]}
        if actor_losses:
            stats["actor_loss"] = [float(v) for v in torch.stack(actor_losses).double().mean(dim=0)]
        return stats

    def _check_update(self, stats: dict[str, list[float]]) -> None:
        """DivergenceGuard.check_update per agent: non-finite losses of the last gradient steps."""
        for k, agent in enumerate(self._agents):
            if not agent.running:
                continue
            for name, values in stats.items():
                agent.last_losses[name] = values[k]
                if not math.isfinite(values[k]):
                    self._fail(
                        k,
                        f"diverged: train/{name} is {values[k]} after {self.n_updates} gradient steps "
                        f"(timestep {agent.timesteps}); the learning rate may be too high",
                    )
                    break

    # ------------------------------------------------------------------ training loop

    def learn(self, total_timesteps: int, max_episodes: int | None = None) -> None:
        """Step and train until each agent has ``total_timesteps`` env steps (SB3's ``learn`` budget).

        Each iteration is one SB3 ``collect_rollouts`` (``train_freq`` steps of every env) and, past
        ``learning_starts``, one ``train``. With ``max_episodes`` an agent stops at the start of the first
        iteration after that many of its episodes ended (as the episode recorder of ``workbench.agents``
        stops SB3), keeping its first ``max_episodes``; the others go on. Then each agent's parameters
        and Adam moments go into its SB3 model.
        """
        if total_timesteps <= 0:
            raise ValueError(f"total_timesteps must be positive, got {total_timesteps}")
        if max_episodes is not None and max_episodes <= 0:
            raise ValueError(f"max_episodes must be positive, got {max_episodes}")
        self._max_episodes = max_episodes
        off = self.cfg.offpolicy
        self._t0 = time.perf_counter()
        while self.num_timesteps < total_timesteps and any(self.running):
            raise_if_terminated()  # a termination signal a finaliser swallowed (workbench.agents.callbacks)
            if max_episodes is not None:
                for k, agent in enumerate(self._agents):
                    if agent.running and len(agent.rewards) >= max_episodes:
                        self._finish(k)
                if not any(self.running):
                    break
            for _ in range(off.train_freq):
                self.step()
            if self.num_timesteps > off.learning_starts:
                steps = off.gradient_steps if off.gradient_steps >= 0 else off.train_freq * self.n_envs
                self._check_update(self.train(steps))
        for k in range(self.n_agents):
            self._finish(k)

    def results(self, save_dir: str | Path | None = None) -> list[AgentResult]:
        """Every agent's result, after :meth:`learn`; FINISHED models saved to ``save_dir`` if given."""
        return group_results(self._agents, self._max_episodes, save_dir)


def train_group(
    cfg: WorkbenchConfig,
    cycles_per_agent: Sequence[Sequence[Cycle | str]],
    seeds: Sequence[int],
    total_timesteps: int,
    *,
    max_episodes: int | None = None,
    experts: Sequence[TD3 | SAC | None] | None = None,
    init: Literal["expert", "hidden"] = "expert",
    save_dir: str | Path | None = None,
) -> list[AgentResult]:
    """Train ``len(seeds)`` TD3 or SAC agents (``cfg.agent.algo``) at once: agent ``k`` on
    ``cycles_per_agent[k]`` with ``seeds[k]``.

    As :func:`workbench.agents.vectorised.train_group` for PPO: ``total_timesteps`` each agent's env
    steps, ``max_episodes`` an episode cap, ``experts`` and ``init`` the start; cycles as ids of
    ``cfg.data.dataset`` or :class:`Cycle` objects. One :class:`AgentResult` per agent, in ``seeds`` order.
    """
    cycles = resolve_cycles(cfg, cycles_per_agent)
    trainer = VectorisedOffPolicy(cfg, cycles, seeds, experts=experts, init=init)
    trainer.learn(total_timesteps, max_episodes)
    return trainer.results(save_dir)
