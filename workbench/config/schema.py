"""The configuration's sections: one frozen dataclass per section, their checks, and which keys decide a
result (:data:`RESULT_NEUTRAL`, :data:`OMITTED_AT_DEFAULT`) or moved (:data:`MOVED_KEYS`)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, Literal


class ConfigError(ValueError):
    """A configuration value or key is invalid; the message names the source, key and value."""


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """The HEV environment: the vehicle, cost function eq. (7) and episode set-up."""

    # The name of a vehicle file in data/vehicles/ (paper, prius-nhw20, ...) or a path to one; read and
    # checked by workbench.data.vehicles when the env is built (docs/guides/vehicles.md).
    vehicle: str = "paper"
    initial_soc: float = 0.65
    soc_ref: float = 0.65  # Table 1
    soc_penalty_weight: float = 1000.0  # lambda of eq. (7)
    cycle_order: Literal["sequential", "sampled"] = "sampled"
    # How the normalised action a in [-1, 1] becomes the engine torque request (workbench.envs):
    # "linear" (the paper, eq. (8)): T = (a + 1) / 2 * 115 Nm. "on-off" (not in the paper): a <= 0 is
    # engine off (0 Nm) and a in (0, 1] maps linearly onto [engine_on_min_torque_nm, 115] Nm, so half
    # the action range stops the engine and the rest runs it where it is efficient: on the 1NZ-FXE map
    # torques below ~40 Nm are at most ~4 kW on the optimal operating line, where electric drive is
    # cheaper (workbench.baselines.rule). "power" (not in the paper): a maps linearly onto engine power
    # along the optimal operating line, P = (a + 1) / 2 * P_max (P_max = 50.6 kW, the OOL's power at 115
    # Nm), engine off where P < engine_on_min_power_kw, the torque then from the OOL. Why: the OOL runs
    # near full load, so on "linear" 10-50 kW is squeezed into actions 0.57-1; on "power" it spans
    # -0.60-0.98 (workbench.envs._kernel.PowerActionMap). DP keeps the full torque grid, a superset of
    # all three maps.
    action_map: Literal["linear", "on-off", "power"] = "linear"
    engine_on_min_torque_nm: float = 40.0  # "on-off" only
    # "power" only: below this the engine is off. 6 kW is the rule baseline's stop threshold: on the OOL
    # of the 1NZ-FXE map the BSFC there is 250 g/kWh, 11 % above the best (225 g/kWh at 20-25 kW), and
    # below it electric drive on charge made at the best point is cheaper (workbench.baselines.rule).
    engine_on_min_power_kw: float = 6.0
    # Not in the paper: how SOC enters the observation. "unit" (the paper's bounds, eq. (8)): 2 SOC - 1
    # over [0, 1], so the band a charge-sustaining policy lives in (0.55-0.75) is a fifth of
    # the input range. "band": SOC mapped linearly from [soc_observation_low, soc_observation_high] onto
    # [-1, 1], not clipped there (a SOC of 0.5 still reads deeper than 0.55: eq. (7)'s penalty grows
    # with the depth), only at the vehicle's SOC bounds (eq. (9)), which fix the observation box. The
    # paper gives no working band (eq. (7) has SOC_ref only; the paper vehicle's limits are [0, 1]), hence
    # these two fields: SOC_ref 0.65 +- 0.1.
    soc_observation: Literal["unit", "band"] = "unit"
    soc_observation_low: float = 0.55
    soc_observation_high: float = 0.75
    # Not in the paper: when > 0, the observation gains a fourth column, the mean wheel power demand
    # P_req of eq. (1) over the last power_history_s steps of the cycle (the current one included; fewer
    # at the start), as 2 P / P_top - 1 clipped to [-1, 1] with P_top the engine's OOL power at the top
    # of the action range (50.6 kW): the "power" action map's scale. Why: a causal controller
    # knows the power it has recently delivered, and DP's choice between charging and electric drive
    # depends on the trip's power level, which (v, a) of one step do not tell. Only the past: no
    # future speed. 0 (the default) is the paper's 3-column observation. Screened with the DP clone alone
    # (docs/evidence/dp-cloning-screens.md).
    power_history_s: int = 0


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters; the defaults are the paper's (section 3.2)."""

    learning_rate: float = 0.01
    gamma: float = 0.9
    n_steps: int = 512  # K
    batch_size: int = 64  # mini-batch size
    n_epochs: int = 10
    clip_range: float = 0.2  # epsilon of eq. (20)
    gae_lambda: float = 0.92  # lambda of eq. (22)
    vf_coef: float = 0.5  # c1 of eq. (21)
    ent_coef: float = 0.01  # c2 of eq. (21)
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (64, 64)
    activation: Literal["tanh", "relu"] = "tanh"
    n_envs: int = 8
    # Not in the paper (SB3's defaults, which the paper's runs used): the initial log standard deviation
    # of the Gaussian policy; 0.0 gives std 1 over the action range [-1, 1].
    log_std_init: float = 0.0
    # Not in the paper: PPO learns from reward * reward_scale (1.0: the paper's eq. (7) as is). Smaller
    # values and value loss, so the value gradient weighs less in the joint max_grad_norm clip; episode
    # metrics and evaluation always report the unscaled eq. (7).
    reward_scale: float = 1.0
    # Not in the paper: PPO learns from eq. (7) plus a credit for the battery's charge, valued at
    # charge_value_g_per_soc grams of fuel per unit SOC (0.0: eq. (7) as is), so a short-horizon learner
    # (gamma 0.98, ~50 s) sees what a charge is worth at once instead of only through the SOC penalty it
    # avoids later. charge_shaping says how (workbench.agents.training.TrainingReward):
    # * "potential" (default): potential-based shaping (Ng, Harada and Russell 1999), per step
    #   gamma * Phi(s') - Phi(s) with Phi(s) = charge_value_g_per_soc * SOC and Phi = 0 after the
    #   episode's last step. The shaped return from any state is eq. (7)'s minus Phi of that state, so
    #   the optimal policy is eq. (7)'s.
    # * "difference": charge_value_g_per_soc * (SOC_{t+1} - SOC_t) per step, the only meaning before
    #   charge_shaping existed (kept to reproduce those runs). Under gamma < 1 it is not potential-based:
    #   it pays about (1 - gamma) / gamma * charge_value * SOC per step for holding charge, so PPO
    #   optimises another objective than eq. (7).
    # Training only, like reward_scale: episode metrics and evaluation report eq. (7).
    charge_value_g_per_soc: float = 0.0
    charge_shaping: Literal["potential", "difference"] = "potential"
    # Not in the paper: which implementation trains. "sb3": stable-baselines3's PPO (or the
    # agent.algo's SB3 class), one agent per process. "vectorised": the same algorithm for many agents
    # of one config at once (stacked parameters, one batched update; VECTORISED_ALGOS lists the
    # algorithms: PPO in workbench.agents.vectorised, TD3 and SAC in workbench.agents.vectorised_offpolicy);
    # its agents are saved as SB3 zips of their algorithm.
    trainer: Literal["sb3", "vectorised"] = "sb3"
    # Not in the paper: with trainer "vectorised", the most agents a study worker trains as one group
    # (workbench.studies.runner: its experts, then its students, each group at most this many). It
    # changes no agent (an agent trained in a group is the agent trained alone), so it is left out of
    # everything that identifies a result (RESULT_NEUTRAL).
    group_size: int = 16
    # Not in the paper: how an expert's weights start before PPO (workbench.agents.pretrain). "none":
    # random (the paper). "dp-bc": behaviour cloning of the DP optimum's actions on the expert's own
    # source cycles (policy mean by MSE, the critic on the discounted training returns of those
    # actions), then PPO as usual. Experts only: students start from their expert, scratch runs from
    # random. How the clone is fitted: the [clone] section (CloneConfig), which agent.algo = "dp-clone"
    # (the clone alone, no PPO) reads too.
    pretrain: Literal["none", "dp-bc"] = "none"


