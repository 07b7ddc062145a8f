"""What each field of the configuration schema (:mod:`workbench.config`) means: unit, one line, status.

One table, :data:`FIELDS`, keyed by the dotted ``section.key`` of every field. It feeds ``workbench config
show`` (the status of each value) and the configuration reference page (``docs/reference/config.md``).
:func:`problems` lists every way the table and the schema disagree, so a new field without its entry
fails the test suite.

The status says what kind of setting a field is:

* ``paper``: the paper's value or setting (the PPO hyperparameters of section 3.2, eq. (7), Table 1),
  or, where the paper gives none, the library default its method runs with (said in the meaning).
* ``recommended``: not in the paper; a departure that the evidence supports (the tuned configuration,
  ``studies/configs/ppo_tuned.toml``, sets it).
* ``research``: a knob for experiments; its default leaves the paper's method as it is.
* ``infrastructure``: where data and runs live and how work is spread; it decides no result.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Literal, get_args

from workbench.config import WorkbenchConfig, flatten

Status = Literal["paper", "recommended", "research", "infrastructure"]
STATUSES: tuple[str, ...] = get_args(Status)

# One line per status, in STATUSES order (the module docstring says the same at more length).
STATUS_MEANINGS: Mapping[str, str] = {
    "paper": "the paper's value or setting, or where it gives none the library default its method runs with",
    "recommended": "not in the paper; a departure the evidence supports (the tuned configuration sets it)",
    "research": "a knob for experiments; its default leaves the paper's method as it is",
    "infrastructure": "where data and runs live and how work is spread; it decides no result",
}


@dataclasses.dataclass(frozen=True)
class FieldDoc:
    """The documentation of one configuration field; ``unit`` None for a choice, a name or a ratio."""

    unit: str | None
    meaning: str
    status: Status


def _f(unit: str | None, meaning: str, status: Status) -> FieldDoc:
    return FieldDoc(unit, meaning, status)


FIELDS: Mapping[str, FieldDoc] = {
    # [env]: the HEV environment (workbench.envs)
    "env.vehicle": _f(
        None, "Vehicle file: a name in `data/vehicles/` (`paper`, `prius-nhw20`, ...) or a path.", "paper"
    ),
    "env.initial_soc": _f(None, "Battery SOC at the start of every episode (fraction of capacity).", "paper"),
    "env.soc_ref": _f(None, "SOC reference SOC_ref of eq. (7) (Table 1).", "paper"),
    "env.soc_penalty_weight": _f(
        "g per SOC²", "lambda of eq. (7): weight of the squared SOC shortfall below SOC_ref.", "paper"
    ),
    "env.cycle_order": _f(
        None, "How an env picks each episode's cycle: in order, or sampled with the env's seed.", "research"
    ),
    "env.action_map": _f(
        None,
        "How the action in [-1, 1] becomes the engine torque request: `linear` (eq. (8)), `on-off`, `power`.",
        "research",
    ),
    "env.engine_on_min_torque_nm": _f(
        "Nm", "`on-off` map: the least engine torque when running (actions above 0).", "research"
    ),
    "env.engine_on_min_power_kw": _f(
        "kW", "`power` map: below this engine power the engine is off.", "research"
    ),
    "env.soc_observation": _f(
        None,
        "SOC column of the observation: `unit` (2 SOC - 1, eq. (8)) or `band` (low..high onto [-1, 1]).",
        "research",
    ),
    "env.soc_observation_low": _f(None, "`band` observation: the SOC that reads -1.", "research"),
    "env.soc_observation_high": _f(None, "`band` observation: the SOC that reads +1.", "research"),
    "env.power_history_s": _f(
        "s",
        "When above 0, a fourth observation column: mean wheel power demand over the last W s.",
        "research",
    ),
    # [ppo]: PPO (section 3.2) and the options around it
    "ppo.learning_rate": _f(None, "Learning rate alpha of the optimiser (section 3.2).", "paper"),
    "ppo.gamma": _f(None, "Discount factor gamma (section 3.2).", "paper"),
    "ppo.n_steps": _f("steps", "K: env steps each env collects per rollout (section 3.2).", "paper"),
    "ppo.batch_size": _f("samples", "Z: minibatch size of each gradient step (section 3.2).", "paper"),
    "ppo.n_epochs": _f(
        "epochs", "Passes over each rollout (Table 2's 'Z epochs'; SB3's 10, not 64).", "paper"
    ),
    "ppo.clip_range": _f(None, "epsilon of the clipped objective, eq. (20).", "paper"),
    "ppo.gae_lambda": _f(None, "lambda of the advantage estimate, eq. (22).", "paper"),
    "ppo.vf_coef": _f(None, "c1 of eq. (21): weight of the value loss.", "paper"),
    "ppo.ent_coef": _f(None, "c2 of eq. (21): weight of the entropy bonus.", "paper"),
    "ppo.max_grad_norm": _f(
        None, "Clip of the gradient norm per update (SB3's default; the paper gives none).", "paper"
    ),
    "ppo.net_arch": _f(
        "units per layer",
        "Hidden layers of the actor and of the critic, separate MLPs (the paper gives none).",
        "paper",
    ),
    "ppo.activation": _f(
        None, "Activation of the hidden layers (SB3's default; the paper gives none).", "paper"
    ),
    "ppo.n_envs": _f(
        "envs", "M: parallel envs collecting each rollout (the paper gives no number).", "paper"
    ),
    "ppo.log_std_init": _f(
        None, "Initial log standard deviation of the Gaussian policy (SB3's 0.0: std 1).", "recommended"
    ),
    "ppo.reward_scale": _f(
        None, "PPO learns from reward x this; metrics and evaluation report eq. (7) unscaled.", "recommended"
    ),
    "ppo.charge_value_g_per_soc": _f(
        "g per SOC", "Training credit for the battery's charge (0: eq. (7) as is).", "recommended"
    ),
    "ppo.charge_shaping": _f(
        None, "How that credit is paid: `potential` (keeps eq. (7)'s optimum) or `difference`.", "research"
    ),
    "ppo.trainer": _f(
        None,
        "Implementation: `sb3` (one agent per process) or `vectorised` (many agents of one config: PPO, "
        "TD3, SAC).",
        "infrastructure",
    ),
    "ppo.group_size": _f(
        "agents",
        "`vectorised` trainer: the most agents a study worker trains as one group.",
        "infrastructure",
    ),
    "ppo.pretrain": _f(
        None,
        "Expert start: `none` (random, the paper) or `dp-bc` (behaviour cloning of the DP optimum).",
        "research",
    ),
    # [agent]
    "agent.algo": _f(
        None,
        "Learner: `ppo` (the paper), `sac` or `td3` (stable-baselines3), `dp-clone` (the DP clone, no RL).",
        "research",
    ),
    # [clone]: the behaviour clone of the DP optimum (agent.algo = "dp-clone", or ppo.pretrain = "dp-bc")
    "clone.epochs": _f("epochs", "Passes over the demonstrations per fit.", "research"),
    "clone.learning_rate": _f(None, "Adam learning rate of the fit.", "research"),
    "clone.batch_size": _f("rows", "Minibatch size of the fit.", "research"),
    "clone.initial_socs": _f(None, "Initial SOCs the DP demonstrations start from.", "research"),
    "clone.dagger_rounds": _f(
        "rounds", "DAgger rounds after the clone (states the clone visits, labelled by DP).", "research"
    ),
    "clone.action_loss": _f(
        None, "Action loss: `mse` (mean), `l1` (median) or `quantile` (pinball).", "research"
    ),
    "clone.action_quantile": _f(None, "`quantile` loss: the quantile fitted.", "research"),
    "clone.dp_objective": _f(
        None, "DP optimum cloned: `reward` (eq. (7)) or `fuel` (least fuel ending at SOC_ref).", "research"
    ),
    "clone.dp_soc_penalty_scale": _f(
        None,
        "`reward` objective: the cloned DP's lambda as a multiple of env.soc_penalty_weight.",
        "research",
    ),
    "clone.fine_tune": _f(
        None,
        "`dp-clone` students: `none` (the expert's clone, zero-shot) or `ppo` (PPO from the clone).",
        "research",
    ),
    # [guided]: PPO fine-tuning that keeps its start policy (workbench.agents.guided)
    "guided.critic_warmup_updates": _f(
        "rollouts", "Updates that train only the critic, before any policy update (0: none).", "research"
    ),
    "guided.anchor": _f(
        None, "Term holding the policy near its start: `none`, `bc` (MSE of the mean) or `kl`.", "research"
    ),
    "guided.anchor_weight": _f(None, "Weight of the anchor term in the PPO loss.", "research"),
    "guided.anchor_schedule": _f(
        None, "Anchor weight: `fixed`, or `linear` (annealed to 0 over the budget).", "research"
    ),
    "guided.actor_learning_rate": _f(
        None, "Adam learning rate of the actor (none: ppo.learning_rate).", "research"
    ),
    "guided.critic_learning_rate": _f(
        None, "Adam learning rate of the critic (none: ppo.learning_rate).", "research"
    ),
    "guided.residual": _f(
        None, "Freeze the start policy's actor; PPO learns a bounded correction of its action.", "research"
    ),
    "guided.residual_bound": _f(
        "action units", "Residual policy: the largest correction of the mean action.", "research"
    ),
    # [offline]: offline-to-online RL from the DP demonstrations (workbench.agents.offline)
    "offline.method": _f(
        None, "`none`, or `td3bc`: TD3 learns offline from the DP demonstrations, then online.", "research"
    ),
    "offline.offline_steps": _f(
        "gradient steps", "Gradient steps of the offline phase (0: none).", "research"
    ),
    "offline.alpha": _f(None, "TD3+BC: weight of the normalised Q term (0: behaviour cloning).", "research"),
    "offline.online_bc_weight": _f(
        None, "Online: weight of the BC term on the demonstrations, annealed to 0 (0: plain TD3).", "research"
    ),
    "offline.keep_demonstrations": _f(
        None, "Online: the demonstrations stay in the replay buffer.", "research"
    ),
    # [offpolicy]: SAC and TD3 (SB3's defaults)
    "offpolicy.buffer_size": _f("transitions", "Replay buffer size, over all envs.", "research"),
    "offpolicy.batch_size": _f("transitions", "Replay minibatch per gradient step.", "research"),
    "offpolicy.tau": _f(None, "Polyak coefficient of the target networks.", "research"),
    "offpolicy.learning_starts": _f(
        "steps", "Env steps of random actions before the first update.", "research"
    ),
    "offpolicy.train_freq": _f("steps", "An update every this many steps of each env.", "research"),
    "offpolicy.gradient_steps": _f(
        "gradient steps", "Gradient steps per update (-1: as many as env steps collected).", "research"
    ),
    "offpolicy.ent_coef": _f(
        None, "SAC: `auto` learns the entropy coefficient from ent_coef_value; `fixed` keeps it.", "research"
    ),
    "offpolicy.ent_coef_value": _f(
        None, "SAC: the entropy coefficient (its start under `auto`).", "research"
    ),
    "offpolicy.policy_delay": _f("updates", "TD3: critic updates per actor and target update.", "research"),
    "offpolicy.target_policy_noise": _f(
        "action units", "TD3: std of the target policy smoothing noise.", "research"
    ),
    "offpolicy.target_noise_clip": _f("action units", "TD3: clip of that smoothing noise.", "research"),
    "offpolicy.action_noise_std": _f(
        "action units", "TD3: std of the Gaussian exploration noise (0: none).", "research"
    ),
    # [tracking] and [data]
    "tracking.mlflow_uri": _f(
        None,
        "MLflow tracking store (`$MLFLOW_TRACKING_URI`); a relative SQLite path is under the root.",
        "infrastructure",
    ),
    "tracking.experiment": _f(
        None, "The MLflow experiment every run goes to (`$MLFLOW_EXPERIMENT_NAME`).", "infrastructure"
    ),
    "tracking.service_wait_s": _f(
        "s",
        "How long a call waits for an unreachable tracking server or study storage before the command stops.",
        "infrastructure",
    ),
    "data.dataset": _f(None, "Processed dataset the commands read (data/processed/NAME).", "infrastructure"),
    "data.pool_manifest": _f(None, "Pool manifest: the cycle pool and the targets.", "infrastructure"),
}


def field_doc(key: str) -> FieldDoc:
    """The entry of dotted field ``key``; a KeyError names the key when it has none."""
    try:
        return FIELDS[key]
    except KeyError:
        raise KeyError(f"{key}: no entry in workbench.config_fields.FIELDS") from None


def problems(fields: Mapping[str, FieldDoc] = FIELDS) -> list[str]:
    """Every way ``fields`` (:data:`FIELDS`) disagrees with the schema (empty when every field has all
    of it)."""
    schema = list(flatten(WorkbenchConfig()))
    found = [f"{key}: no entry in FIELDS" for key in schema if key not in fields]
    found += [f"{key}: in FIELDS but not a field of the schema" for key in fields if key not in schema]
    if tuple(STATUS_MEANINGS) != STATUSES:
        found.append(f"STATUS_MEANINGS: keys {list(STATUS_MEANINGS)} are not the statuses {list(STATUSES)}")
    for key, doc in fields.items():
        if doc.status not in STATUSES:
            found.append(f"{key}: status {doc.status!r} is not one of {', '.join(STATUSES)}")
        if not doc.meaning.strip() or "\n" in doc.meaning:
            found.append(f"{key}: the meaning must be one non-empty line, got {doc.meaning!r}")
        if doc.unit is not None and not doc.unit.strip():
            found.append(f"{key}: the unit is empty; use None for a field without a unit")
    return found
