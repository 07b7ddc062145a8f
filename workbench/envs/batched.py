"""``BatchedHybridEnv``: N episodes of :class:`~workbench.envs.hev.HybridEnergyEnv` stepped as arrays.

An SB3 :class:`~stable_baselines3.common.vec_env.VecEnv`: one ``step`` call advances all N envs with
one gather and one call of the powertrain model on arrays of length N (no Python loop per env).
Each env has its own cycle set, RNG and episode; env ``i`` seeded ``seed + i`` produces exactly the
same observations, rewards and infos as a ``HybridEnergyEnv`` over the same cycles reset with seed
``seed + i`` (tested bit for bit).

Auto-reset follows SB3's ``DummyVecEnv``: when env ``i`` finishes, ``dones[i]`` is True, its info
holds ``terminal_observation`` and ``TimeLimit.truncated`` (always False: episodes end with the
cycle; with ``full_info`` every step's info has it, as in ``DummyVecEnv``) and the returned
observation is the first of its next episode. A finished episode's info also holds
``episode`` = ``{"r": return, "l": length, "t": seconds since start}`` (as SB3's ``Monitor``)
and ``episode_fuel_g``, ``episode_final_soc``, ``episode_cycle_id``. Per-step infos are otherwise
empty unless ``full_info=True``, which gives every env the full info dict of ``HybridEnergyEnv``
(slow: it builds N dicts of Python floats per step). ``last_soc_change`` holds the last step's SOC
change of every env.
"""

from __future__ import annotations

import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import numpy.typing as npt
from gymnasium.utils import seeding
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.envs._kernel import (
    CyclePool,
    action_to_engine_torque_nm,
    as_cycles,
    check_config,
    check_soc,
    observation_box,
    observation_soc_array,
    power_action_map,
    soc_observation,
)
from workbench.envs.hev import step_info
from workbench.powertrain import Powertrain
from workbench.powertrain import kernel as kn

# Attributes that hold one element per env (element i is env i's); the others are shared by all envs.
PER_ENV_ATTRS = frozenset({"soc", "cycle_ids", "last_soc_change"})


