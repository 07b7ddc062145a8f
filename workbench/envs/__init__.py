"""Gymnasium and SB3 environments of the HEV energy-management problem.

Importing this package registers ``workbench/HEV-v0`` (:class:`HybridEnergyEnv`), so that
``gymnasium.make("workbench/HEV-v0")`` works after ``import workbench.envs`` (and after
``import workbench`` once the package imports ``workbench.envs``). Keyword arguments of ``make`` go to
the env: ``cycles``, ``config``, ``powertrain``, ``maps_dir``; with none it runs on the UDDS cycle.

:class:`BatchedHybridEnv` (an SB3 VecEnv) is imported lazily, so importing this package (and thus
registering the env) does not import stable-baselines3 and torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gymnasium as gym

from workbench.envs._kernel import action_to_engine_torque_nm, engine_torque_to_action, normalise_observation
from workbench.envs.hev import INFO_KEYS, HybridEnergyEnv
from workbench.envs.rollout import PolicyFn, rollout

if TYPE_CHECKING:
    from workbench.envs.batched import BatchedHybridEnv

ENV_ID = "workbench/HEV-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="workbench.envs.hev:HybridEnergyEnv")

__all__ = [
    "ENV_ID",
    "INFO_KEYS",
    "BatchedHybridEnv",
    "HybridEnergyEnv",
    "PolicyFn",
    "action_to_engine_torque_nm",
    "engine_torque_to_action",
    "normalise_observation",
    "rollout",
]


def __getattr__(name: str) -> Any:
    if name == "BatchedHybridEnv":
        from workbench.envs.batched import BatchedHybridEnv

        return BatchedHybridEnv
    raise AttributeError(f"module 'workbench.envs' has no attribute {name!r}")
