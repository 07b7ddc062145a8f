"""Behaviour cloning of the DP optimum (not in the paper): ``agent.algo = "dp-clone"`` (the clone alone)
and ``ppo.pretrain = "dp-bc"`` (PPO after the clone), with the ``[clone]`` options.

Why: an expert learns from scratch on long horizons, while the DP optimum of every source cycle is known
in about a second. Starting PPO from a policy that already acts like DP, and from a critic that already
values those actions, spends the PPO budget on refining instead of finding.

What is cloned. For each source cycle and each initial SOC of ``clone.initial_socs`` the DP optimum from
that SOC (:func:`~workbench.baselines.dp.dp_trajectory`, cached on disk as for the yardstick; eq. (7)'s
DP, or the one ``clone.dp_objective`` / ``clone.dp_soc_penalty_scale`` name) gives the engine torque
per step; the action map's inverse (:func:`~workbench.envs.engine_torque_to_action`) turns each into an
action. Those actions are stepped open-loop through the training env started at the same SOC
(:class:`~workbench.envs.BatchedHybridEnv`, wrapped in :class:`~workbench.agents.reward.TrainingReward`
as PPO's is), which yields the observations the policy will see and the training rewards. Several
initial SOCs show the clone how DP recovers SOC_ref from off its own path. The DP is non-causal, so a
causal policy of (speed, acceleration, SOC) learns its mean (``"mse"``), median (``"l1"``) or a
quantile of its action per state (``clone.action_loss``): the action error does not go to 0.

DAgger (``clone.dagger_rounds``; Ross, Gordon and Bagnell, 2011): each round rolls the clone out closed
loop on every source cycle from each initial SOC (:func:`roll_out`), labels every visited (step, SOC)
with the action of that cycle's DP policy there (:func:`dp_policies`: stage cost plus the solved
cost-to-go, defined at every SOC node), adds those rows and refits the aggregate from the current
weights; a DAgger row's value target is the discounted return of the clone's own rollout.

The loss, per minibatch: the action loss (:func:`action_loss`) of the policy's mean action
(``mlp_extractor`` -> ``action_net``) to the DP action plus MSE of the value (``value_net``) to the
discounted return under ``ppo.gamma`` of the training rewards (``G = 0`` past the cycle's end, as PPO's
returns). Actor and critic are separate networks, so the sum trains each on its own term. Adam at
``clone.learning_rate`` for ``clone.epochs`` passes in minibatches of ``clone.batch_size``; ``log_std``
stays at ``log_std_init``. The permutations come from ``numpy.random.default_rng(seed)`` and no global RNG is
touched, so PPO after the clone draws exactly what it would have drawn without it (the vectorised trainer's
group = alone identity holds).

The screens behind every default and option (fit, initial SOCs, DAgger, loss, labelling DP), with their
commands, dates and numbers: ``docs/evidence/dp-cloning-screens.md``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from typing import cast

import numpy as np
import numpy.typing as npt
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy

from workbench.agents.activations import numpy_tanh
from workbench.agents.reward import with_training_reward
from workbench.baselines._actions import Controller
from workbench.baselines.dp import dp_trajectory, solve
from workbench.config import CloneConfig, ConfigError, EnvConfig, WorkbenchConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.envs import BatchedHybridEnv, engine_torque_to_action

FloatArray = npt.NDArray[np.float32]


# The [clone] fields that say which demonstrations are made (read by TD3+BC too), not how they are fitted.
DEMONSTRATION_FIELDS = ("initial_socs", "dp_objective", "dp_soc_penalty_scale")


def check_training_pretrain(cfg: WorkbenchConfig) -> None:
    """A training run's check (:func:`check_pretrain` when it clones), and any ``clone.*`` value off its
    default refused when nothing reads it (neither ``agent.algo = "dp-clone"`` nor ``ppo.pretrain =
    "dp-bc"``; ``clone.fine_tune``: only the former; with ``offline.method``, only the
    :data:`DEMONSTRATION_FIELDS`): it would be part of the run's keys, so the same run would be stored
    twice (a :class:`ConfigError` naming field and value)."""
    clones = cfg.agent.algo == "dp-clone" or cfg.ppo.pretrain == "dp-bc"
    offline = cfg.offline.method != "none"
    default = CloneConfig()
    for field in dataclasses.fields(CloneConfig):
        value = getattr(cfg.clone, field.name)
        if value == getattr(default, field.name):
            continue
        if offline and not clones:
            if field.name in DEMONSTRATION_FIELDS:
                continue
            raise ConfigError(
                f"clone.{field.name} = {value!r} fits the clone, which offline.method = "
                f"{cfg.offline.method!r} does not train (it reads only clone."
                f"{', clone.'.join(DEMONSTRATION_FIELDS)}: which demonstrations); leave it at its default"
            )
        if field.name == "fine_tune" and cfg.agent.algo != "dp-clone":
            raise ConfigError(
                f"clone.fine_tune = {value!r} applies only to agent.algo = 'dp-clone' (its students), got "
                f"agent.algo = {cfg.agent.algo!r}; leave it at its default"
            )
        if not clones:
            raise ConfigError(
                f"clone.{field.name} = {value!r} applies only to agent.algo = 'dp-clone' or ppo.pretrain "
                f"= 'dp-bc', got agent.algo = {cfg.agent.algo!r} and ppo.pretrain = 'none' (nothing reads "
                "it there; leave it at its default)"
            )
    if clones or offline:
        check_pretrain(cfg)


def check_pretrain(cfg: WorkbenchConfig) -> None:
    """Reject ``clone.*`` values the cloning cannot run (a :class:`ConfigError` naming field and value)."""
    _check_fit(cfg.clone)
    socs = cfg.clone.initial_socs
    if not socs:
        raise ConfigError("clone.initial_socs: must list at least one initial SOC, got ()")
    b = load_powertrain(cfg.env.vehicle).params.battery
    for soc in socs:
        if not (math.isfinite(soc) and b.soc_min <= soc <= b.soc_max):
            raise ConfigError(
                f"clone.initial_socs: every initial SOC must lie within the {cfg.env.vehicle!r} vehicle's "
                f"SOC bounds [{b.soc_min}, {b.soc_max}], got {soc} in {socs}"
            )


def _check_fit(fit: CloneConfig) -> None:
    """The fit's own fields (:func:`clone` needs no env)."""
    if fit.epochs < 1:
        raise ConfigError(f"clone.epochs: must be a positive integer, got {fit.epochs}")
    if fit.batch_size < 1:
        raise ConfigError(f"clone.batch_size: must be a positive integer, got {fit.batch_size}")
    if not 0.0 < fit.action_quantile < 1.0:
        raise ConfigError(f"clone.action_quantile: must lie in (0, 1), got {fit.action_quantile}")
    if fit.action_quantile != 0.5 and fit.action_loss != "quantile":
        raise ConfigError(
            f"clone.action_quantile = {fit.action_quantile} applies only to clone.action_loss = "
            f"'quantile', got {fit.action_loss!r}"
        )
    scale = fit.dp_soc_penalty_scale
    if not (math.isfinite(scale) and scale >= 0.0):
        raise ConfigError(f"clone.dp_soc_penalty_scale: must be a finite number >= 0, got {scale}")
    if scale != 1.0 and fit.dp_objective != "reward":
        raise ConfigError(
            f"clone.dp_soc_penalty_scale = {scale} applies only to clone.dp_objective = 'reward' (the "
            f"fuel objective has no SOC penalty), got {fit.dp_objective!r}"
        )
    if fit.dagger_rounds < 0:
        raise ConfigError(f"clone.dagger_rounds: must be 0 or a positive integer, got {fit.dagger_rounds}")
    if not (math.isfinite(fit.learning_rate) and fit.learning_rate > 0.0):
        raise ConfigError(f"clone.learning_rate: must be a finite number > 0, got {fit.learning_rate}")


