"""Vectorised PPO: K independent PPO agents trained at once on stacked tensors, saved as SB3 models.

Why: an SB3 PPO update with the paper's hyperparameters is 640 minibatch steps of a 64x64 MLP per
4,096 env steps, and each step costs Python and dispatch overhead, not arithmetic. Here the
parameters of K agents are stacked along a leading axis ``[K, ...]``. Each minibatch step is one
batched forward and backward (``torch.baddbmm``) and one Adam step for all K agents, so the overhead
is paid once per group. One :class:`~workbench.envs.BatchedHybridEnv` over ``K * n_envs`` envs feeds
the rollouts: agent ``k`` owns envs ``k * n_envs`` to ``(k + 1) * n_envs - 1``.

Per agent, the algorithm is SB3's ``PPO`` with ``build_model``'s ``MlpPolicy`` (stable-baselines3
2.x), line by line:

* policy: separate actor and critic MLPs (``net_arch`` each, ``activation`` after every hidden
  layer), a linear mean head and a state-independent ``log_std`` (diagonal Gaussian, no squashing,
  no observation normalisation: the env's observations already lie in [-1, 1]). Actions are clipped
  to the action space for the env step and stored unclipped. The deterministic action is the
  clipped mean. The initial parameters are copied from ``build_model(cfg.ppo, env, seed)``
  (optionally after :func:`~workbench.agents.ppo.init_from_expert`).
* rollout: ``n_steps`` per env. SB3's timeout handling: ``reward += gamma * V(terminal obs)`` when an
  info says ``TimeLimit.truncated``; the env never sets it, so in practice nothing is bootstrapped.
  GAE(lambda) advantages and returns are computed as SB3's ``RolloutBuffer`` does (float32), eq. (22).
  The reward is :class:`~workbench.agents.reward.TrainingReward`'s shaped and scaled one, while episode
  rewards are the env's eq. (7).
* update: ``n_epochs`` passes over the agent's ``n_steps * n_envs`` samples, in minibatches of
  ``batch_size`` taken from a fresh permutation each epoch. Each minibatch normalises its
  advantages, then takes the clipped surrogate of eq. (20), the value loss (MSE to the returns, no
  value clipping, as SB3's ``clip_range_vf=None``), the entropy bonus and the loss of eq. (21). The
  gradient norm is clipped to ``max_grad_norm`` over the agent's own parameters, and the step is
  Adam (``learning_rate``, ``eps=1e-5``) with the agent's own moments. Adam is element-wise, so one
  torch ``Adam`` over the stacked tensors is K independent ones.
* randomness: agent ``k``'s env ``i`` is seeded ``seed_k + i``. Its action noise comes from a torch
  generator in the state SB3's global generator has after building its model. Its minibatch
  permutations come from ``np.random.RandomState(seed_k)`` (SB3 calls ``np.random.seed(seed)`` and
  then ``np.random.permutation``). So agent ``k`` is the same agent trained alone, in any group, or
  by SB3 with the same seed, up to float rounding of batched against single matmuls and reductions
  and of the hidden layers' tanh (numpy's kernel, :mod:`workbench.agents.activations`).
  tests/test_agents_vectorised.py bounds that rounding.

Divergence, as :class:`~workbench.agents.callbacks.DivergenceGuard` checks it but per agent: a
non-finite action, value or reward at a step, or a non-finite loss or parameter after an update,
marks that agent FAILED with the reason. A failed agent's actions are replaced by 0 for the env and
its model is not kept. Nothing in the batched computation mixes agents, so the others train on
undisturbed.

The result of each agent is a standard SB3 ``PPO`` (and, with ``save_dir``, its zip, loadable with
``PPO.load``). Its policy gets the agent's parameters through ``policy.load_state_dict`` and its
optimizer the agent's Adam moments, so transfer and evaluation use it like any other run's model.
"""

from __future__ import annotations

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
from stable_baselines3 import PPO

