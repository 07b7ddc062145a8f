"""Behaviour cloning of the DP optimum before PPO: ``ppo.pretrain = "dp-bc"`` (not in the paper).

Why (issue 17): an expert learns from scratch on long horizons, while the DP optimum of every source
cycle is known in about a second. Starting PPO from a policy that already acts like DP, and from a critic
that already values those actions, spends the PPO budget on refining instead of finding.

What is cloned. For each source cycle and each initial SOC of ``ppo.bc_initial_socs`` the eq. (7) DP
optimum from that SOC (:func:`~workbench.baselines.dp.dp_trajectory`, objective ``reward``, cached on disk
as for the yardstick; the cache key holds the env config's ``initial_soc``) gives the engine torque it
applied per step; the action map's inverse (:func:`~workbench.envs.engine_torque_to_action`, the one the
DP/env identity test steps through every map) turns each into an action in the box. Those actions are
stepped open-loop through the training env started at the same SOC (:class:`~workbench.envs.BatchedHybridEnv`
over the config with that ``initial_soc``, one env per cycle, wrapped in
:class:`~workbench.agents.reward.TrainingReward` as PPO's is; SOC_ref and the rest of eq. (7) unchanged),
which yields the observations the policy will see (SOC option and normalisation included) and the
training rewards (``reward_scale`` and the charge credit). The DP itself is non-causal (it knows the
cycle ahead), so a causal policy of (speed, acceleration, SOC) can only learn its mean action per state:
the clone's action RMSE does not go to 0.

Why several initial SOCs. Demonstrations from ``env.initial_soc`` alone (0.65 = SOC_ref) stay on the DP's
own SOC path, so closed loop the clone, once off that path, meets states it never saw: it drifted to
SOC 0.42 on TDC1 and paid eq. (7)'s penalty. A DP started at 0.55 charges back to about SOC_ref within
the cycle and one started at 0.75 discharges, and that recovery is what the clone learns from them.
Measured, the clone alone (no PPO) on the 20 source cycles of the leaderboard's expert split (n_source 20,
include_targets false, seed 0), ppo_tuned.toml with the power map, the default fit (10 epochs / 512 /
1e-2), deterministic closed-loop rollouts from SOC 0.65; per cell the SOC-corrected fuel gap
``gap_to_dp_pct`` / eq. (7) ``reward_gap_to_dp_pct`` / final SOC, network seeds 0 and 1 ("0.55-0.75, 5":
0.55, 0.60, 0.65, 0.70, 0.75, the default):

  SOCs                 seed RMSE  TDC1                TDC2              4113492_1_002     4108468_1_028
  0.65 (earlier)       0    0.071 1.5 / 38,579 / 0.42 0.6 / 74 / 0.70   0.4 / 412 / 0.63  0.2 / 21,811 / 0.36
  0.65 (earlier)       1    0.078 2.8 / 34,972 / 0.44 1.0 / 143 / 0.68  0.9 / 570 / 0.62  0.5 / 24,374 / 0.34
  0.55, 0.65, 0.75     0    0.065 2.1 / 75 / 0.649    0.6 / 6.4 / 0.659 1.0 / 9.6 / 0.653 2.9 / 102 / 0.644
  0.55, 0.65, 0.75     1    0.068 1.8 / 128 / 0.645   0.6 / 8.8 / 0.663 0.9 / 26 / 0.654  2.5 / 172 / 0.640
  0.55-0.75, 5 (dflt)  0    0.062 2.2 / 48 / 0.651    0.5 / 3.4 / 0.663 1.2 / 8.2 / 0.654 3.2 / 63 / 0.648
  0.55-0.75, 5 (dflt)  1    0.061 2.0 / 50 / 0.649    0.5 / 4.2 / 0.666 0.8 / 10 / 0.656  3.1 / 64 / 0.647

(RMSE: the mean action's to the DP action over the set's own demonstrations; over the 0.65 ones alone it
is the same within 0.004.) From 0.65 alone the clone's fuel is close to DP's but its SOC drifts, and eq.
(7) on TDC1 is -71,200 against DP's -184; with the five SOCs every final SOC is within 0.016 of SOC_ref
and TDC1 scores -272. The three-SOC set is as good on fuel but its eq. (7) gaps are 1.2-2.7x the
five's. The cost: five times the rows, so demonstrations 12-18 s and fit 16-19 s instead of 3-5 s and
3-6 s (cached DP, the shared machine under load); cold, the 80 extra DP solves took 2-12 s each.
The TDCs are not source cycles of this split; TDC1 is of the same driver as 4108468_1_028.

DAgger rounds (``ppo.bc_dagger_rounds``, default 0). The demonstrations from several SOCs still lie on
DP paths; closed loop, the clone's own errors take it to states no DP path visits, and there it has no
data (the drift above). DAgger (Ross, Gordon and Bagnell, 2011) asks the expert about exactly those
states: each round rolls the clone's mean action out closed loop on every source cycle from each
initial SOC (:func:`roll_out`), labels every visited (step, SOC) with the action the DP policy of that
cycle takes there (:func:`dp_policies`: stage cost plus the solved cost-to-go, which is defined at every
SOC node, so the DP is an expert one can query anywhere), adds those rows to the demonstrations and fits
the aggregate again from the current weights. The value target of a DAgger row is the discounted return
of the clone's own rollout. Costs per round: one closed-loop rollout per initial SOC and one DP query
per visited step, plus the refit over the grown set; the 20 DP solves once per expert.
Measured, the clone alone (no PPO), zero-shot, on the leaderboard's expert splits n20-excl-s0..s4
(network seed = split seed, the tuned config with the power map), ``gap_to_dp_pct`` mean over the five
seeds on TDC1 / TDC2 / the 10 held-out cycles: 0 rounds 2.09 / 0.48 / 0.44 %, 2 rounds 2.24 / 0.49 /
0.41 % (paired per-seed differences +0.15, +0.01, -0.035, none significant at 95 %); pretraining took
57-113 s instead of 17-26 s on the loaded 2-core machine. It does not close the gap to A-ECMS on TDC1
(1.84 %): the clone's TDC1 deficit is not its own state distribution.

The action loss (``ppo.bc_action_loss``, default ``"mse"``). DP's actions are bimodal in the power map:
engine off (-1) or running on the OOL, mostly at 6-15 kW on a low-power cycle. In states where DP runs
the engine in some demonstrations and stops it in others, MSE fits their mean, a low running power that
DP never chooses (or a late start). ``"l1"`` fits the conditional median instead, which lies on the
majority's side. Measured with the screen above (clone alone, zero-shot, splits n20-excl-s0..s4,
network seed = split seed), ``gap_to_dp_pct`` mean over the five seeds on TDC1 / TDC2 / held-out mean,
with the paired per-seed difference to MSE and its two-sided p-value:
  MSE (default)        2.09 / 0.48 / 0.44 %
  L1                   0.69 / 0.34 / 0.22 %  (-1.40, p = 2e-6; -0.14, p = 0.064; -0.23, p = 0.005)
  L1 + 2 DAgger rounds 2.46 / 0.36 / 0.30 %  (+0.37, p = 0.055; -0.12, p = 0.014; -0.14, p = 0.006)
  quantile 0.6         0.65 / 0.38 / 0.29 %  (-1.44, p = 3e-5; -0.10, p = 0.033; -0.15, p = 0.10)
  quantile 0.7         0.65 / 0.44 / 0.37 %  (-1.43, p = 5e-5; -0.04, p = 0.48; -0.07, p = 0.19)
  MSE, power history 60 s (``env.power_history_s``)  2.02 / 0.46 / 0.42 %  (none significant)
  MSE, power history 300 s                           2.01 / 0.48 / 0.43 %  (none significant)
The median clone does not sustain the charge on TDC1: it ends at SOC 0.48-0.56 (MSE: 0.64-0.65;
every other cycle 0.55-0.74). Its gap is at that same final SOC, and the depletion is no discount: A-ECMS
steered to a lower final SOC on TDC1 is further from the yardstick, not closer (0.65: 1.84 %; 0.62, 0.59,
0.56: 2.45, 2.63, 2.67 % under eq. (7); 1.38 % and 2.04-2.08 % under the fuel objective). eq. (7)'s
penalty for the SOC below SOC_ref is in its ``reward_gap_to_dp_pct``. DAgger labels those low SOCs with
DP's charging actions and so restores the charge (every final SOC >= 0.65), and TDC1 goes back to the
MSE clone's level. A quantile above the median leans to charging: at 0.6 TDC1 ends at SOC 0.56-0.62, at
0.7 at 0.58-0.65 (its seed 2 at 0.654 and 0.84 %: a sharp clone can hold the charge and stay within 1 %
of DP there), while TDC2 rises to 0.68-0.74. On the training side alone (each clone rolled out on its
own 20 source cycles from SOC 0.65; mean |final SOC - 0.65| over seeds 0-4): MSE 0.019, L1 0.058,
quantile 0.6 0.047, 0.7 0.056, 0.8 0.116; final SOCs 0.64-0.78 for MSE, 0.37-0.83 for L1, 0.48-0.87 at
0.6. So the sharper fits trade SOC tracking for fuel, in both directions, on the cycles they learned
from; no quantile tracks SOC_ref as the mean does. The quantiles are not leaderboard rows: they were
screened on the evaluated cycles, and chosen by the training-side rule (0.6) they add nothing over L1.

Which DP is cloned (``ppo.bc_dp_objective``, ``ppo.bc_dp_soc_penalty_scale``). DAgger's labels come
from the cloned DP's policy, and eq. (7)'s DP, asked at a low SOC, charges steeply: its penalty
``lambda min(soc - soc_ref, 0)^2`` at lambda = 1000 costs every second below SOC_ref. That is why the
median clone's DAgger rounds restore the charge and lose TDC1's fuel. ``"fuel"`` clones the least-fuel DP
that ends at SOC >= SOC_ref from each initial SOC (the yardstick's objective; from SOC_ref it is the
charge-sustaining yardstick DP itself) and asks its policy; a scale below 1 keeps eq. (7)'s DP with
lambda times the scale, so the DP still pulls SOC back at every step, a time-independent pull a causal
clone can learn, but less steeply. Measured with the screen above (:mod:`workbench.agents.clone_screen`,
the median loss, 2 DAgger rounds, splits n20-excl-s0..s4), ``gap_to_dp_pct`` TDC1 / TDC2 / held-out mean,
mean final SOC on TDC1 [range over seeds], training-side mean ``|final SOC - 0.65|`` on the source cycles:
  eq. (7), lambda 1000 (the default)  2.46 / 0.36 / 0.30 %  0.654               (session 6)
  lambda x 0.1 (100)                  1.61 / 0.34 / 0.26 %  0.647 [0.646, 0.649] 0.027
  lambda x 0.05 (50)                  1.34 / 0.29 / 0.21 %  0.644 [0.642, 0.649] 0.030
  lambda x 0.03 (30)                  1.05 / 0.32 / 0.25 %  0.638 [0.636, 0.641] 0.025
  lambda x 0.03, 4 DAgger rounds      1.09 / 0.26 / 0.24 %  0.646 [0.643, 0.648] 0.018
  lambda x 0.01 (10)                  1.10 / 0.28 / 0.16 %  0.615 [0.606, 0.619] 0.029
  "fuel"                              0.26 / 0.15 / 0.06 %  0.490 [0.481, 0.498] 0.041
  "fuel", no DAgger                   0.70 / 0.34 / 0.24 %  0.321 [0.303, 0.348] 0.082
  (no DAgger, eq. (7): the median clone 0.685 / 0.341 / 0.216 %, SOC 0.523, tracking 0.051)
So the labeller sets a trade-off between fuel at equal final SOC and holding the charge, and the DAgger
rounds are what make a clone of the fuel DP good: without them it drifts to SOC 0.32 on TDC1. The fuel
DP's policy says "charge later" at a low SOC, and a causal clone does not know when later comes. At
lambda x 0.1 every final SOC on the targets and the held-out cycles is >= 0.644 and TDC1 is below
A-ECMS's 1.84 % with every seed (1.54-1.69 %), the first clone that holds the charge there and beats it
(x 0.03 comes closest to 1 % of DP, 1.05 %, but ends 0.012 below SOC_ref: outside the leaderboard's
charge-sustaining tolerance of 0.01, inside SAE J1711's 0.018 for TDC1; not a row). Two more DAgger
rounds at x 0.03 bring TDC1 back to 0.646 at 1.09 % (seeds 1.00-1.19 %) and give the tightest tracking
on the source cycles of every screen (0.018), a choice the training side makes by itself: a row;
"fuel" is within 0.3 % of the yardstick on both targets and its held-out gaps are 0.06 % on average,
some per seed down to -0.09 % (a rollout can beat the DP's grid by up to its error,
:data:`~workbench.baselines.dp.GRID_TOLERANCE_PCT`). Screens took 88-733 s for the five seeds on
both cores (the longer ones solving their DPs cold); x 0.05 751 s and x 0.03 with 4 rounds 1,019 s on one
worker beside a leaderboard on both cores.

The loss, per minibatch: the action loss (:func:`action_loss`: MSE, the mean absolute error or the
pinball loss) of the policy's mean action (``mlp_extractor`` -> ``action_net``) to the DP action plus
MSE of the value (``value_net``) to the discounted return under ``ppo.gamma`` of the training rewards
(``G_t = r_t + gamma G_{t+1}``, ``G = 0`` past the cycle's end, as PPO's returns: the env terminates
there). Actor and critic are separate
networks, so the sum trains each on its own term.
Adam at ``bc_learning_rate`` over the actor and critic weights for ``bc_epochs`` passes in minibatches of
``bc_batch_size``; ``log_std`` is left at ``log_std_init`` (the clone's exploration is PPO's). The
permutations come from ``numpy.random.default_rng(seed)`` and no global RNG is touched, so the clone
depends on the agent's seed only, and PPO after it draws exactly what it would have drawn without it
(the vectorised trainer's group = alone identity holds).

Fit defaults, measured before bc_initial_socs (from 0.65 only) on the 20 source cycles of split
n20-incl-s0 (21,704 steps; ppo_tuned.toml with the power map, net 64x64, seed 0, the shared 2-core
machine under load). Action RMSE of the mean to the DP
action (random initialisation: 0.84) and fit wall-clock, by epochs / batch / learning rate:
10 / 256 / 3e-3: 0.079, 13 s; 30 / 256 / 3e-3: 0.066, 40 s; 30 / 256 / 1e-3: 0.071, 20 s;
20 / 1024 / 3e-3: 0.099, 6 s; 20 / 512 / 3e-3: 0.076, 12 s; 10 / 512 / 1e-2 (the defaults): 0.074, 5 s.
Stepping the cached DP actions through the env takes 4.5 s (49 s when the 20 DP solves are not cached).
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

from workbench.agents.reward import with_training_reward
from workbench.baselines._actions import Controller
from workbench.baselines.dp import dp_trajectory, solve
from workbench.config import CloneConfig, ConfigError, EnvConfig, WorkbenchConfig
from workbench.cycles import Cycle
from workbench.envs import BatchedHybridEnv, engine_torque_to_action
from workbench.powertrain import load_powertrain

FloatArray = npt.NDArray[np.float32]


def check_training_pretrain(cfg: WorkbenchConfig) -> None:
    """A training run's check (:func:`check_pretrain` when it clones), and any ``clone.*`` value off its
    default refused when nothing reads it (neither ``agent.algo = "dp-clone"`` nor ``ppo.pretrain =
    "dp-bc"``; ``clone.fine_tune``: only the former): it would be part of the run's keys, so the same run
    would be stored twice (a :class:`ConfigError` naming field and value)."""
    clones = cfg.agent.algo == "dp-clone" or cfg.ppo.pretrain == "dp-bc"
    default = CloneConfig()
    for field in dataclasses.fields(CloneConfig):
        value = getattr(cfg.clone, field.name)
        if value == getattr(default, field.name):
            continue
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
    if clones:
        check_pretrain(cfg)


def check_pretrain(cfg: WorkbenchConfig) -> None:
    """Reject ``clone.*`` values the cloning cannot run (a :class:`ConfigError` naming field and value)."""
    _check_fit(cfg.clone)
    socs = cfg.clone.initial_socs
    if not socs:
        raise ConfigError("clone.initial_socs: must list at least one initial SOC, got ()")
    b = load_powertrain(cfg.env.preset).params.battery
    for soc in socs:
        if not (math.isfinite(soc) and b.soc_min <= soc <= b.soc_max):
            raise ConfigError(
                f"clone.initial_socs: every initial SOC must lie within the {cfg.env.preset!r} preset's "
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
    actions = [dp_actions(c, cfg, initial_soc) for c in cycles]
    horizon = max(a.size for a in actions)
    table = np.full((horizon, len(cycles)), -1.0)  # past a cycle's end (the env restarts it): dropped rows
    for i, a in enumerate(actions):
        table[: a.size, i] = a
    roll = roll_out(cycles, cfg, initial_soc, lambda t, _obs: table[t])
    return roll.demonstrations(roll.actions, cfg.ppo.gamma)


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
    optimizer = torch.optim.Adam(params, lr=fit.learning_rate)
    obs = torch.as_tensor(demos.observations)
    actions = torch.as_tensor(demos.actions)
    returns = torch.as_tensor(demos.returns)
    rng = np.random.default_rng(seed)
    n, batch = demos.n_samples, fit.batch_size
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
