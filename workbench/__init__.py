"""HEV energy-management research workbench: transfer-DRL (PPO) EMS for a power-split hybrid.

Reproduces and extends Chen et al., "Data-Driven Transferred Energy Management Strategy for Hybrid
Electric Vehicles via Deep Reinforcement Learning".
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("workbench")
except PackageNotFoundError:  # pragma: no cover - running from a source tree without install
    __version__ = "0.0.0"

# Registers the Gymnasium env id ``workbench/HEV-v0`` (see workbench.envs), so that
# ``gymnasium.make("workbench/HEV-v0")`` works after ``import workbench``.
import workbench.envs  # noqa: F401