@dataclasses.dataclass(frozen=True)
class CloneConfig:
    """The behaviour clone of the DP optimum (not in the paper; workbench.agents.pretrain), read by
    ``agent.algo = "dp-clone"`` (the clone alone: workbench.agents.clone) and by ``ppo.pretrain =
    "dp-bc"`` (PPO after the clone); every field at its default otherwise."""

    # epochs passes over the demonstrations in minibatches of batch_size with Adam at learning_rate. The
    # demonstrations are the DP optimum of every source cycle from each SOC of initial_socs (within the
    # vehicle's SOC bounds), so the clone also sees how DP returns to SOC_ref from off its own path. The
    # screens behind the defaults: docs/evidence/dp-cloning-screens.md.
    epochs: int = 10
    learning_rate: float = 0.01
    batch_size: int = 512
    initial_socs: tuple[float, ...] = (0.55, 0.60, 0.65, 0.70, 0.75)
    # DAgger rounds after the clone (0: none). Each round rolls the clone's mean action out closed loop
    # on every source cycle from each initial_socs, labels every state it visits with the action the
    # eq. (7) DP optimum takes from that state (its cost-to-go), adds those rows to the demonstrations
    # and fits again (epochs passes): the clone learns what to do where its own errors take it, not only
    # on DP's paths (workbench.agents.pretrain).
    dagger_rounds: int = 0
    # The clone's action loss. "mse" fits the DP's conditional mean action per state; where DP runs the
    # engine in some of the similar states and stops it in others, that mean is a low engine power DP
    # never chooses. "l1" fits the conditional median, which lies on the majority's side
    # (workbench.agents.pretrain). "quantile" fits the conditional action_quantile-quantile (pinball
    # loss; 0.5 is "l1" up to a factor 2): above 0.5 it leans to the higher engine power, so to
    # charging. The critic's loss stays MSE.
    action_loss: Literal["mse", "l1", "quantile"] = "mse"
    action_quantile: float = 0.5
    # Which DP optimum is cloned and asks the DAgger questions. "reward" is eq. (7)'s, whose SOC penalty
    # makes it charge steeply from below SOC_ref; "fuel" is the least fuel that ends at SOC >=
    # env.soc_ref from each initial SOC (the yardstick's objective, held to SOC_ref): it charges back
    # only as much, and as late, as the cycle makes cheapest (workbench.agents.pretrain).
    dp_objective: Literal["reward", "fuel"] = "reward"
    # The cloned eq. (7) DP's SOC penalty weight as a multiple of env.soc_penalty_weight (objective
    # "reward" only; 1: the env's lambda). Below 1 the DP still pulls SOC back to SOC_ref at every step,
    # a time-independent pull a causal clone can learn, but less steeply than eq. (7)'s lambda = 1000
    # (workbench.agents.pretrain). The env's reward is unchanged.
    dp_soc_penalty_scale: float = 1.0
    # agent.algo = "dp-clone" only: what its students do on their target. "none": nothing, the student
    # is its expert's clone evaluated zero-shot (0 episodes); "ppo": PPO from the clone's weights for
    # the student's episode budget, with the [ppo] settings.
    fine_tune: Literal["none", "ppo"] = "none"


