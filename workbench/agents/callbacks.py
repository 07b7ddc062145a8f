"""SB3 callbacks of a training run: the divergence guard, the per-episode recorder and the progress bar.

All are small ``BaseCallback`` subclasses. The guard raises :class:`TrainingDivergedError`, which ends
``learn`` at once; the agent API turns it into a FAILED run with the reason as ``failure_reason``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback

from workbench.agents.mlflow_logging import MetricBuffer
from workbench.progress import Bar

# Termination signals caught while a run is open (workbench.agents.lifecycle.sigterm_raises). The handler
# raises SystemExit at once, but Python swallows an exception raised inside a finaliser or a weakref
# callback ("Exception ignored in ..."; seen under load while SQLAlchemy collects garbage), so the
# signal is also kept here and raised again at the next safe point: every env step of SB3's learn
# (TerminationCheck), every iteration of the vectorised trainer and when the run's context exits.
PENDING_TERMINATION: list[int] = []


def raise_if_terminated() -> None:
    """Raise ``SystemExit(128 + signum)`` for a termination signal that arrived and was swallowed."""
    if PENDING_TERMINATION:
        raise SystemExit(128 + PENDING_TERMINATION[0])


class TerminationCheck(BaseCallback):
    """Ends ``learn`` with ``SystemExit`` once a termination signal is pending (see above)."""

    def _on_step(self) -> bool:
        raise_if_terminated()
        return True


class TrainingDivergedError(RuntimeError):
    """PPO produced a non-finite loss, value, action or parameter; the message says which and when."""


def _first_non_finite(values: Any) -> float | None:
    """The first NaN/inf of an array-like (numpy or torch), None when all are finite."""
    arr = values.detach().cpu().numpy() if isinstance(values, torch.Tensor) else np.asarray(values)
    if arr.size == 0 or not np.issubdtype(arr.dtype, np.floating):
        return None
    bad = ~np.isfinite(arr)
    return float(arr[bad].flat[0]) if bad.any() else None


def divergence_in_update(model: Any, exc: ValueError) -> str | None:
    """Why a ``ValueError`` raised inside SB3's ``train()`` is a divergence, or None if it is not.

    A too-large step can break the parameters in the middle of an update's epochs; the next minibatch
    then fails in torch's distribution argument check ("Expected parameter loc ... to satisfy the
    constraint ...") before any callback runs. Non-finite parameters, or that check failing, count
    as divergence.
    """
    for name, param in model.policy.named_parameters():
        bad = _first_non_finite(param)
        if bad is not None:
            return f"policy parameter {name} became {bad} during an update (timestep {model.num_timesteps})"
    message = str(exc)
    if message.startswith("Expected parameter"):
        first = message.splitlines()[0]
        return (
            f"the action distribution became invalid during an update "
            f"(timestep {model.num_timesteps}): {first}"
        )
    return None


class DivergenceGuard(BaseCallback):
    """Stops training on the first NaN or inf in losses, parameters, values, actions or rewards.

    Checked after every update (at the start of the next rollout and by :meth:`check_update` after
    ``learn``): the ``train/*`` losses SB3 just recorded and every policy parameter. Checked at every
    step: the sampled actions, the value estimates and the rewards.
    """

    def check_update(self) -> None:
        """Raise :class:`TrainingDivergedError` if the last update left a non-finite loss or parameter."""
        updates = int(getattr(self.model, "_n_updates", 0))
        for key, value in self.model.logger.name_to_value.items():
            numeric = isinstance(value, int | float | np.number)
            if key.startswith("train/") and numeric and not math.isfinite(float(value)):
                raise TrainingDivergedError(
                    f"{key} is {float(value)} after {updates} gradient steps "
                    f"(timestep {self.model.num_timesteps}); the learning rate may be too high"
                )
        for name, param in self.model.policy.named_parameters():
            bad = _first_non_finite(param)
            if bad is not None:
                raise TrainingDivergedError(
                    f"policy parameter {name} holds {bad} after {updates} gradient steps "
                    f"(timestep {self.model.num_timesteps}); the learning rate may be too high"
                )

    def _on_rollout_start(self) -> None:
        self.check_update()

    def _on_step(self) -> bool:
        for name in ("actions", "values", "rewards"):
            if name in self.locals:
                bad = _first_non_finite(self.locals[name])
                if bad is not None:
                    raise TrainingDivergedError(
                        f"{name} hold {bad} at timestep {self.model.num_timesteps}; "
                        "the policy or the environment produced a non-finite number"
                    )
        return True


class EpisodeRecorder(BaseCallback):
    """Records every finished episode (total reward, fuel, final SOC, wall-clock end) and can stop training.

    Reads the episode-end infos of :class:`workbench.envs.BatchedHybridEnv` (``episode["r"]``,
    ``episode_fuel_g``, ``episode_final_soc``).

    Episode ``i`` (numbered from 0 in the order episodes end; ties within one step by env index) is
    logged as ``episode/total_reward``, ``episode/fuel_g``, ``episode/final_soc`` and
    ``episode/end_wall_s`` at step ``i``. With ``max_episodes``, training stops at the start of the first
    rollout after that many episodes ended, so the rollout holding the last episode is still learned
    from; only the first ``max_episodes`` episodes are kept.
    """

    def __init__(self, buffer: MetricBuffer, max_episodes: int | None = None) -> None:
        super().__init__(verbose=0)
        self.buffer = buffer
        self.max_episodes = max_episodes
        self.rewards: list[float] = []
        self.fuel_g: list[float] = []
        self.final_soc: list[float] = []
        self.end_wall_s: list[float] = []
        self._t0 = time.perf_counter()
        self._stop = False

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()

    @property
    def done(self) -> bool:
        """Whether ``max_episodes`` episodes have ended."""
        return self.max_episodes is not None and len(self.rewards) >= self.max_episodes

    def _record(self, info: Mapping[str, Any]) -> None:
        if self.done:
            return
        index = len(self.rewards)
        values = {
            "episode/total_reward": float(info["episode"]["r"]),
            "episode/fuel_g": float(info["episode_fuel_g"]),
            "episode/final_soc": float(info["episode_final_soc"]),
            "episode/end_wall_s": time.perf_counter() - self._t0,
        }
        self.rewards.append(values["episode/total_reward"])
        self.fuel_g.append(values["episode/fuel_g"])
        self.final_soc.append(values["episode/final_soc"])
        self.end_wall_s.append(values["episode/end_wall_s"])
        self.buffer.add_many(values, index)

    def _on_rollout_start(self) -> None:
        self._stop = self.done

    def _on_step(self) -> bool:
        if self._stop:
            return False
        dones = self.locals["dones"]
        if np.any(dones):
            infos = self.locals["infos"]
            for i in np.flatnonzero(dones):
                self._record(infos[int(i)])
        return True


class ProgressBarCallback(BaseCallback):
    """Feeds a :mod:`workbench.progress` bar: timesteps done (episodes with an episode budget), steps/s
    and the latest episode's total reward (eq. (7), as :class:`EpisodeRecorder` recorded it).

    Put it after ``recorder`` in the callback list, so an episode that ends in a step is counted in it.
    """

    def __init__(self, bar: Bar, recorder: EpisodeRecorder, count_episodes: bool) -> None:
        super().__init__(verbose=0)
        self.bar = bar
        self.recorder = recorder
        self.count_episodes = count_episodes
        self._t0 = time.perf_counter()
        self._start_timesteps = 0

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        self._start_timesteps = self.model.num_timesteps

    def _on_step(self) -> bool:
        rewards = self.recorder.rewards
        elapsed_s = time.perf_counter() - self._t0
        rate = (self.num_timesteps - self._start_timesteps) / elapsed_s if elapsed_s > 0 else 0.0
        note = f"{rate:,.0f} steps/s"
        if rewards:
            note += f", episode {len(rewards)} reward {rewards[-1]:.4g}"
        self.bar.update(len(rewards) if self.count_episodes else self.num_timesteps, note)
        return True