@dataclasses.dataclass(frozen=True)
class Demonstrations:
    """The DP optimum stepped through the training env: one row per step of every demonstration (a
    source cycle from one initial SOC).

    ``observations`` (n, 3) as the policy sees them, ``actions`` (n, 1) the DP's in the action box,
    ``returns`` (n,) the discounted training-reward returns under ``ppo.gamma``; ``cycle_ids``,
    ``initial_socs`` and ``lengths`` (rows per demonstration, in order) say which rows are which.
    """

    observations: FloatArray
    actions: FloatArray
    returns: FloatArray
    cycle_ids: tuple[str, ...]
    initial_socs: tuple[float, ...]
    lengths: tuple[int, ...]

    @property
    def n_samples(self) -> int:
        return int(self.actions.shape[0])


def _terminal_bound(cfg: WorkbenchConfig) -> float | None:
    """The cloned DP's terminal bound: none for eq. (7)'s, ``soc_N >= soc_ref`` for the fuel objective."""
    return cfg.env.soc_ref if cfg.clone.dp_objective == "fuel" else None


def _labeller_env(env: EnvConfig, cfg: WorkbenchConfig) -> EnvConfig:
    """The env config the cloned DP solves: ``env`` with eq. (7)'s lambda scaled by
    ``clone.dp_soc_penalty_scale`` (an equal config, so the same DP cache entry, at scale 1)."""
    return dataclasses.replace(
        env, soc_penalty_weight=env.soc_penalty_weight * cfg.clone.dp_soc_penalty_scale
    )


