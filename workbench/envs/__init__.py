"""Gymnasium and SB3 environments of the HEV energy-management problem.

``import workbench`` registers ``workbench/HEV-v0`` (:class:`HybridEnergyEnv`, by its import path, so
registering does not load this package), so ``gymnasium.make("workbench/HEV-v0")`` works after any
workbench import. Keyword arguments of ``make`` go to the env: ``cycles``, ``config``, ``powertrain``,
``maps_dir``; with none it runs on the UDDS cycle.

:class:`BatchedHybridEnv` (an SB3 VecEnv) is imported lazily, so importing this package (and thus
registering the env) does not import stable-baselines3 and torch.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from workbench import ENV_ID
from workbench.envs._kernel import action_to_engine_torque_nm, engine_torque_to_action, normalise_observation
from workbench.envs.hev import INFO_KEYS, HybridEnergyEnv
from workbench.envs.rollout import PolicyFn, rollout

if TYPE_CHECKING:
    from workbench.envs.batched import BatchedHybridEnv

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