@dataclasses.dataclass(frozen=True)
class GuidedConfig:
    """PPO fine-tuning that keeps what its start policy knows (not in the paper; workbench.agents.guided).

    The start policy is the one PPO starts from: the clone of ``ppo.pretrain = "dp-bc"`` (an expert), or
    the expert's clone for a student of ``agent.algo = "dp-clone"`` with ``clone.fine_tune = "ppo"``.
    Every default is the paper's PPO; SB3's trainer only (``ppo.trainer = "sb3"``).
    """

    # Rollouts whose update trains only the critic (value loss, n_epochs passes), before any policy
    # update: the policy is the start policy while they collect, so the critic learns its value first.
    # They count in the run's timestep budget. 0: none.
    critic_warmup_updates: int = 0
    # A term in the PPO loss that holds the policy near its start: "bc", anchor_weight x MSE of the mean
    # action to the start policy's; "kl", anchor_weight x KL(start policy || policy) of the Gaussians.
    # anchor_schedule "fixed" keeps the weight, "linear" anneals it to 0 over the budget.
    anchor: Literal["none", "bc", "kl"] = "none"
    anchor_weight: float = 1.0
    anchor_schedule: Literal["fixed", "linear"] = "fixed"
    # Separate Adam learning rates for the actor (hidden layers, action head, log_std) and the critic;
    # None: ppo.learning_rate.
    actor_learning_rate: float | None = None
    critic_learning_rate: float | None = None
    # A residual policy: the start policy's actor is frozen, and PPO learns a correction of its mean
    # action, residual_bound x tanh(an MLP of ppo.net_arch), zero at the start (workbench.agents.residual).
    residual: bool = False
    residual_bound: float = 0.2

    def __post_init__(self) -> None:
        if self.critic_warmup_updates < 0:
            raise ConfigError(f"critic_warmup_updates: must be >= 0, got {self.critic_warmup_updates}")
        if not (self.anchor_weight > 0.0 and self.anchor_weight < float("inf")):
            raise ConfigError(f"anchor_weight: must be a finite number > 0, got {self.anchor_weight}")
        for name in ("actor_learning_rate", "critic_learning_rate"):
            rate = getattr(self, name)
            if rate is not None and not (0.0 < rate < float("inf")):
                raise ConfigError(f"{name}: must be a finite number > 0 or none, got {rate}")
        if not 0.0 < self.residual_bound <= 2.0:
            raise ConfigError(f"residual_bound: must lie in (0, 2] action units, got {self.residual_bound}")
        default = GuidedConfig.__dataclass_fields__
        for name in ("anchor_weight", "anchor_schedule"):
            if self.anchor == "none" and getattr(self, name) != default[name].default:
                raise ConfigError(
                    f"{name} = {getattr(self, name)!r} applies only to an anchor, got anchor = 'none'"
                )
        if not self.residual and self.residual_bound != default["residual_bound"].default:
            raise ConfigError(f"residual_bound = {self.residual_bound} applies only to residual = true")