from workbench.agents.activations import activation as activation_fn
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
from workbench.agents.ppo import build_model, init_from_expert
from workbench.config import WorkbenchConfig
from workbench.cycles import Cycle
from workbench.envs import BatchedHybridEnv

FloatArray = npt.NDArray[np.float32]
_LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))  # as torch.distributions.Normal.log_prob
_ENTROPY_CONST = 0.5 + 0.5 * math.log(2 * math.pi)  # as torch.distributions.Normal.entropy


# --- the stacked policy ---------------------------------------------------------------------------


class StackedPolicy:
    """K copies of SB3's ``ActorCriticPolicy`` (``MlpPolicy``, Box actions) as stacked leaf tensors.

    ``params[i]`` is SB3's parameter ``names[i]`` (``policy.named_parameters()`` order) of every
    agent, shape ``[K, *sb3_shape]``; ``nn.Linear`` weights keep SB3's ``[out, in]`` layout.
    """

    def __init__(self, names: Sequence[str], params: Sequence[torch.Tensor], activation: str) -> None:
        if activation not in ("tanh", "relu"):
            raise ValueError(f"activation must be 'tanh' or 'relu', got {activation!r}")
        self.names = tuple(names)
        self.params = [p.detach().clone().requires_grad_(True) for p in params]
        self.activation = activation
        index = {name: i for i, name in enumerate(self.names)}
        self._pi = self._layers(index, "mlp_extractor.policy_net")
        self._vf = self._layers(index, "mlp_extractor.value_net")
        self._action = (index["action_net.weight"], index["action_net.bias"])
        self._value = (index["value_net.weight"], index["value_net.bias"])
        self._log_std = index["log_std"]
        if len(self._pi) + len(self._vf) + 2 != (len(self.names) - 1) // 2:
            raise ValueError(f"not an MlpPolicy with separate actor and critic: {self.names}")

    @staticmethod
    def _layers(index: dict[str, int], prefix: str) -> list[tuple[int, int]]:
        """(weight, bias) indices of the Linear layers under ``prefix`` (Sequential: Linear, act, ...)."""
        layers = []
        position = 0
        while f"{prefix}.{position}.weight" in index:
            layers.append((index[f"{prefix}.{position}.weight"], index[f"{prefix}.{position}.bias"]))
            position += 2
        return layers

    @classmethod
    def from_models(cls, models: Sequence[PPO], activation: str) -> StackedPolicy:
        """Stack the policies of ``models`` (SB3 PPOs of one architecture) in this order."""
        named = [dict(m.policy.named_parameters()) for m in models]
        names = list(named[0])
        for k, params in enumerate(named):
            if list(params) != names or any(params[n].shape != named[0][n].shape for n in names):
                raise ValueError(f"model {k} has another architecture than model 0: {list(params)}")
        return cls(names, [torch.stack([p[n].detach() for p in named]) for n in names], activation)

    @property
    def n_agents(self) -> int:
        return int(self.params[0].shape[0])

    @property
    def log_std(self) -> torch.Tensor:
        """``[K, action_dim]``."""
        return self.params[self._log_std]

    def _mlp(self, x: torch.Tensor, layers: Sequence[tuple[int, int]]) -> torch.Tensor:
        act = activation_fn(self.activation)
        for w, b in layers:
            x = act(self._linear(x, w, b))
        return x

    def _linear(self, x: torch.Tensor, w: int, b: int) -> torch.Tensor:
        """``x @ W^T + b`` per agent: x ``[K, B, in]`` -> ``[K, B, out]`` (SB3's ``nn.Linear``)."""
        return torch.baddbmm(self.params[b].unsqueeze(1), x, self.params[w].transpose(1, 2))

    def _head(self, x: torch.Tensor, w: int, b: int) -> torch.Tensor:
        """An output layer (a few units) as multiply-and-sum: ``[K, B, in]`` -> ``[K, B, out]``.

        ``baddbmm`` with one output column rounds differently for K > 1 than for K = 1 (another
        kernel), which would make an agent's result depend on its group; this form does not.
        """
        weight, bias = self.params[w], self.params[b]
        return (x.unsqueeze(2) * weight.unsqueeze(1)).sum(dim=-1) + bias.unsqueeze(1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Action means ``[K, B, action_dim]`` and values ``[K, B]`` of observations ``[K, B, obs_dim]``."""
        mean = self._head(self._mlp(obs, self._pi), *self._action)
        return mean, self.values(obs)

    def values(self, obs: torch.Tensor) -> torch.Tensor:
        """Values ``[K, B]`` only (SB3's ``predict_values``)."""
        return self._head(self._mlp(obs, self._vf), *self._value).squeeze(-1)

    def state_dict(self, k: int) -> dict[str, torch.Tensor]:
        """Agent ``k``'s parameters under SB3's names, for ``policy.load_state_dict``."""
        return {name: p[k].detach().clone() for name, p in zip(self.names, self.params, strict=True)}

    def non_finite(self) -> list[str | None]:
        """Per agent, the first parameter holding a NaN or inf (with the value), or None."""
        found: list[str | None] = [None] * self.n_agents
        with torch.no_grad():
            for name, p in zip(self.names, self.params, strict=True):
                bad = ~torch.isfinite(p.reshape(p.shape[0], -1))
                for k in torch.nonzero(bad.any(dim=1)).flatten().tolist():
                    if found[k] is None:
                        value = float(p[k].reshape(-1)[bad[k]][0])
                        found[k] = f"policy parameter {name} holds {value}"
        return found


def _normal_log_prob(actions: torch.Tensor, mean: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Summed over the action dims: ``torch.distributions.Normal(mean, scale).log_prob``, as SB3's."""
    var = scale**2
    return (-((actions - mean) ** 2) / (2 * var) - scale.log() - _LOG_SQRT_2PI).sum(dim=-1)


# --- the trainer ----------------------------------------------------------------------------------


@dataclasses.dataclass
class _Agent:
    """Mutable bookkeeping of one agent while the group trains."""

    seed: int
    model: PPO
    generator: torch.Generator
    shuffle: np.random.RandomState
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


class VectorisedPPO:
    """K PPO agents of one config trained as one batch; see the module docstring.

    ``cycles_per_agent[k]`` are the cycles agent ``k``'s envs draw episodes from and ``seeds[k]`` its
    seed. ``experts[k]`` (optional) initialises agent ``k`` from an SB3 model as
    :func:`~workbench.agents.ppo.init_from_expert` does (``init``). Train with :meth:`learn` (once;
    it may follow :meth:`iterate` calls), then read :meth:`results`.
    """

    def __init__(
        self,
        cfg: WorkbenchConfig,
        cycles_per_agent: Sequence[Sequence[Cycle]],
        seeds: Sequence[int],
        *,
        experts: Sequence[PPO | None] | None = None,
        init: Literal["expert", "hidden"] = "expert",
    ) -> None:
        check_group(cycles_per_agent, seeds, experts)
        self.cfg = cfg
        p = cfg.ppo
        self.n_agents, self.n_envs, self.n_steps = len(seeds), p.n_envs, p.n_steps
        self._agents = self._build_agents(cfg, cycles_per_agent, seeds, experts, init)
        self.policy = StackedPolicy.from_models([a.model for a in self._agents], p.activation)
        self.optimizer = torch.optim.Adam(self.policy.params, lr=p.learning_rate, eps=1e-5, fused=True)
        self.n_updates = 0  # SB3's _n_updates: epochs done
        # 1 while an agent trains, 0 once it stopped: a stopped agent's gradients are zeroed and its
        # Adam moments too, so Adam leaves its parameters exactly as they were (m = v = 0: no step).
        self._grad_mask = torch.ones(self.n_agents)

        env, self.env = group_env(cfg, cycles_per_agent, seeds)
        space = env.action_space
        assert isinstance(space, gym.spaces.Box)  # BatchedHybridEnv's actions are a Box
        self._action_low: FloatArray = np.asarray(space.low, dtype=np.float32)
        self._action_high: FloatArray = np.asarray(space.high, dtype=np.float32)
        self.obs_dim = int(np.prod(env.observation_space.shape or (1,)))
        self.action_dim = int(np.prod(space.shape))
        self._max_episodes: int | None = None
        self._any_failed = False
        n = self.n_agents * self.n_envs
        self._obs: FloatArray = np.asarray(self.env.reset(), dtype=np.float32)
        self._episode_starts = np.ones(n, dtype=bool)
        shape = (self.n_steps, n)
        self._b_obs = np.zeros((*shape, self.obs_dim), dtype=np.float32)
        self._b_actions = np.zeros((*shape, self.action_dim), dtype=np.float32)
        self._b_rewards = np.zeros(shape, dtype=np.float32)
        self._b_starts = np.zeros(shape, dtype=np.float32)
        self._b_values = np.zeros(shape, dtype=np.float32)
        self._b_log_probs = np.zeros(shape, dtype=np.float32)
        self._b_advantages = np.zeros(shape, dtype=np.float32)
        self._b_returns = np.zeros(shape, dtype=np.float32)
        self._t0 = time.perf_counter()  # episode end times count from here
        self.num_timesteps = 0  # env steps of each agent so far (SB3's num_timesteps)
        self.rollout_s = 0.0  # wall seconds spent in collect_rollout (the rest is updates)

    @staticmethod
    def _build_agents(
        cfg: WorkbenchConfig,
        cycles_per_agent: Sequence[Sequence[Cycle]],
        seeds: Sequence[int],
        experts: Sequence[PPO | None] | None,
        init: Literal["expert", "hidden"],
    ) -> list[_Agent]:
        """One SB3 model per agent, built as SB3 would (seeded), and the RNGs SB3 would then use.

        The caller's global RNG states (python, numpy, torch), which SB3's seeding resets, are restored.
        """
        with global_rng_kept():
            agents = []
            for k, seed in enumerate(seeds):
                spaces_env = BatchedHybridEnv.from_pool(list(cycles_per_agent[k]), cfg.ppo.n_envs, cfg.env)
                model = build_model(cfg.ppo, spaces_env, int(seed))
                expert = experts[k] if experts is not None else None
                if expert is not None:
                    init_from_expert(model, expert, init)
                generator = torch.Generator()
                generator.set_state(torch.get_rng_state())
                agents.append(_Agent(int(seed), model, generator, np.random.RandomState(int(seed))))
            return agents

    def predict(self, obs: npt.ArrayLike) -> FloatArray:
        """SB3's ``predict(obs, deterministic=True)`` of every agent: the clipped mean ``[K, B, action_dim]``.

        ``obs``: ``[K, B, obs_dim]`` (agent k acts on ``obs[k]``) or ``[B, obs_dim]`` (all on the same).
        """
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32))
        if x.dim() == 2:
            x = x.unsqueeze(0).expand(self.n_agents, -1, -1)
        with torch.no_grad():
            mean, _ = self.policy.forward(x.contiguous())
        return np.asarray(np.clip(mean.numpy(), self._action_low, self._action_high), dtype=np.float32)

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
        agent.running = False
        agent.model.policy.load_state_dict(self.policy.state_dict(k), strict=True)
        agent.model.num_timesteps = agent.timesteps
        agent.model._n_updates = self.n_updates
        optim = agent.model.policy.optimizer
        state = optim.state_dict()
        for i, p in enumerate(self.policy.params):
            moments = self.optimizer.state.get(p)
            if moments:
                state["state"][i] = {
                    "step": moments["step"].detach().clone(),
                    "exp_avg": moments["exp_avg"][k].detach().clone(),
                    "exp_avg_sq": moments["exp_avg_sq"][k].detach().clone(),
                }
        optim.load_state_dict(state)
        self._grad_mask[k] = 0.0
        with torch.no_grad():
            for moments in self.optimizer.state.values():
                moments["exp_avg"][k] = 0.0
                moments["exp_avg_sq"][k] = 0.0

    def _check_update(self, stats: dict[str, list[float]]) -> None:
        """DivergenceGuard.check_update per agent: non-finite last-update losses or parameters."""
        bad_params = self.policy.non_finite()
        for k, agent in enumerate(self._agents):
            if not agent.running:
                continue
            for name, values in stats.items():
                if not math.isfinite(values[k]):
                    self._fail(
                        k,
                        f"diverged: train/{name} is {values[k]} after {self.n_updates} gradient steps "
                        f"(timestep {agent.timesteps}); the learning rate may be too high",
                    )
                    break
            if agent.running and bad_params[k] is not None:
                self._fail(
                    k,
                    f"diverged: {bad_params[k]} after {self.n_updates} gradient steps "
                    f"(timestep {agent.timesteps}); the learning rate may be too high",
                )

    # ------------------------------------------------------------------ rollout

    def collect_rollout(self) -> None:
        """``n_steps`` steps of every env, then GAE: SB3's ``collect_rollouts`` for all agents at once."""
        t_start = time.perf_counter()
        k_n, e_n, d_n, a_n = self.n_agents, self.n_envs, self.obs_dim, self.action_dim
        gamma = self.cfg.ppo.gamma
        agent_of_env = np.repeat(np.arange(k_n), e_n)
        new_obs = self._obs
        dones = np.zeros(k_n * e_n, dtype=bool)
        for step in range(self.n_steps):
            with torch.no_grad():
                mean, values = self.policy.forward(torch.from_numpy(self._obs).view(k_n, e_n, d_n))
                scale = torch.ones_like(mean) * self.policy.log_std.exp().unsqueeze(1)  # as SB3
                eps = torch.stack(
                    [torch.empty((e_n, a_n)).normal_(generator=a.generator) for a in self._agents]
                )
                actions_t = mean + eps * scale  # Normal.rsample
                log_probs = _normal_log_prob(actions_t, mean, scale)
            actions = actions_t.numpy().reshape(k_n * e_n, a_n)
            values_np = values.numpy().reshape(k_n * e_n)
            finite = np.isfinite(actions).all(axis=1) & np.isfinite(values_np)
            clipped = np.clip(actions, self._action_low, self._action_high)
            if not finite.all() or self._any_failed:
                self._mark_non_finite(finite, "actions or values")
                failed = np.array([a.failure is not None for a in self._agents])[agent_of_env]
                clipped[failed] = 0.0
            step_obs, rewards, dones, infos = self.env.step(clipped)
            new_obs = np.asarray(step_obs, dtype=np.float32)
            rewards = np.asarray(rewards, dtype=np.float32)
            if not np.isfinite(rewards).all():
                self._mark_non_finite(np.isfinite(rewards), "rewards")
            for agent in self._agents:
                if agent.running:
                    agent.timesteps += e_n
            if dones.any():
                self._on_dones(dones, infos, rewards, gamma)
            self._b_obs[step] = self._obs
            self._b_actions[step] = actions
            self._b_rewards[step] = rewards
            self._b_starts[step] = self._episode_starts
            self._b_values[step] = values_np
            self._b_log_probs[step] = log_probs.numpy().reshape(k_n * e_n)
            self._obs = new_obs
            self._episode_starts = dones
        with torch.no_grad():
            last_values = self.policy.values(torch.from_numpy(new_obs).view(k_n, e_n, d_n))
        self._gae(last_values.numpy().reshape(k_n * e_n), dones)
        self.rollout_s += time.perf_counter() - t_start

    def _mark_non_finite(self, finite_per_env: npt.NDArray[np.bool_], what: str) -> None:
        ok = finite_per_env.reshape(self.n_agents, self.n_envs).all(axis=1)
        for k in np.flatnonzero(~ok).tolist():
            agent = self._agents[k]
            self._fail(
                k,
                f"diverged: {what} hold a NaN or inf at timestep {agent.timesteps}; "
                "the policy or the environment produced a non-finite number",
            )

    def _on_dones(
        self, dones: npt.NDArray[np.bool_], infos: Sequence[dict[str, Any]], rewards: FloatArray, gamma: float
    ) -> None:
        """Record finished episodes of running agents; SB3's timeout bootstrap of truncated ones."""
        now = time.perf_counter() - self._t0
        for i in np.flatnonzero(dones).tolist():
            info = infos[i]
            k = i // self.n_envs
            agent = self._agents[k]
            if info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
                terminal = np.zeros((self.n_agents, 1, self.obs_dim), dtype=np.float32)
                terminal[k, 0] = info["terminal_observation"]
                with torch.no_grad():
                    terminal_value = self.policy.values(torch.from_numpy(terminal))[k, 0]
                rewards[i] += gamma * terminal_value.item()
            if agent.running and "episode" in info:
                record_episode(agent, info, now)

    def _gae(self, last_values: FloatArray, dones: npt.NDArray[np.bool_]) -> None:
        """SB3's ``RolloutBuffer.compute_returns_and_advantage``, column-wise on ``[n_steps, K * n_envs]``."""
        gamma, lam = self.cfg.ppo.gamma, self.cfg.ppo.gae_lambda
        last_gae_lam: Any = 0
        for step in reversed(range(self.n_steps)):
            if step == self.n_steps - 1:
                next_non_terminal = 1.0 - dones.astype(np.float32)
                next_values = last_values
            else:
                next_non_terminal = 1.0 - self._b_starts[step + 1]
                next_values = self._b_values[step + 1]
            delta = self._b_rewards[step] + gamma * next_values * next_non_terminal - self._b_values[step]
            last_gae_lam = delta + gamma * lam * next_non_terminal * last_gae_lam  # eq. (22)
            self._b_advantages[step] = last_gae_lam
        self._b_returns = self._b_advantages + self._b_values

    # ------------------------------------------------------------------ update

    def _per_agent(self, array: FloatArray) -> torch.Tensor:
        """``[n_steps, K * n_envs, ...]`` -> ``[K, n_envs * n_steps, ...]``, SB3's swap_and_flatten order."""
        rest = array.shape[2:]
        a = array.reshape(self.n_steps, self.n_agents, self.n_envs, *rest)
        a = np.moveaxis(a, 0, 2)  # [K, n_envs, n_steps, ...]: sample index env * n_steps + step
        return torch.from_numpy(
            np.ascontiguousarray(a).reshape(self.n_agents, self.n_envs * self.n_steps, *rest)
        )

    def update(self) -> dict[str, list[float]]:
        """SB3's ``PPO.train`` for every agent; returns the ``train/*`` values per agent (SB3's names)."""
        p = self.cfg.ppo
        k_n, d_n, a_n = self.n_agents, self.obs_dim, self.action_dim
        m = self.n_envs * self.n_steps
        columns = [
            self._per_agent(self._b_obs),
            self._per_agent(self._b_actions),
            self._per_agent(self._b_values).unsqueeze(-1),
            self._per_agent(self._b_log_probs).unsqueeze(-1),
            self._per_agent(self._b_advantages).unsqueeze(-1),
            self._per_agent(self._b_returns).unsqueeze(-1),
        ]
        data = torch.cat(columns, dim=-1).reshape(k_n * m, -1)  # one gather per minibatch
        offsets = (np.arange(k_n) * m)[:, None]
        clip = p.clip_range
        losses: list[torch.Tensor] = []  # per minibatch [4, K]: policy, value, entropy, total loss
        log_ratios: list[torch.Tensor] = []  # per minibatch [K, batch]
        last_epoch_start = 0
        for epoch in range(p.n_epochs):
            perms = np.stack([a.shuffle.permutation(m) for a in self._agents]) + offsets
            index = torch.from_numpy(perms)
            if epoch == p.n_epochs - 1:
                last_epoch_start = len(losses)
            for start in range(0, m, p.batch_size):
                batch = data.index_select(0, index[:, start : start + p.batch_size].reshape(-1))
                batch = batch.view(k_n, -1, data.shape[-1])
                obs = batch[..., :d_n]
                actions = batch[..., d_n : d_n + a_n]
                old_log_prob = batch[..., d_n + a_n + 1]
                advantages = batch[..., d_n + a_n + 2]
                returns = batch[..., d_n + a_n + 3]

                mean, values = self.policy.forward(obs)
                scale = self.policy.log_std.exp().unsqueeze(1)  # [K, 1, A]: one std per agent
                log_prob = _normal_log_prob(actions, mean, scale)
                entropy = (_ENTROPY_CONST + torch.log(scale)).sum(dim=-1)  # [K, 1]: the same every sample
                if advantages.shape[1] > 1:
                    advantages = (advantages - advantages.mean(dim=1, keepdim=True)) / (
                        advantages.std(dim=1, keepdim=True) + 1e-8
                    )
                log_ratio = log_prob - old_log_prob
                ratio = torch.exp(log_ratio)
                policy_loss_1 = advantages * ratio
                policy_loss_2 = advantages * torch.clamp(ratio, 1 - clip, 1 + clip)
                policy_loss = -torch.min(policy_loss_1, policy_loss_2).mean(dim=1)  # eq. (20)
                value_loss = ((returns - values) ** 2).mean(dim=1)
                entropy_loss = -entropy.mean(dim=1)
                loss = policy_loss + p.ent_coef * entropy_loss + p.vf_coef * value_loss  # eq. (21)

                self.optimizer.zero_grad()
                torch.autograd.backward(loss.sum())  # agent k's gradient is that of its own loss
                self._clip_grad_norms(p.max_grad_norm)
                self.optimizer.step()
                log_ratios.append(log_ratio.detach())
                losses.append(torch.stack([policy_loss, value_loss, entropy_loss, loss]).detach())
            self.n_updates += 1
        return self._update_stats(losses, log_ratios, last_epoch_start)

    def _clip_grad_norms(self, max_norm: float) -> None:
        """``clip_grad_norm_`` per agent: every gradient of agent k times min(1, max / (norm_k + 1e-6))."""
        grads = [p.grad for p in self.policy.params if p.grad is not None]
        k_n = self.n_agents
        total = torch.linalg.vector_norm(torch.cat([g.reshape(k_n, -1) for g in grads], dim=1), dim=1)
        coef = torch.clamp(max_norm / (total + 1e-6), max=1.0) * self._grad_mask
        torch._foreach_mul_(grads, [coef.view(k_n, *([1] * (g.dim() - 1))) for g in grads])

    def _update_stats(
        self, losses: list[torch.Tensor], log_ratios: list[torch.Tensor], last_epoch_start: int
    ) -> dict[str, list[float]]:
        """SB3's logged ``train/*`` values per agent, from the per-minibatch losses and log ratios."""
        clip = self.cfg.ppo.clip_range
        with torch.no_grad():
            stacked = torch.stack(losses).double()  # [n_minibatches, 4, K]
            # SB3's per-minibatch means, then their mean; one stack per group of equal minibatch sizes
            kl, clipped = [], []
            start = 0
            while start < len(log_ratios):
                end = start
                while end < len(log_ratios) and log_ratios[end].shape == log_ratios[start].shape:
                    end += 1
                log_ratio = torch.stack(log_ratios[start:end])  # [n, K, batch]
                kl.append(((torch.exp(log_ratio) - 1) - log_ratio).mean(dim=2))
                clipped.append(((torch.exp(log_ratio) - 1).abs() > clip).float().mean(dim=2))
                start = end
            approx_kl = torch.cat(kl)[last_epoch_start:].double().mean(dim=0)  # SB3: the last epoch's
            clip_fraction = torch.cat(clipped).double().mean(dim=0)
        per_agent = {
            "policy_gradient_loss": stacked[:, 0].mean(dim=0),
            "value_loss": stacked[:, 1].mean(dim=0),
            "entropy_loss": stacked[:, 2].mean(dim=0),
            "loss": stacked[-1, 3],  # SB3 logs the last minibatch's loss
            "approx_kl": approx_kl,
            "clip_fraction": clip_fraction,
        }
        out = {name: [float(v) for v in values] for name, values in per_agent.items()}
        values_np = self._per_agent(self._b_values).numpy()
        returns_np = self._per_agent(self._b_returns).numpy()
        explained = []
        for k in range(self.n_agents):
            var_y = np.var(returns_np[k])
            ev = math.nan if var_y == 0 else float(1 - np.var(returns_np[k] - values_np[k]) / var_y)
            explained.append(ev)
        with torch.no_grad():
            std = self.policy.log_std.exp().mean(dim=1)
        out["std"] = [float(v) for v in std]
        for k, agent in enumerate(self._agents):
            if agent.running:
                agent.last_losses = {name: values[k] for name, values in out.items()}
                agent.last_losses["explained_variance"] = explained[k]
        return out

    # ------------------------------------------------------------------ training loop

    def iterate(self) -> None:
        """One rollout and one update of every agent, then the divergence check (one SB3 iteration)."""
        if self.num_timesteps == 0:
            self._t0 = time.perf_counter()
        self.collect_rollout()
        self.num_timesteps += self.n_steps * self.n_envs
        self._check_update(self.update())

    def learn(self, total_timesteps: int, max_episodes: int | None = None) -> None:
        """Iterate until each agent has ``total_timesteps`` env steps (SB3's ``learn`` budget), then stop all.

        With ``max_episodes``, an agent stops at the start of the first rollout after that many of its
        episodes ended, and only its first ``max_episodes`` episodes are kept (as the episode recorder
        of ``workbench.agents`` does); the others go on. Training ends when every agent has stopped or
        failed; then each agent's parameters and Adam moments go into its SB3 model.
        """
        if total_timesteps <= 0:
            raise ValueError(f"total_timesteps must be positive, got {total_timesteps}")
        if max_episodes is not None and max_episodes <= 0:
            raise ValueError(f"max_episodes must be positive, got {max_episodes}")
        self._max_episodes = max_episodes
        while self.num_timesteps < total_timesteps and any(self.running):
            raise_if_terminated()  # a termination signal a finaliser swallowed (workbench.agents.callbacks)
            if max_episodes is not None:
                for k, agent in enumerate(self._agents):
                    if agent.running and len(agent.rewards) >= max_episodes:
                        self._finish(k)
                if not any(self.running):
                    break
            self.iterate()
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
    experts: Sequence[PPO | None] | None = None,
    init: Literal["expert", "hidden"] = "expert",
    save_dir: str | Path | None = None,
) -> list[AgentResult]:
    """Train ``len(seeds)`` PPO agents at once: agent ``k`` on ``cycles_per_agent[k]`` with ``seeds[k]``.

    ``total_timesteps`` is each agent's budget of env steps (SB3's ``learn(total_timesteps)``);
    ``max_episodes`` also stops an agent after that many episodes; ``experts`` initialises agents
    from SB3 models (``init``: every tensor or the hidden layers only). Cycles may be ids of the
    data layer (``cfg.data.dataset``) or :class:`Cycle` objects. Returns one :class:`AgentResult` per
    agent, in ``seeds`` order; a diverged agent is FAILED with its reason and the others go on.
    """
    cycles = resolve_cycles(cfg, cycles_per_agent)
    trainer = VectorisedPPO(cfg, cycles, seeds, experts=experts, init=init)
    trainer.learn(total_timesteps, max_episodes)
    return trainer.results(save_dir)