class BatchedHybridEnv(VecEnv):
    """N ``HybridEnergyEnv`` episodes as one SB3 VecEnv; see the module docstring."""

    def __init__(
        self,
        cycle_sets: Sequence[Cycle | Sequence[Cycle]],
        config: EnvConfig | None = None,
        powertrain: Powertrain | None = None,
        maps_dir: str | Path | None = None,
        full_info: bool = False,
    ) -> None:
        """``cycle_sets[i]`` is env ``i``'s cycle or cycle set (see :meth:`from_pool` for a shared pool)."""
        if len(cycle_sets) == 0:
            raise ValueError("BatchedHybridEnv needs at least one env (one cycle set per env)")
        self.config = config if config is not None else EnvConfig()
        check_config(self.config)
        self.powertrain = (
            powertrain if powertrain is not None else load_powertrain(self.config.vehicle, maps_dir)
        )
        sets = [as_cycles(s) for s in cycle_sets]
        unique: dict[int, int] = {}
        pool_cycles: list[Cycle] = []
        self._sets: list[npt.NDArray[np.int64]] = []
        for s in sets:
            ids = []
            for c in s:
                if id(c) not in unique:
                    unique[id(c)] = len(pool_cycles)
                    pool_cycles.append(c)
                ids.append(unique[id(c)])
            self._sets.append(np.asarray(ids, dtype=np.int64))
        self.pool = CyclePool(self.powertrain, pool_cycles, self.config)
        n = len(sets)
        if self.config.action_map == "power":
            power_action_map(self.config, self.powertrain)  # rejects a bad engine_on_min_power_kw now
        self._soc_observation = soc_observation(self.config, self.powertrain)
        observation_space = observation_box(self._soc_observation, self.config)
        action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self.render_mode = None  # read by VecEnv.__init__ through get_attr
        super().__init__(n, observation_space, action_space)
        self.full_info = full_info
        self._rngs: list[np.random.Generator] = [seeding.np_random(None)[0] for _ in range(n)]
        self._next_sequential = np.zeros(n, dtype=np.int64)
        self._cycle = np.zeros(n, dtype=np.int64)  # index into the pool
        self._offset = np.zeros(n, dtype=np.int64)
        self._length = np.ones(n, dtype=np.int64)
        self._t = np.zeros(n, dtype=np.int64)
        self._soc = np.full(n, self.config.initial_soc)
        # The last step's SOC_{t+1} - SOC_t of every env (of the episode that step belonged to, also
        # when it ended the episode): what a training-only reward shaping needs.
        self.last_soc_change = np.zeros(n)
        self._return = np.zeros(n)
        self._fuel_total_g = np.zeros(n)
        self._distance_m = np.zeros(n)
        self._start_time = time.time()
        self._actions: npt.NDArray[np.float64] = np.zeros(n)

    @classmethod
    def from_pool(
        cls,
        cycles: Sequence[Cycle],
        num_envs: int,
        config: EnvConfig | None = None,
        powertrain: Powertrain | None = None,
        full_info: bool = False,
    ) -> BatchedHybridEnv:
        """``num_envs`` envs that each draw episodes from the same cycle list."""
        return cls([list(cycles)] * num_envs, config, powertrain, full_info=full_info)

    # ------------------------------------------------------------------ episode bookkeeping

    def _pick_cycles(self, envs: npt.NDArray[np.int64]) -> None:
        """Start new episodes in ``envs`` (a Python loop over finishing envs only, usually none)."""
        for i in envs.tolist():
            choices = self._sets[i]
            if self.config.cycle_order == "sequential":
                k = int(self._next_sequential[i] % choices.size)
                self._next_sequential[i] += 1
            else:
                k = int(self._rngs[i].integers(choices.size))
            c = int(choices[k])
            self._cycle[i] = c
            self._offset[i] = self.pool.offsets[c]
            self._length[i] = self.pool.lengths[c]
        self._t[envs] = 0
        self._soc[envs] = self.config.initial_soc
        self._return[envs] = 0.0
        self._fuel_total_g[envs] = 0.0
        self._distance_m[envs] = 0.0

    def _observations(self) -> npt.NDArray[np.float32]:
        g = self._offset + np.minimum(self._t, self._length - 1)
        obs = self.pool.observation_va[g]  # a copy (fancy index); as normalise_observation
        obs[:, 2] = observation_soc_array(self._soc, self._soc_observation)
        return obs

    # ------------------------------------------------------------------ VecEnv API

    def reset(self) -> VecEnvObs:
        for i in range(self.num_envs):
            if self._seeds[i] is not None:
                self._rngs[i] = seeding.np_random(self._seeds[i])[0]
        self._reset_seeds()
        for i, opts in enumerate(self._options):
            if opts:
                raise ValueError(f"BatchedHybridEnv does not take reset options, env {i} got {opts}")
        self._reset_options()
        self._pick_cycles(np.arange(self.num_envs, dtype=np.int64))
        check_soc(self.powertrain, self.config.initial_soc, "initial_soc")
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._observations()

    def step_async(self, actions: npt.NDArray[Any]) -> None:
        self._actions = action_to_engine_torque_nm(
            np.asarray(actions, dtype=np.float64).reshape(self.num_envs), self.config, self.powertrain
        )

    def step_wait(self) -> VecEnvStepReturn:
        return self.step_torque(self._actions)

    def step_torque(self, engine_torque_nm: npt.ArrayLike) -> VecEnvStepReturn:
        """Step all envs with engine torque requests in Nm (shape (N,)) instead of normalised actions."""
        torque = np.asarray(engine_torque_nm, dtype=np.float64).reshape(self.num_envs)
        g = self._offset + self._t
        out, on, code = self.pool.advance_packed(g, self._soc, torque)
        rewards = out[:, kn.O_REWARD].copy()
        self._return += rewards
        self._fuel_total_g += out[:, kn.O_FUEL]
        self._distance_m += self.pool.demand.speed_m_per_s[g]
        if self.full_info:
            infos = []
            for i, row in enumerate(out.tolist()):
                gi = int(g[i])
                info = step_info(
                    self.pool.cycles[int(self._cycle[i])].cycle_id,
                    int(self._t[i]),
                    float(self.pool.speed_m_per_s[gi]),
                    float(self.pool.accel_m_per_s2[gi]),
                    row,
                    bool(on[i]),
                    int(code[i]),
                    float(self._fuel_total_g[i]),
                    float(self._distance_m[i]),
                )
                info["TimeLimit.truncated"] = False  # as DummyVecEnv, on every step
                infos.append(info)
        else:
            infos = [{} for _ in range(self.num_envs)]
        self.last_soc_change = out[:, kn.O_SOC_NEXT] - self._soc
        self._soc = out[:, kn.O_SOC_NEXT].copy()
        self._t += 1
        dones = self._t >= self._length
        obs = self._observations()
        if bool(np.any(dones)):
            finished = np.flatnonzero(dones)
            elapsed = round(time.time() - self._start_time, 6)
            for i in finished.tolist():
                infos[i]["terminal_observation"] = obs[i].copy()
                infos[i]["TimeLimit.truncated"] = False
                infos[i]["episode"] = {"r": float(self._return[i]), "l": int(self._t[i]), "t": elapsed}
                infos[i]["episode_fuel_g"] = float(self._fuel_total_g[i])
                infos[i]["episode_final_soc"] = float(self._soc[i])
                infos[i]["episode_cycle_id"] = self.pool.cycles[int(self._cycle[i])].cycle_id
            self._pick_cycles(finished.astype(np.int64))
            obs[finished] = self._observations()[finished]
        return obs, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        """Nothing to release (no subprocesses)."""

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of each env in ``indices``: its own element for the per-env attributes
        (:data:`PER_ENV_ATTRS`), else the value all envs share."""
        envs = self._checked_indices(indices)
        value = getattr(self, attr_name)
        if attr_name in PER_ENV_ATTRS:
            return [value[i] for i in envs]
        return [value for _ in envs]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set a shared attribute; the envs hold one value, so ``indices`` must name all of them."""
        envs = self._checked_indices(indices)
        if attr_name in PER_ENV_ATTRS:
            raise AttributeError(f"BatchedHybridEnv.{attr_name} is per-env state and cannot be set")
        if sorted(set(envs)) != list(range(self.num_envs)):
            raise ValueError(
                f"BatchedHybridEnv holds one {attr_name!r} for all {self.num_envs} envs, so set_attr cannot "
                f"set it for envs {envs} only; pass indices=None (all envs)"
            )
        setattr(self, attr_name, value)

    def env_method(
        self, method_name: str, *method_args: Any, indices: VecEnvIndices = None, **method_kwargs: Any
    ) -> list[Any]:
        method = getattr(self, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(
        self, wrapper_class: type[gym.Wrapper[Any, Any, Any, Any]], indices: VecEnvIndices = None
    ) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def _get_indices(self, indices: VecEnvIndices) -> Iterable[int]:
        if indices is None:
            return range(self.num_envs)
        if isinstance(indices, int):
            return [indices]
        return indices

    def _checked_indices(self, indices: VecEnvIndices) -> list[int]:
        """``indices`` as a list of env indices, each in ``[0, num_envs)`` (``IndexError`` otherwise)."""
        envs = [int(i) for i in self._get_indices(indices)]
        bad = [i for i in envs if not 0 <= i < self.num_envs]
        if bad:
            raise IndexError(f"env indices {bad} out of range: BatchedHybridEnv has {self.num_envs} envs")
        return envs

    @property
    def soc(self) -> npt.NDArray[np.float64]:
        """Current SOC of every env."""
        return self._soc.copy()

    @property
    def cycle_ids(self) -> list[str]:
        """The cycle id of every env's current episode."""
        return [self.pool.cycles[int(c)].cycle_id for c in self._cycle]