def _check_guided(cfg: WorkbenchConfig) -> None:
    """``guided.*`` off its default needs SB3's PPO fine-tuning a start policy (a :class:`ConfigError`
    naming both keys)."""
    changed = [f.name for f in dataclasses.fields(GuidedConfig) if getattr(cfg.guided, f.name) != f.default]
    if not changed:
        return
    key = f"guided.{changed[0]} = {getattr(cfg.guided, changed[0])!r}"
    if cfg.ppo.trainer != "sb3":
        raise ConfigError(
            f"{key} is implemented on SB3's PPO only, not on ppo.trainer = {cfg.ppo.trainer!r}; set "
            "ppo.trainer = 'sb3' or leave guided.* at its defaults"
        )
    if cfg.agent.algo == "ppo" and cfg.ppo.pretrain != "dp-bc":
        raise ConfigError(
            f"{key} fine-tunes a clone, but ppo.pretrain = {cfg.ppo.pretrain!r} starts PPO from random; "
            "set ppo.pretrain = 'dp-bc'"
        )
    if cfg.agent.algo == "dp-clone" and cfg.clone.fine_tune != "ppo":
        raise ConfigError(
            f"{key} fine-tunes the clone by PPO, but clone.fine_tune = {cfg.clone.fine_tune!r} trains no "
            "PPO; set clone.fine_tune = 'ppo'"
        )
    if cfg.agent.algo in ("sac", "td3"):
        raise ConfigError(f"{key} fine-tunes by PPO, but agent.algo = {cfg.agent.algo!r}")


