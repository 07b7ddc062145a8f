"""The PPO search space of ``tune_ppo``: sampled where the objective is smooth, converted in one place.

Optuna sees *search* parameters (``learning_rate`` and ``ent_coef`` on a log scale, ``one_minus_gamma``
on a log scale, ``net_arch`` as a label like ``"64x64"``); :func:`to_ppo` converts them to the real
``ppo.*`` values and :func:`to_env` picks the ``env.*`` ones (``action_map``), which are what the trial
records and what ``study best`` exports. Besides the PPO hyperparameters the space holds the two
options behind ``studies/configs/ppo_tuned.toml`` (the action map and the SOC charge value), so a tuning
study can find or refute them on its own.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import optuna

from workbench.config import WorkbenchConfig, replace
from workbench.studies.definition import SearchSpace


def suggest(trial: optuna.Trial, space: SearchSpace) -> dict[str, Any]:
    """Sample one point of ``space`` (search parameters, see the module docstring)."""
    return {
        "learning_rate": trial.suggest_float("learning_rate", *space.learning_rate, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", *space.one_minus_gamma, log=True),
        "n_steps": trial.suggest_categorical("n_steps", list(space.n_steps)),
        "batch_size": trial.suggest_categorical("batch_size", list(space.batch_size)),
        "n_epochs": trial.suggest_int("n_epochs", *space.n_epochs),
        "gae_lambda": trial.suggest_float("gae_lambda", *space.gae_lambda),
        "clip_range": trial.suggest_float("clip_range", *space.clip_range),
        "ent_coef": trial.suggest_float("ent_coef", *space.ent_coef, log=True),
        "net_arch": trial.suggest_categorical("net_arch", list(space.net_arch)),
        "charge_value_g_per_soc": trial.suggest_float(
            "charge_value_g_per_soc", *space.charge_value_g_per_soc
        ),
        "action_map": trial.suggest_categorical("action_map", list(space.action_map)),
    }


def arch_label(net_arch: tuple[int, ...]) -> str:
    return "x".join(str(n) for n in net_arch)


def search_params(cfg: WorkbenchConfig) -> dict[str, Any]:
    """The search parameters of a config (the inverse of :func:`to_ppo` and :func:`to_env`)."""
    ppo = cfg.ppo
    return {
        "learning_rate": ppo.learning_rate,
        "one_minus_gamma": round(1.0 - ppo.gamma, 12),
        "n_steps": ppo.n_steps,
        "batch_size": ppo.batch_size,
        "n_epochs": ppo.n_epochs,
        "gae_lambda": ppo.gae_lambda,
        "clip_range": ppo.clip_range,
        "ent_coef": ppo.ent_coef,
        "net_arch": arch_label(ppo.net_arch),
        "charge_value_g_per_soc": ppo.charge_value_g_per_soc,
        "action_map": cfg.env.action_map,
    }


def to_ppo(params: dict[str, Any]) -> dict[str, Any]:
    """The one conversion from search parameters to ``ppo.*`` values."""
    return {
        "learning_rate": float(params["learning_rate"]),
        "gamma": 1.0 - float(params["one_minus_gamma"]),
        "n_steps": int(params["n_steps"]),
        "batch_size": int(params["batch_size"]),
        "n_epochs": int(params["n_epochs"]),
        "gae_lambda": float(params["gae_lambda"]),
        "clip_range": float(params["clip_range"]),
        "ent_coef": float(params["ent_coef"]),
        "net_arch": tuple(int(n) for n in str(params["net_arch"]).split("x")),
        "charge_value_g_per_soc": float(params["charge_value_g_per_soc"]),
    }


def to_env(params: dict[str, Any]) -> dict[str, Any]:
    """The ``env.*`` values of search parameters (the action map is a property of the env, not of PPO)."""
    return {"action_map": str(params["action_map"])}


def apply(cfg: WorkbenchConfig, params: dict[str, Any]) -> WorkbenchConfig:
    """``cfg`` with the PPO section and the searched env fields set from search parameters."""
    return dataclasses.replace(
        cfg, ppo=replace(cfg.ppo, **to_ppo(params)), env=replace(cfg.env, **to_env(params))
    )


def check_defaults_in_space(space: SearchSpace, cfg: WorkbenchConfig) -> list[str]:
    """Search parameters of ``cfg`` that lie outside ``space`` (the reference trial must be inside)."""
    params = search_params(cfg)
    bad: list[str] = []
    for name, value in params.items():
        choices = getattr(space, name)
        if isinstance(value, str) or name in ("n_steps", "batch_size"):
            if value not in choices:
                bad.append(f"{name}={value} not in {list(choices)}")
        elif not choices[0] <= value <= choices[-1]:
            bad.append(f"{name}={value} outside [{choices[0]}, {choices[-1]}]")
    return bad