def dp_actions(
    cycle: Cycle, cfg: WorkbenchConfig, initial_soc: float | None = None
) -> npt.NDArray[np.float64]:
    """The actions of the DP optimum of ``cfg.clone.dp_objective`` on ``cycle`` for ``cfg.env`` (its
    applied torques, inverted), from ``initial_soc`` (default ``cfg.env.initial_soc``; the DP's cache
    key holds it and the terminal bound)."""
    env = cfg.env if initial_soc is None else dataclasses.replace(cfg.env, initial_soc=initial_soc)
    labeller = _labeller_env(env, cfg)
    trajectory = dp_trajectory(cycle, labeller, cfg.clone.dp_objective, min_final_soc=_terminal_bound(cfg))
    torque_nm = trajectory["engine_torque_nm"].to_numpy()
    return np.asarray(engine_torque_to_action(torque_nm, cfg.env), dtype=np.float64)


def dp_demonstrations(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> Demonstrations:
    """The DP actions of ``cycles`` from each of ``cfg.clone.initial_socs``, stepped through the training
    env of ``cfg`` started at that SOC (module docstring); SOC by SOC, cycles in order within each."""
    if not cycles:
        raise ValueError("dp-bc needs at least one source cycle")
    check_pretrain(cfg)
    return concatenate([_demonstrations_from(cycles, cfg, soc) for soc in cfg.clone.initial_socs])


def _demonstrations_from(cycles: Sequence[Cycle], cfg: WorkbenchConfig, initial_soc: float) -> Demonstrations:
    """The demonstrations of ``cycles`` from ``initial_soc``: one env per cycle, all started there (the
    env config's ``initial_soc``; SOC_ref and the rest of eq. (7) stay ``cfg.env``'s)."""
    roll = dp_rollout(cycles, cfg, initial_soc)
    return roll.demonstrations(roll.actions, cfg.ppo.gamma)


def dp_rollout(cycles: Sequence[Cycle], cfg: WorkbenchConfig, initial_soc: float) -> Rollout:
    """The DP actions of ``cycles`` from ``initial_soc`` stepped open loop through the training env (one
    env per cycle): what the clone's demonstrations and TD3+BC's transitions
    (:mod:`workbench.agents.offline`) are made of. Steps past a cycle's end act -1 (the env restarts
    that cycle; those rows are not demonstrations)."""
    actions = [dp_actions(c, cfg, initial_soc) for c in cycles]
    horizon = max(a.size for a in actions)
    table = np.full((horizon, len(cycles)), -1.0)
    for i, a in enumerate(actions):
        table[: a.size, i] = a
    return roll_out(cycles, cfg, initial_soc, lambda t, _obs: table[t])


@dataclasses.dataclass(frozen=True)
class Rollout:
    """Steps ``t`` x envs of one closed- or open-loop rollout (one env per cycle, from one SOC)."""

    cycles: tuple[Cycle, ...]
    initial_soc: float
    observations: FloatArray  # (horizon, n, obs_dim), as the policy saw them
    actions: npt.NDArray[np.float64]  # (horizon, n): applied
    rewards: npt.NDArray[np.float64]  # (horizon, n): training rewards
    socs: npt.NDArray[np.float64]  # (horizon, n): SOC at the start of each step

    def demonstrations(self, labels: npt.NDArray[np.float64], gamma: float) -> Demonstrations:
        """Rows ``t < cycle.duration_s`` of every env with action ``labels[t, i]`` and the discounted return
        of the training rewards from ``t`` under ``gamma`` (0 past the cycle's end, as PPO's)."""
        parts: list[tuple[FloatArray, FloatArray, FloatArray]] = []
        for i, cycle in enumerate(self.cycles):
            length = cycle.duration_s
            ret = np.zeros(length)
            acc = 0.0
            for t in range(length - 1, -1, -1):
                acc = float(self.rewards[t, i]) + gamma * acc
                ret[t] = acc
            parts.append(
                (
                    self.observations[:length, i],
                    labels[:length, i, None].astype(np.float32),
                    ret.astype(np.float32),
                )
            )
        return Demonstrations(
            observations=np.concatenate([p[0] for p in parts]),
            actions=np.concatenate([p[1] for p in parts]),
            returns=np.concatenate([p[2] for p in parts]),
            cycle_ids=tuple(c.cycle_id for c in self.cycles),
            initial_socs=(self.initial_soc,) * len(self.cycles),
            lengths=tuple(c.duration_s for c in self.cycles),
        )


def roll_out(
    cycles: Sequence[Cycle],
    cfg: WorkbenchConfig,
    initial_soc: float,
    act: Callable[[int, FloatArray], npt.NDArray[np.float64]],
) -> Rollout:
    """Step the training env of ``cfg`` (one env per cycle, started at ``initial_soc``) for the longest
    cycle's steps with actions ``act(t, observations)`` (n,) and record what it saw."""
    env_cfg = dataclasses.replace(cfg.env, initial_soc=initial_soc)
    base = BatchedHybridEnv([[c] for c in cycles], env_cfg)
    env = with_training_reward(base, cfg.ppo)
    n, horizon = len(cycles), max(c.duration_s for c in cycles)
    obs_dim = int(np.prod(env.observation_space.shape or (1,)))
    obs_t = np.zeros((horizon, n, obs_dim), dtype=np.float32)
    act_t, rew_t, soc_t = np.zeros((horizon, n)), np.zeros((horizon, n)), np.zeros((horizon, n))
    obs = cast(FloatArray, env.reset())  # a Box env's observations: one array
    for t in range(horizon):
        obs_t[t] = obs
        soc_t[t] = base.soc
        act_t[t] = act(t, obs)
        next_obs, reward, _, _ = env.step(act_t[t].reshape(n, 1))
        obs = cast(FloatArray, next_obs)
        rew_t[t] = reward
    return Rollout(tuple(cycles), initial_soc, obs_t, act_t, rew_t, soc_t)


def dp_policies(cycles: Sequence[Cycle], cfg: WorkbenchConfig) -> list[Controller]:
    """The policy of the DP optimum of ``cfg.clone.dp_objective`` (and its terminal bound) on each cycle
    at any (step, SOC): the torque that minimises stage cost plus cost-to-go
    (:meth:`~workbench.baselines.dp.DpSolution.controller`, the default grid, as :func:`dp_actions`'s
    trajectories). The cost-to-go does not depend on the initial SOC."""
    objective, bound, env = cfg.clone.dp_objective, _terminal_bound(cfg), _labeller_env(cfg.env, cfg)
    return [solve(c, env, objective=objective, min_final_soc=bound).controller() for c in cycles]


def dagger_demonstrations(
    policy: ActorCriticPolicy, cycles: Sequence[Cycle], cfg: WorkbenchConfig, policies: Sequence[Controller]
) -> Demonstrations:
    """One DAgger round: ``policy``'s mean action (clipped to the box) rolled out closed loop on
    ``cycles`` from each of ``cfg.clone.initial_socs``; every visited (step, SOC) labelled with the
    action of the DP policy of its cycle (``policies``, from :func:`dp_policies`) there. The returns are
    those of ``policy``'s own rollout: the critic learns the value of the clone where it goes."""

    def mean_action(_t: int, obs: FloatArray) -> npt.NDArray[np.float64]:
        with torch.no_grad():
            mean, _ = _heads(policy, torch.as_tensor(obs))
        return np.clip(mean.numpy()[:, 0].astype(np.float64), -1.0, 1.0)

    parts = []
    policy.set_training_mode(False)
    with numpy_tanh(policy):
        for soc in cfg.clone.initial_socs:
            roll = roll_out(cycles, cfg, soc, mean_action)
            parts.append(roll.demonstrations(dp_labels(roll, policies, cfg), cfg.ppo.gamma))
    return concatenate(parts)


def dp_labels(roll: Rollout, policies: Sequence[Controller], cfg: WorkbenchConfig) -> npt.NDArray[np.float64]:
    """(horizon, n) actions of the DP policy of each env's cycle at the (step, SOC) the rollout visited,
    through the action map's inverse; -1 past a cycle's end (rows :meth:`Rollout.demonstrations` drops)."""
    labels = np.full_like(roll.actions, -1.0)
    for i, (cycle, dp) in enumerate(zip(roll.cycles, policies, strict=True)):
        torque_nm = np.array([dp(t, float(roll.socs[t, i])) for t in range(cycle.duration_s)])
        labels[: cycle.duration_s, i] = engine_torque_to_action(torque_nm, cfg.env)
    return labels


def concatenate(parts: Sequence[Demonstrations]) -> Demonstrations:
    """The rows of ``parts`` in order, as one set."""
    return Demonstrations(
        observations=np.concatenate([p.observations for p in parts]),
        actions=np.concatenate([p.actions for p in parts]),
        returns=np.concatenate([p.returns for p in parts]),
        cycle_ids=tuple(c for p in parts for c in p.cycle_ids),
        initial_socs=tuple(s for p in parts for s in p.initial_socs),
        lengths=tuple(n for p in parts for n in p.lengths),
    )


@dataclasses.dataclass(frozen=True)
class CloneStats:
    """How the clone fits its demonstrations after cloning, before PPO: the RMSE of the mean action to
    the DP action, the value MSE to the returns (training-reward units), the rows and the wall-clock
    (demonstrations and fit)."""

    action_rmse: float
    value_loss: float
    samples: int
    wall_s: float
    dagger_rounds: int = 0
    dagger_samples: int = 0  # of ``samples``, the rows the DAgger rounds added

    def metrics(self) -> dict[str, float]:
        """The MLflow metrics of a cloned run (``bc/*``; ``bc/dagger_*`` with DAgger rounds)."""
        out = {
            "bc/action_rmse": self.action_rmse,
            "bc/value_loss": self.value_loss,
            "bc/samples": float(self.samples),
            "bc/wall_s": self.wall_s,
        }
        if self.dagger_rounds:
            out |= {
                "bc/dagger_rounds": float(self.dagger_rounds),
                "bc/dagger_samples": float(self.dagger_samples),
            }
        return out


def _heads(policy: ActorCriticPolicy, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The policy's mean action (n, 1) and value (n,) of ``obs``, as SB3's ``forward`` computes them."""
    features = policy.extract_features(obs)
    latent_pi, latent_vf = policy.mlp_extractor(features)
    return policy.action_net(latent_pi), policy.value_net(latent_vf).flatten()


def fit_errors(policy: ActorCriticPolicy, demos: Demonstrations) -> tuple[float, float]:
    """(action RMSE, value MSE) of ``policy`` over every row of ``demos``."""
    with torch.no_grad():
        mean, value = _heads(policy, torch.as_tensor(demos.observations))
        action_mse = torch.mean((mean - torch.as_tensor(demos.actions)) ** 2)
        value_mse = torch.mean((value - torch.as_tensor(demos.returns)) ** 2)
    return math.sqrt(float(action_mse)), float(value_mse)


def action_loss(mean: torch.Tensor, target: torch.Tensor, fit: CloneConfig) -> torch.Tensor:
    """The clone's action loss of ``clone.action_loss``: MSE, mean absolute error, or the pinball loss
    ``mean(max(q e, (q - 1) e))`` of ``e = target - mean`` at ``q = clone.action_quantile``."""
    error = target - mean
    if fit.action_loss == "l1":
        return torch.mean(error.abs())
    if fit.action_loss == "quantile":
        q = fit.action_quantile
        return torch.mean(torch.maximum(q * error, (q - 1.0) * error))
    return torch.mean(error**2)


def clone(
    policy: ActorCriticPolicy, demos: Demonstrations, fit: CloneConfig, seed: int
) -> tuple[float, float]:
    """Fit ``policy``'s mean action and value to ``demos`` in place (module docstring); returns
    :func:`fit_errors` after the fit. ``log_std`` is not trained."""
    _check_fit(fit)
    params = [p for name, p in policy.named_parameters() if name != "log_std"]
    optimizer = torch.optim.Adam(params, lr=fit.learning_rate, fused=True)
    obs = torch.as_tensor(demos.observations)
    actions = torch.as_tensor(demos.actions)
    returns = torch.as_tensor(demos.returns)
    rng = np.random.default_rng(seed)
    n, batch = demos.n_samples, fit.batch_size
    with numpy_tanh(policy):
        policy.set_training_mode(True)
        for _ in range(fit.epochs):
            order = torch.as_tensor(rng.permutation(n))
            for start in range(0, n, batch):
                idx = order[start : start + batch]
                mean, value = _heads(policy, obs[idx])
                loss = action_loss(mean, actions[idx], fit) + torch.mean((value - returns[idx]) ** 2)
                optimizer.zero_grad()
                loss.backward()  # type: ignore[no-untyped-call]
                optimizer.step()
        policy.set_training_mode(False)
        return fit_errors(policy, demos)


def pretrain(model: PPO, cycles: Sequence[Cycle], cfg: WorkbenchConfig, seed: int) -> CloneStats:
    """``cfg.ppo.pretrain = "dp-bc"`` on ``model`` (a fresh :func:`~workbench.agents.ppo.build_model`):
    the DP demonstrations of ``cycles``, cloned into its policy with ``seed``."""
    t0 = time.perf_counter()
    demos = dp_demonstrations(cycles, cfg)
    action_rmse, value_loss = clone(model.policy, demos, cfg.clone, seed)
    rounds = cfg.clone.dagger_rounds
    first = demos.n_samples
    if rounds:
        policies = dp_policies(cycles, cfg)
        for _ in range(rounds):  # each round refits the aggregate from the weights the last one left
            demos = concatenate([demos, dagger_demonstrations(model.policy, cycles, cfg, policies)])
            action_rmse, value_loss = clone(model.policy, demos, cfg.clone, seed)
    return CloneStats(
        action_rmse, value_loss, demos.n_samples, time.perf_counter() - t0, rounds, demos.n_samples - first
    )