@dataclasses.dataclass(frozen=True)
class OfflineConfig:
    """Offline-to-online RL from the DP demonstrations (not in the paper; workbench.agents.offline).

    ``method = "td3bc"`` (``agent.algo = "td3"``, SB3's trainer): an expert's TD3 first learns offline
    from the DP optimum of its source cycles, stepped through the training env (the demonstrations of
    the ``[clone]`` section's ``initial_socs``, ``dp_objective`` and ``dp_soc_penalty_scale``), with
    TD3+BC's actor loss (Fujimoto and Gu 2021), then trains as TD3 online for its budget.
    """

    method: Literal["none", "td3bc"] = "none"
    # Gradient steps of the offline phase (offpolicy.batch_size transitions each; 0: none).
    offline_steps: int = 20_000
    # The Q term's weight: the actor loss is -lambda Q(s, pi(s)) + (pi(s) - a_dp)^2 with lambda =
    # alpha / mean|Q| (detached); 0 is behaviour cloning. 2.5: the paper's.
    alpha: float = 2.5
    # Online: the BC term on a minibatch of the demonstrations, with this weight at the start of the
    # online phase, annealed linearly to 0 over its budget (0: ordinary TD3 online).
    online_bc_weight: float = 0.0
    # Online: the demonstrations stay in the replay buffer beside the online transitions.
    keep_demonstrations: bool = True

    def __post_init__(self) -> None:
        if self.offline_steps < 0:
            raise ConfigError(f"offline_steps: must be 0 or a positive integer, got {self.offline_steps}")
        for name in ("alpha", "online_bc_weight"):
            value = getattr(self, name)
            if not (value >= 0.0 and value < float("inf")):
                raise ConfigError(f"{name}: must be a finite number >= 0, got {value}")


def _check_offline(cfg: WorkbenchConfig) -> None:
    """``offline.*`` off its default needs ``offline.method = "td3bc"``, which needs SB3's TD3 (a
    :class:`ConfigError` naming the keys)."""
    off = cfg.offline
    changed = [f.name for f in dataclasses.fields(OfflineConfig) if getattr(off, f.name) != f.default]
    if not changed:
        return
    if off.method == "none":
        name = changed[0]
        raise ConfigError(
            f"offline.{name} = {getattr(off, name)!r} applies only to offline.method = 'td3bc', got "
            "offline.method = 'none'; set offline.method or leave offline.* at its defaults"
        )
    if cfg.ppo.trainer != "sb3":
        raise ConfigError(
            f"offline.method = {off.method!r} is implemented on SB3's TD3 only, not on ppo.trainer = "
            f"{cfg.ppo.trainer!r}; set ppo.trainer = 'sb3' and agent.algo = 'td3'"
        )
    if cfg.agent.algo != "td3":
        raise ConfigError(
            f"offline.method = {off.method!r} is implemented on SB3's TD3 only, not on agent.algo = "
            f"{cfg.agent.algo!r}; set agent.algo = 'td3'"
        )


# The clone's options as they were named under [ppo] (old key -> new key): a config file or override
# naming an old key is refused with its new name (resolve).
MOVED_KEYS: Mapping[str, str] = {
    f"ppo.bc_{name}": f"clone.{name}"
    for name in (
        "epochs",
        "learning_rate",
        "batch_size",
        "initial_socs",
        "dagger_rounds",
        "action_loss",
        "action_quantile",
        "dp_objective",
        "dp_soc_penalty_scale",
    )
}


# Fields of a section that decide no result (how work is batched, not what is learned): left out of the
# expert and student registry keys, a study's config hash and transfer's same-setup check, so changing
# them reuses every cached expert and student and resumes every study.
RESULT_NEUTRAL: frozenset[str] = frozenset({"ppo.group_size"})

# Options whose default reproduces the behaviour without them exactly: left out of those same keys while
# they hold their default, so adding an option keeps every stored expert, student and study resumable;
# set to anything else, they identify the result like any other field.
OMITTED_AT_DEFAULT: frozenset[str] = frozenset(
    {
        "ppo.pretrain",
        *(f"clone.{f.name}" for f in dataclasses.fields(CloneConfig)),
        *(f"guided.{f.name}" for f in dataclasses.fields(GuidedConfig)),
        *(f"offline.{f.name}" for f in dataclasses.fields(OfflineConfig)),
        "env.power_history_s",
    }
)


# The name a field enters result identities under (registry keys, study hashes), where it differs from its
# config name: the vehicle identifies results as the preset name did, so stored keys stay valid.
IDENTITY_NAMES: Mapping[str, str] = {"env.vehicle": "env.preset"}


