"""``rollout``: run one episode of a policy and return its per-second trajectory as a polars DataFrame."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt
import polars as pl

from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.envs.hev import INFO_KEYS, HybridEnergyEnv
from workbench.powertrain import Powertrain

PolicyFn = Callable[[npt.NDArray[np.float32], int], Any]
"""``policy(observation, t_s) -> action``: normalised action in [-1, 1] (or torque in Nm, see rollout)."""


def rollout(
    env_or_cycle: HybridEnergyEnv | Cycle,
    policy: PolicyFn,
    *,
    config: EnvConfig | None = None,
    powertrain: Powertrain | None = None,
    seed: int | None = None,
    initial_soc: float | None = None,
    action_in_nm: bool = False,
) -> pl.DataFrame:
    """One whole episode; one row per 1 s step with the columns :data:`~workbench.envs.hev.INFO_KEYS`.

    ``env_or_cycle``: an env (its next episode is run; ``seed`` is passed to ``reset``) or a cycle (an
    env is built over it with ``config`` and ``powertrain``). ``policy(obs, t_s)`` returns the action:
    the normalised action in [-1, 1], or, with ``action_in_nm=True``, the engine torque request in Nm
    (as the DP/ECMS baselines compute it). Every request goes through the env's projection.
    """
    if isinstance(env_or_cycle, Cycle):
        env = HybridEnergyEnv(env_or_cycle, config=config, powertrain=powertrain)
    elif isinstance(env_or_cycle, HybridEnergyEnv):
        env = env_or_cycle
    else:
        raise TypeError(f"rollout needs a HybridEnergyEnv or a Cycle, got {type(env_or_cycle).__name__}")
    options = {} if initial_soc is None else {"initial_soc": initial_soc}
    obs, _ = env.reset(seed=seed, options=options)
    columns: dict[str, list[Any]] = {k: [] for k in INFO_KEYS}
    terminated = truncated = False
    while not (terminated or truncated):
        action = policy(obs, env.t_s)
        if action_in_nm:
            obs, _, terminated, truncated, info = env.step_torque(float(np.asarray(action).reshape(-1)[0]))
        else:
            obs, _, terminated, truncated, info = env.step(np.asarray(action, dtype=np.float32).reshape(1))
        for k in INFO_KEYS:
            columns[k].append(info[k])
    return pl.DataFrame(columns)
