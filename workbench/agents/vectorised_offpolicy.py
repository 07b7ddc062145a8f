"""Vectorised TD3: K independent TD3 agents trained at once on stacked tensors, saved as SB3 models.

Why: SB3's TD3 takes one gradient step of three small MLPs per env step (``train_freq = 1``), and at
64x64 each step costs Python and dispatch overhead, not arithmetic. Here the parameters of K agents
are stacked along a leading axis ``[K, ...]`` (the two critics ``[K, 2, ...]``): each gradient step
is one batched forward and backward (``torch.baddbmm``) and one Adam step for all K agents. One
:class:`~workbench.envs.BatchedHybridEnv` over ``K * n_envs`` envs feeds them: agent ``k`` owns
envs ``k * n_envs`` to ``(k + 1) * n_envs - 1``.

Per agent, the algorithm is SB3's ``TD3`` as :func:`~workbench.agents.offpolicy.build_offpolicy_model`
configures it (stable-baselines3 2.x), line by line:

* networks: the actor ``mu`` (``net_arch``, ``activation``, a linear head, tanh), two critics
  ``qf0``, ``qf1`` on ``[obs, action]`` (``net_arch``, a linear Q head) and their targets; the initial
  parameters are copied from the SB3 model built with the agent's seed (optionally after
  :func:`~workbench.agents.offpolicy.init_offpolicy_from_expert`).
* acting: below ``learning_starts`` env steps the action space's uniform samples, then the actor;
  then SB3's ``scale_action``, the Gaussian exploration noise (``action_noise_std``), the clip to
  [-1, 1], and ``unscale_action`` for the env. The replay buffer (``buffer_size // n_envs`` rows of
  ``n_envs`` transitions) stores the scaled action, the terminal observation as next observation of
  a finished episode, and ``done * (1 - TimeLimit.truncated)``.
* update: after every ``train_freq`` steps of each env, once past ``learning_starts``,
  ``gradient_steps`` (-1: the env steps just collected) steps of minibatch ``batch_size``: the
  clipped double-Q target with target policy smoothing, the sum of the two critics' MSE, and every
  ``policy_delay``-th step the actor loss ``-Q1(s, mu(s))`` and the Polyak updates (``tau``). Adam is
  SB3's (``eps = 1e-8``, fused), element-wise, so one Adam over the stacked tensors is K independent.
* randomness: agent ``k``'s env ``i`` is seeded ``seed_k + i``. SB3 draws the exploration noise and
  the minibatch indices from numpy's global generator after ``np.random.seed(seed)``, here
  ``np.random.RandomState(seed_k)`` in the same order; the warm-up actions from the action space
  seeded with ``seed_k`` (a copy of the model's); the target policy noise from torch's generator in the
  state SB3's global one has after building the model. So agent ``k`` is the same agent trained alone,
  in any group, or by SB3 with the same seed, up to float rounding of batched against single matmuls.
  tests/test_agents_vectorised_offpolicy.py bounds that rounding.

Divergence per agent, as :class:`~workbench.agents.callbacks.DivergenceGuard` checks it: a
non-finite action or reward at a step, or a non-finite loss after a gradient step (or parameter at the
end), marks that agent FAILED with the reason; its env actions become 0 and nothing mixes agents, so
the others train on. Each agent's result is a standard SB3 ``TD3`` (its zip loads with ``TD3.load``):
parameters through ``policy.load_state_dict``, the Adam moments into its two optimizers.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import random
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import numpy.typing as npt
import torch
from stable_baselines3 import TD3
from stable_baselines3.common.vec_env import VecEnv

from workbench.agents.callbacks import raise_if_terminated
from workbench.agents.offpolicy import build_offpolicy_model, init_offpolicy_from_expert
from workbench.agents.reward import with_training_reward
from workbench.agents.vectorised import AgentResult
from workbench.config import WorkbenchConfig
from workbench.cycles import Cycle
from workbench.data import load_cycle
from workbench.envs import BatchedHybridEnv

FloatArray = npt.NDArray[np.float32]
Layer = tuple[torch.Tensor, torch.Tensor]  # (weight [*lead, out, in], bias [*lead, out])


# --- stacked networks -----------------------------------------------------------------------------


def stacked_mlp(x: torch.Tensor, layers: Sequence[Layer], activation: str) -> torch.Tensor:
    """SB3's ``create_mlp`` stack (Linear, act, ..., Linear) per network: x ``[N, B, in]`` -> ``[N, B, out]``.

    ``layers`` hold ``N`` networks' tensors (``nn.Linear``'s ``[out, in]`` layout after the leading
    ``N``). The hidden layers are one ``baddbmm``; the output layer (a few units) is a multiply-and-sum,
    since ``baddbmm`` with one output column rounds differently for ``N > 1`` than for ``N = 1`` (as
    :class:`~workbench.agents.vectorised.StackedPolicy`'s heads).
    """
    act = torch.tanh if activation == "tanh" else torch.relu
    for weight, bias in layers[:-1]:
        x = act(torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2)))
    weight, bias = layers[-1]
    return (x.unsqueeze(2) * weight.unsqueeze(1)).sum(dim=-1) + bias.unsqueeze(1)


def _flat(layers: Sequence[Layer]) -> list[torch.Tensor]:
    return [t for layer in layers for t in layer]


def _stack_layers(
    states: Sequence[dict[str, torch.Tensor]], prefixes: Sequence[str], grad: bool
) -> list[Layer]:
    """The Linear layers under each of ``prefixes`` of every agent's state dict, stacked
    ``[K, len(prefixes), ...]`` (``[K, ...]`` for one prefix), as leaf tensors (with grad if ``grad``)."""
    layers: list[Layer] = []
    position = 0
    while f"{prefixes[0]}.{position}.weight" in states[0]:
        pair = []
        for kind in ("weight", "bias"):
            per_agent = [torch.stack([s[f"{p}.{position}.{kind}"] for p in prefixes]) for s in states]
            t = torch.stack(per_agent).detach().clone()
            if len(prefixes) == 1:
                t = t.squeeze(1).contiguous()
            pair.append(t.requires_grad_(grad))
        layers.append((pair[0], pair[1]))
        position += 2
    return layers


class StackedTD3:
    """K copies of SB3's ``TD3Policy`` (``MlpPolicy``) as stacked tensors: actor, critics and their targets.

    The actor's tensors are ``[K, *sb3_shape]``, the critics' ``[K, 2, *sb3_shape]`` (``qf0``, ``qf1``).
    """

    def __init__(self, states: Sequence[dict[str, torch.Tensor]], activation: str) -> None:
        if activation not in ("tanh", "relu"):
            raise ValueError(f"activation must be 'tanh' or 'relu', got {activation!r}")
        self.activation = activation
        self.names = tuple(states[0])
        for k, state in enumerate(states):
            if tuple(state) != self.names or any(state[n].shape != states[0][n].shape for n in self.names):
                raise ValueError(f"model {k} has another architecture than model 0: {list(state)}")
        self.actor = _stack_layers(states, ["actor.mu"], grad=True)
        self.actor_target = _stack_layers(states, ["actor_target.mu"], grad=False)
        self.critic = _stack_layers(states, ["critic.qf0", "critic.qf1"], grad=True)
        self.critic_target = _stack_layers(states, ["critic_target.qf0", "critic_target.qf1"], grad=False)
        expected = 2 * (len(self.actor) + len(self.actor_target)) + 4 * (
            len(self.critic) + len(self.critic_target)
        )
        if not self.actor or len(self.critic) != len(self.actor) or expected != len(self.names):
            raise ValueError(f"not a TD3 MlpPolicy with two critics: {self.names}")

    @property
    def n_agents(self) -> int:
        return int(self.actor[0][0].shape[0])

    def act(self, obs: torch.Tensor, target: bool = False) -> torch.Tensor:
        """The actor's (or its target's) actions ``[K, B, A]`` in [-1, 1] of observations ``[K, B, obs]``."""
        layers = self.actor_target if target else self.actor
        return torch.tanh(stacked_mlp(obs, layers, self.activation))

    def q_values(self, obs: torch.Tensor, actions: torch.Tensor, target: bool = False) -> torch.Tensor:
        """Both critics' (or targets') Q values ``[K, 2, B, 1]`` of SB3's input ``cat([obs, actions])``."""
        layers = self.critic_target if target else self.critic
        x = torch.cat([obs, actions], dim=-1)
        k_n, b_n, d_n = x.shape
        x = x.unsqueeze(1).expand(k_n, 2, b_n, d_n).reshape(2 * k_n, b_n, d_n)
        flat = [(w.flatten(0, 1), b.flatten(0, 1)) for w, b in layers]
        return stacked_mlp(x, flat, self.activation).view(k_n, 2, b_n, -1)

    def q1(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The first critic's Q ``[K, B, 1]`` (SB3's ``q1_forward``)."""
        x = torch.cat([obs, actions], dim=-1)
        layers = [(w[:, 0], b[:, 0]) for w, b in self.critic]
        return stacked_mlp(x, layers, self.activation)

    def actor_params(self) -> list[torch.Tensor]:
        """The actor's tensors in SB3's ``actor.parameters()`` order (the actor optimizer's)."""
        return _flat(self.actor)

    def critic_params(self) -> list[torch.Tensor]:
        """The critics' stacked tensors (layer by layer; SB3's critic optimizer holds qf0's, then qf1's)."""
        return _flat(self.critic)

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Agent ``k``'s parameters under SB3's names, for ``policy.load_state_dict``."""
        out: dict[str, torch.Tensor] = {}
        for prefix, layers in (("actor.mu", self.actor), ("actor_target.mu", self.actor_target)):
            for i, (w, b) in enumerate(layers):
                out[f"{prefix}.{2 * i}.weight"] = w[k].detach().clone()
                out[f"{prefix}.{2 * i}.bias"] = b[k].detach().clone()
        for prefix, layers in (("critic", self.critic), ("critic_target", self.critic_target)):
            for j in range(2):
                for i, (w, b) in enumerate(layers):
                    out[f"{prefix}.qf{j}.{2 * i}.weight"] = w[k, j].detach().clone()
                    out[f"{prefix}.qf{j}.{2 * i}.bias"] = b[k, j].detach().clone()
        return out

    def critic_optimizer_order(self) -> list[tuple[int, int]]:
        """SB3's critic optimizer parameter ``i`` -> (index into :meth:`critic_params`, critic j)."""
        n = len(self.critic_params())
        return [(i, j) for j in range(2) for i in range(n)]

    def non_finite(self) -> list[str | None]:
        """Per agent, the first tensor (actor or critic, by SB3's name) holding a NaN or inf, or None."""
        found: list[str | None] = [None] * self.n_agents
        with torch.no_grad():
            for k in range(self.n_agents):
                for name, t in self.state_dict(k).items():
                    bad = ~torch.isfinite(t)
                    if bool(bad.any()):
                        found[k] = f"policy parameter {name} holds {float(t[bad][0])}"
                        break
        return found


def polyak(params: Sequence[torch.Tensor], targets: Sequence[torch.Tensor], tau: float) -> None:
    """SB3's ``polyak_update``: ``target = (1 - tau) * target + tau * param``, the same two ops per tensor."""
    with torch.no_grad():
        for param, target in zip(params, targets, strict=True):
            target.mul_(1 - tau)
            torch.add(target, param, alpha=tau, out=target)


# --- the trainer ----------------------------------------------------------------------------------


@dataclasses.dataclass
class _Agent:
    """Mutable bookkeeping of one agent while the group trains (its SB3 model and random streams)."""

    seed: int
    model: TD3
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


class VectorisedTD3:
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
        experts: Sequence[TD3 | None] | None = None,
        init: Literal["expert", "hidden"] = "expert",
    ) -> None:
        if cfg.agent.algo != "td3":
            raise ValueError(f"VectorisedTD3 trains agent.algo = 'td3', got {cfg.agent.algo!r}")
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
        self.cfg = cfg
        off = cfg.offpolicy
        self.n_agents, self.n_envs = len(seeds), cfg.ppo.n_envs
        self._agents = self._build_agents(cfg, cycles_per_agent, seeds, experts, init)
        self.nets = StackedTD3([a.model.policy.state_dict() for a in self._agents], cfg.ppo.activation)
        lr = cfg.ppo.learning_rate
        self.actor_optimizer = torch.optim.Adam(self.nets.actor_params(), lr=lr, fused=True)
        self.critic_optimizer = torch.optim.Adam(self.nets.critic_params(), lr=lr, fused=True)
        self.n_updates = 0  # SB3's _n_updates: gradient steps done

        env = BatchedHybridEnv([list(c) for c in cycles_per_agent for _ in range(self.n_envs)], cfg.env)
        # SB3's VecEnv.seed(seed) gives env i seed + i; here per agent, through the same attribute.
        env_seeds: list[int | None] = [int(s) + i for s in seeds for i in range(self.n_envs)]
        env._seeds = env_seeds
        self.env: VecEnv = with_training_reward(env, cfg.ppo)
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

        rows = max(off.buffer_size // self.n_envs, 1)  # SB3's ReplayBuffer.buffer_size
        k_n, e_n = self.n_agents, self.n_envs
        self._rows = rows
        self._b_obs = np.zeros((k_n, rows, e_n, self.obs_dim), dtype=np.float32)
        self._b_next_obs = np.zeros((k_n, rows, e_n, self.obs_dim), dtype=np.float32)
        self._b_actions = np.zeros((k_n, rows, e_n, self.action_dim), dtype=np.float32)
        self._b_rewards = np.zeros((k_n, rows, e_n), dtype=np.float32)
        self._b_dones = np.zeros((k_n, rows, e_n), dtype=np.float32)
        self._b_timeouts = np.zeros((k_n, rows, e_n), dtype=np.float32)
        self._pos = 0
        self._full = False
        self._t0 = time.perf_counter()  # episode end times count from here
        self.num_timesteps = 0  # env steps of each agent so far (SB3's num_timesteps)
        self.rollout_s = 0.0  # wall seconds spent acting and stepping the envs (the rest is updates)

    @staticmethod
    def _build_agents(
        cfg: WorkbenchConfig,
        cycles_per_agent: Sequence[Sequence[Cycle]],
        seeds: Sequence[int],
        experts: Sequence[TD3 | None] | None,
        init: Literal["expert", "hidden"],
    ) -> list[_Agent]:
        """One SB3 TD3 per agent, built as SB3 would (seeded), and the random streams SB3 would then use.

        The caller's global RNG states (python, numpy, torch), which SB3's seeding resets, are restored.
        """
        saved = (random.getstate(), np.random.get_state(), torch.get_rng_state())
        try:
            agents = []
            for k, seed in enumerate(seeds):
                spaces_env = BatchedHybridEnv.from_pool(list(cycles_per_agent[k]), cfg.ppo.n_envs, cfg.env)
                model = build_offpolicy_model(cfg, spaces_env, int(seed))
                assert isinstance(model, TD3)  # cfg.agent.algo is td3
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
        finally:
            random.setstate(saved[0])
            np.random.set_state(saved[1])
            torch.set_rng_state(saved[2])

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
                unscaled = self._unscale(self.nets.act(obs).numpy())  # SB3's predict of a squashed policy
        scaled = self._scale(unscaled)
        if self.cfg.offpolicy.action_noise_std > 0.0:
            noise = np.stack(
                [a.rng.normal(self._noise_mu, self._noise_sigma).astype(np.float32) for a in self._agents]
            )
            scaled = np.clip(scaled + noise, -1, 1)
        return self._unscale(scaled), scaled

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
        pos = self._pos
        self._b_obs[:, pos] = self._obs.reshape(k_n, e_n, self.obs_dim)
        self._b_next_obs[:, pos] = next_obs.reshape(k_n, e_n, self.obs_dim)
        self._b_actions[:, pos] = buffer_actions
        self._b_rewards[:, pos] = rewards.reshape(k_n, e_n)
        self._b_dones[:, pos] = np.asarray(dones, dtype=np.float32).reshape(k_n, e_n)
        self._b_timeouts[:, pos] = timeouts.reshape(k_n, e_n)
        self._pos += 1
        if self._pos == self._rows:
            self._full = True
            self._pos = 0
        self._obs = new_obs
        self.rollout_s += time.perf_counter() - t_start

    def _on_dones(self, dones: npt.NDArray[np.bool_], infos: Sequence[dict[str, Any]]) -> None:
        """Record the finished episodes of running agents."""
        now = time.perf_counter() - self._t0
        for i in np.flatnonzero(dones).tolist():
            info = infos[i]
            agent = self._agents[i // self.n_envs]
            if agent.running and "episode" in info:
                agent.rewards.append(float(info["episode"]["r"]))
                agent.end_timesteps.append(agent.timesteps)
                agent.end_wall_s.append(now)
                agent.fuel_g.append(float(info.get("episode_fuel_g", math.nan)))
                agent.final_soc.append(float(info.get("episode_final_soc", math.nan)))
                agent.cycle_ids.append(str(info.get("episode_cycle_id", "")))

    # ------------------------------------------------------------------ update

    def _sample(self, batch_size: int) -> tuple[torch.Tensor, ...]:
        """SB3's ``ReplayBuffer.sample`` per agent from its own generator: obs, actions, next obs,
        dones (without timeouts) ``[K, B, 1]`` and rewards ``[K, B, 1]``."""
        upper = self._rows if self._full else self._pos
        rows = np.zeros((self.n_agents, batch_size), dtype=np.int64)
        envs = np.zeros((self.n_agents, batch_size), dtype=np.int64)
        for k, agent in enumerate(self._agents):
            if agent.running:
                rows[k] = agent.rng.randint(0, upper, size=batch_size)
                envs[k] = agent.rng.randint(0, high=self.n_envs, size=(batch_size,))
        ks = np.arange(self.n_agents)[:, None]
        dones = self._b_dones[ks, rows, envs] * (1 - self._b_timeouts[ks, rows, envs])
        return (
            torch.from_numpy(self._b_obs[ks, rows, envs]),
            torch.from_numpy(self._b_actions[ks, rows, envs]),
            torch.from_numpy(self._b_next_obs[ks, rows, envs]),
            torch.from_numpy(dones).unsqueeze(-1),
            torch.from_numpy(self._b_rewards[ks, rows, envs]).unsqueeze(-1),
        )

    def train(self, gradient_steps: int) -> dict[str, list[float]]:
        """SB3's ``TD3.train(gradient_steps, batch_size)`` for every agent; the mean losses per agent."""
        off, gamma = self.cfg.offpolicy, self.cfg.ppo.gamma
        nets = self.nets
        actor_params, critic_params = nets.actor_params(), nets.critic_params()
        critic_losses: list[torch.Tensor] = []
        actor_losses: list[torch.Tensor] = []
        for _ in range(gradient_steps):
            self.n_updates += 1
            obs, actions, next_obs, dones, rewards = self._sample(off.batch_size)
            with torch.no_grad():
                noise = torch.stack(
                    [
                        torch.empty(actions.shape[1:]).normal_(
                            0, off.target_policy_noise, generator=a.generator
                        )
                        for a in self._agents
                    ]
                )
                noise = noise.clamp(-off.target_noise_clip, off.target_noise_clip)
                next_actions = (nets.act(next_obs, target=True) + noise).clamp(-1, 1)
                next_q = nets.q_values(next_obs, next_actions, target=True)  # [K, 2, B, 1]
                next_q = torch.min(next_q, dim=1).values
                target_q = rewards + (1 - dones) * gamma * next_q
            current_q = nets.q_values(obs, actions)
            critic_loss = ((current_q - target_q.unsqueeze(1)) ** 2).mean(dim=(2, 3)).sum(dim=1)  # [K]
            grads = torch.autograd.grad(critic_loss.sum(), critic_params)
            for p, g in zip(critic_params, grads, strict=True):
                p.grad = g.contiguous()  # fused Adam reads the gradient in the parameter's layout
            self.critic_optimizer.step()
            critic_losses.append(critic_loss.detach())
            if self.n_updates % off.policy_delay == 0:
                actor_loss = -nets.q1(obs, nets.act(obs)).mean(dim=(1, 2))  # [K]
                grads = torch.autograd.grad(actor_loss.sum(), actor_params)
                for p, g in zip(actor_params, grads, strict=True):
                    p.grad = g.contiguous()
                self.actor_optimizer.step()
                actor_losses.append(actor_loss.detach())
                polyak(critic_params, _flat(nets.critic_target), off.tau)
                polyak(actor_params, _flat(nets.actor_target), off.tau)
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
        out = []
        for k, agent in enumerate(self._agents):
            if agent.running:
                raise RuntimeError(f"agent {k} is still training: call learn() first")
            failed = agent.failure is not None
            path: Path | None = None
            if not failed and save_dir is not None:
                path = Path(save_dir) / f"agent{k}-seed{agent.seed}.zip"
                path.parent.mkdir(parents=True, exist_ok=True)
                agent.model.save(path)
            n = self._max_episodes if self._max_episodes is not None else len(agent.rewards)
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


def train_group(
    cfg: WorkbenchConfig,
    cycles_per_agent: Sequence[Sequence[Cycle | str]],
    seeds: Sequence[int],
    total_timesteps: int,
    *,
    max_episodes: int | None = None,
    experts: Sequence[TD3 | None] | None = None,
    init: Literal["expert", "hidden"] = "expert",
    save_dir: str | Path | None = None,
) -> list[AgentResult]:
    """Train ``len(seeds)`` TD3 agents at once: agent ``k`` on ``cycles_per_agent[k]`` with ``seeds[k]``.

    As :func:`workbench.agents.vectorised.train_group` for PPO: ``total_timesteps`` each agent's env
    steps, ``max_episodes`` an episode cap, ``experts`` and ``init`` the start; cycles as ids of
    ``cfg.data.dataset`` or :class:`Cycle` objects. One :class:`AgentResult` per agent, in ``seeds`` order.
    """
    loaded: dict[str, Cycle] = {}

    def resolve(ref: Cycle | str) -> Cycle:
        if isinstance(ref, Cycle):
            return ref
        if ref not in loaded:
            loaded[ref] = load_cycle(ref, cfg.data.dataset)
        return loaded[ref]

    cycles = [[resolve(r) for r in refs] for refs in cycles_per_agent]
    trainer = VectorisedTD3(cfg, cycles, seeds, experts=experts, init=init)
    trainer.learn(total_timesteps, max_episodes)
    return trainer.results(save_dir)