def identity_name(key: str) -> str:
    """Dotted ``key`` as it enters result identities (:data:`IDENTITY_NAMES`)."""
    return IDENTITY_NAMES.get(key, key)


def identifies(key: str, value: Any) -> bool:
    """Whether dotted config field ``key`` with ``value`` is part of what identifies a result."""
    if key in RESULT_NEUTRAL:
        return False
    if key in OMITTED_AT_DEFAULT:
        section, _, name = key.partition(".")
        default = getattr(getattr(WorkbenchConfig(), section), name)
        return bool(value != (list(default) if isinstance(default, tuple) else default))
    return True


@dataclasses.dataclass(frozen=True)
class AgentConfig:
    """Which learner trains the agent; the default is the paper's PPO (section 3.2).

    Not in the paper: ``"sac"`` and ``"td3"``, stable-baselines3's SAC and TD3 (a comparison of
    13 DRL algorithms on an HEV EMS found SAC with the best reward). They take the ``[ppo]`` fields that
    mean the same for any actor-critic learner, so a SAC row differs from a PPO row of the same file only
    in the algorithm: ``learning_rate``, ``gamma``, ``net_arch`` (actor and each critic), ``activation``,
    ``n_envs``, ``reward_scale``, ``charge_value_g_per_soc`` and ``charge_shaping``
    (:class:`~workbench.agents.reward.TrainingReward`), and ``trainer`` (:data:`VECTORISED_ALGOS`) with
    ``group_size``. PPO-only, unused
    by them: ``n_steps`` (beyond the episode budget's margin), ``batch_size``, ``n_epochs``,
    ``clip_range``, ``gae_lambda``, ``vf_coef``, ``ent_coef``, ``max_grad_norm``, ``log_std_init`` (SAC's
    std is an output of its actor). Their own settings are ``[offpolicy]``.

    Not in the paper: ``"dp-clone"``, the behaviour clone of the DP optimum alone
    (:mod:`workbench.agents.clone`): an expert is cloned on its source cycles with ``[clone]`` and
    trains no RL; its students are evaluated zero-shot unless ``clone.fine_tune`` asks for PPO. Its
    policy is a PPO policy of the ``[ppo]`` network settings, saved as an SB3 PPO zip.
    """

    algo: Literal["ppo", "sac", "td3", "dp-clone"] = "ppo"


# The agent.algo values ppo.trainer = "vectorised" trains (the others train with SB3 only).
VECTORISED_ALGOS: tuple[str, ...] = ("ppo", "td3", "sac")


@dataclasses.dataclass(frozen=True)
class OffPolicyConfig:
    """SAC and TD3 hyperparameters (``agent.algo`` ``"sac"`` or ``"td3"``; unused by PPO). Not in the
    paper: the defaults are SB3's, except ``action_noise_std`` (SB3 has no default noise for TD3;
    0.1 is rl-baselines3-zoo's usual Gaussian exploration noise)."""

    buffer_size: int = 1_000_000  # replay buffer, transitions over all envs (a paper expert: 900k)
    batch_size: int = 256  # replay minibatch per gradient step
    tau: float = 0.005  # Polyak coefficient of the target networks
    learning_starts: int = 100  # env steps of random actions before the first update
    # Updates every train_freq steps of each env, gradient_steps gradient steps each (-1: as many as the
    # env steps collected, over all envs): gradient_steps / (train_freq * n_envs) per env step.
    train_freq: int = 1
    gradient_steps: int = 1
    # SAC only: "auto" learns the entropy coefficient (target entropy -1, the action's dimension) from
    # ent_coef_value; "fixed" keeps ent_coef_value.
    ent_coef: Literal["auto", "fixed"] = "auto"
    ent_coef_value: float = 1.0
    # TD3 only: actor and target updates per critic update, the target policy smoothing noise (std and
    # clip, in action units) and the std of the Gaussian exploration noise on the actions (0: none).
    policy_delay: int = 2
    target_policy_noise: float = 0.2
    target_noise_clip: float = 0.5
    action_noise_std: float = 0.1

    def __post_init__(self) -> None:
        for name in ("buffer_size", "batch_size", "train_freq", "policy_delay"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name}: must be at least 1, got {getattr(self, name)}")
        if self.learning_starts < 0:
            raise ConfigError(f"learning_starts: must be >= 0, got {self.learning_starts}")
        if self.gradient_steps < 1 and self.gradient_steps != -1:
            raise ConfigError(f"gradient_steps: must be >= 1 or -1, got {self.gradient_steps}")
        if not 0.0 < self.tau <= 1.0:
            raise ConfigError(f"tau: must be in (0, 1], got {self.tau}")
        if self.ent_coef_value <= 0.0:
            raise ConfigError(f"ent_coef_value: must be positive, got {self.ent_coef_value}")
        for name in ("target_policy_noise", "target_noise_clip", "action_noise_std"):
            if getattr(self, name) < 0.0:
                raise ConfigError(f"{name}: must be >= 0, got {getattr(self, name)}")


