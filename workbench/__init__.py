"""HEV energy-management research workbench: transfer-DRL (PPO) EMS for a power-split hybrid.

Reproduces and extends Chen et al., "Data-Driven Transferred Energy Management Strategy for Hybrid
Electric Vehicles via Deep Reinforcement Learning".
"""

from __future__ import annotations

import gymnasium as gym

from workbench._version import __version__ as __version__

# The Gymnasium env id of :class:`workbench.envs.hev.HybridEnergyEnv`. It is registered here by its
# import path, so ``gymnasium.make(ENV_ID)`` works after ``import workbench`` while the env and its
# compiled powertrain (numba) load only when an env is made: the dataset layer and the CLI stay light.
ENV_ID = "workbench/HEV-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="workbench.envs.hev:HybridEnergyEnv")