@dataclasses.dataclass(frozen=True)
class TrackingConfig:
    """Where runs are recorded (MLflow) and under which experiment.

    ``mlflow_uri``: the tracking store; ``$MLFLOW_TRACKING_URI`` replaces the default, a config file or
    ``--set`` replaces that. A relative ``sqlite:///file.db`` is under the project root. Credentials in it
    (``http://user:password@host``) are masked in the params, provenance and CLI output that show it
    (:mod:`workbench.redact`).

    ``experiment``: the one MLflow experiment every run goes to (experts, students, baselines, studies:
    the role and study are tags, not experiments); ``$MLFLOW_EXPERIMENT_NAME`` replaces the default, a
    config file or ``--set`` replaces that.

    ``service_wait_s``: how long a call to the tracking server or to an RDB study storage waits for the
    service when it is unreachable (retries with backoff, one line on stderr when the wait starts and
    one when the service is back) before the command stops naming it (:mod:`workbench.outage`).
    """

    mlflow_uri: str = "sqlite:///mlflow.db"
    experiment: str = "workbench"
    service_wait_s: float = 180.0

    def __post_init__(self) -> None:
        if not self.service_wait_s >= 0.0:
            raise ConfigError(f"service_wait_s: must be >= 0 seconds, got {self.service_wait_s}")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Which processed dataset and pool manifest the commands use."""

    dataset: str = "cmap"
    pool_manifest: str = "data/pool.json"


@dataclasses.dataclass(frozen=True)
class WorkbenchConfig:
    """The whole configuration: one section per concern."""

    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    ppo: PPOConfig = dataclasses.field(default_factory=PPOConfig)
    tracking: TrackingConfig = dataclasses.field(default_factory=TrackingConfig)
    data: DataConfig = dataclasses.field(default_factory=DataConfig)
    agent: AgentConfig = dataclasses.field(default_factory=AgentConfig)
    offpolicy: OffPolicyConfig = dataclasses.field(default_factory=OffPolicyConfig)
    clone: CloneConfig = dataclasses.field(default_factory=CloneConfig)
    guided: GuidedConfig = dataclasses.field(default_factory=GuidedConfig)
    offline: OfflineConfig = dataclasses.field(default_factory=OfflineConfig)

    def __post_init__(self) -> None:
        _check_guided(self)
        _check_offline(self)
        if self.ppo.trainer == "vectorised" and self.agent.algo not in VECTORISED_ALGOS:
            algos = ", ".join(a.upper() for a in VECTORISED_ALGOS)
            raise ConfigError(
                f"ppo.trainer = {self.ppo.trainer!r} trains {algos} only, but agent.algo = "
                f"{self.agent.algo!r}; set ppo.trainer = 'sb3' to train {self.agent.algo}"
            )
        if self.agent.algo != "ppo" and self.ppo.pretrain != "none":
            then = "is the clone itself" if self.agent.algo == "dp-clone" else "trains no PPO policy"
            raise ConfigError(
                f"ppo.pretrain = {self.ppo.pretrain!r} clones into a PPO policy before PPO only, but "
                f"agent.algo = {self.agent.algo!r} {then}; set ppo.pretrain = 'none'"
            )
