"""The shared stepping kernel of the single and the batched env: a packed pool of cycles.

Every cycle's cycle-only quantities (:class:`~workbench.powertrain.model.Demand` and the three
:class:`~workbench.powertrain.model.Feasible` caches of :func:`~workbench.powertrain.feasible_cache`)
are computed once and packed into one matrix per dtype, so a step of any number of envs is one gather
plus the model calls. Both envs call the same :meth:`CyclePool.advance`, which calls
:func:`workbench.powertrain.step`, so they are the same model.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt

from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.powertrain import (
    Demand,
    Feasible,
    Powertrain,
    RewardTerms,
    StepResult,
    cycle_demand,
    feasible_cache,
    feasible_engine_torque,
    reward_terms,
    step,
)
from workbench.powertrain.maps import FloatArray

# Fixed observation bounds of eq. (8).
SPEED_MAX_M_PER_S = 45.0
ACCEL_MAX_M_PER_S2 = 5.0
ENGINE_TORQUE_MAX_NM = 115.0  # eq. (8): T_ICE in [0, 115] Nm


def action_to_engine_torque_nm(action: npt.ArrayLike) -> FloatArray:
    """Normalised action in [-1, 1] (clipped) to engine torque in [0, 115] Nm, eq. (8)."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return np.asarray((a + 1.0) * (0.5 * ENGINE_TORQUE_MAX_NM))


def engine_torque_to_action(torque_nm: npt.ArrayLike) -> FloatArray:
    """Inverse of :func:`action_to_engine_torque_nm` (torque clipped to [0, 115] Nm)."""
    t = np.clip(np.asarray(torque_nm, dtype=np.float64), 0.0, ENGINE_TORQUE_MAX_NM)
    return np.asarray(t / (0.5 * ENGINE_TORQUE_MAX_NM) - 1.0)


_OBS_SCALE = np.array([2.0 / SPEED_MAX_M_PER_S, 1.0 / ACCEL_MAX_M_PER_S2, 2.0])
_OBS_OFFSET = np.array([-1.0, 0.0, -1.0])


def normalise_observation(
    speed_m_per_s: npt.ArrayLike, accel_m_per_s2: npt.ArrayLike, soc: npt.ArrayLike
) -> npt.NDArray[np.float32]:
    """(v, a, SOC) to [-1, 1]^3 with the fixed bounds of eq. (8), clipped; shape (..., 3), float32."""
    x = np.stack(np.broadcast_arrays(speed_m_per_s, accel_m_per_s2, soc), axis=-1).astype(np.float64)
    return normalise_stacked(x)


def normalise_stacked(x: FloatArray) -> npt.NDArray[np.float32]:
    """:func:`normalise_observation` of an array whose last axis is (v, a, SOC)."""
    clipped: FloatArray = np.clip(x * _OBS_SCALE + _OBS_OFFSET, -1.0, 1.0)
    return clipped.astype(np.float32)


class Advance(NamedTuple):
    """One step of the kernel: the model's result and the reward terms of eq. (7)."""

    result: StepResult
    reward: RewardTerms


class CyclePool:
    """Cycles packed for fast stepping; global index ``offset[c] + t`` is step ``t`` of cycle ``c``."""

    def __init__(self, pt: Powertrain, cycles: Sequence[Cycle], config: EnvConfig) -> None:
        if not cycles:
            raise ValueError("the env needs at least one cycle")
        for c in cycles:
            if not isinstance(c, Cycle):
                raise TypeError(f"expected workbench.cycles.Cycle objects, got {type(c).__name__}")
        self.pt = pt
        self.config = config
        self.cycles = list(cycles)
        lengths = np.array([c.duration_s for c in self.cycles], dtype=np.int64)
        self.lengths = lengths
        self.offsets = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
        self.speed_m_per_s = np.concatenate([c.speed_m_per_s for c in self.cycles])
        self.accel_m_per_s2 = np.concatenate([c.accel_m_per_s2 for c in self.cycles])
        demand = cycle_demand(pt, self.speed_m_per_s, self.accel_m_per_s2)
        caches = feasible_cache(pt, demand)
        n_d, n_f = len(Demand._fields), len(Feasible._fields)
        self._mats, self._order = _pack([*demand, *caches[0], *caches[1], *caches[2]])
        self._splits = (n_d, n_d + n_f, n_d + 2 * n_f)
        self.demand = demand
        # The normalised observation's (v, a) columns, cycle-only (elementwise the same operations as
        # normalise_observation); the SOC column is filled per step by observation_soc().
        zeros = np.zeros_like(self.speed_m_per_s)
        self.observation_va = normalise_observation(self.speed_m_per_s, self.accel_m_per_s2, zeros)

    def demand_at(self, index: npt.NDArray[np.int64] | np.int64) -> tuple[Demand, tuple[Feasible, ...]]:
        """Demand and feasibility caches of the steps at global ``index`` (one gather per dtype)."""
        values = _unpack(self._mats, self._order, index)
        a, b, c = self._splits
        return Demand._make(values[:a]), (
            Feasible._make(values[a:b]),
            Feasible._make(values[b:c]),
            Feasible._make(values[c:]),
        )

    def advance(
        self,
        index: npt.NDArray[np.int64] | np.int64,
        soc: FloatArray | np.float64,
        torque_nm: FloatArray | np.float64,
    ) -> Advance:
        """Step the model at global ``index`` from ``soc`` with requested engine torque ``torque_nm``."""
        d, caches = self.demand_at(index)
        f = feasible_engine_torque(self.pt, d, soc, nominal=caches)
        r = step(self.pt, d, soc, torque_nm, feasible=f)
        terms = reward_terms(
            r.fuel_rate_g_per_s, r.soc_next, self.config.soc_ref, self.config.soc_penalty_weight
        )
        return Advance(r, terms)


def observation_soc(soc: float) -> float:
    """The normalised SOC column of :func:`normalise_observation` for one SOC (before the float32 cast)."""
    return min(max(soc * _OBS_SCALE_SOC + _OBS_OFFSET_SOC, -1.0), 1.0)


def observation_soc_array(soc: FloatArray) -> FloatArray:
    """:func:`observation_soc` of an array of SOCs."""
    return np.minimum(np.maximum(soc * _OBS_SCALE_SOC + _OBS_OFFSET_SOC, -1.0), 1.0)


_OBS_SCALE_SOC = float(_OBS_SCALE[2])
_OBS_OFFSET_SOC = float(_OBS_OFFSET[2])

_Mats = tuple[FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.int8]]


def _pack(columns: Sequence[npt.ArrayLike]) -> tuple[_Mats, list[int]]:
    """Stack 1-D columns into a float64, a bool and an int8 matrix, and the order that restores them."""
    groups: dict[str, list[npt.NDArray[np.generic]]] = {"f": [], "b": [], "i": []}
    kinds = []
    for value in columns:
        arr = np.asarray(value)
        kind = "b" if arr.dtype == np.bool_ else "i" if arr.dtype == np.int8 else "f"
        kinds.append((kind, len(groups[kind])))
        groups[kind].append(arr)
    n = np.asarray(columns[0]).shape[0]

    def stack(kind: str, dtype: type) -> npt.NDArray[Any]:
        cols = groups[kind]
        return np.ascontiguousarray(np.stack(cols).astype(dtype) if cols else np.zeros((0, n), dtype=dtype))

    base = {"f": 0, "b": len(groups["f"]), "i": len(groups["f"]) + len(groups["b"])}
    order = [base[kind] + i for kind, i in kinds]
    return (stack("f", np.float64), stack("b", np.bool_), stack("i", np.int8)), order


def _unpack(mats: _Mats, order: list[int], index: npt.NDArray[np.int64] | np.int64) -> list[Any]:
    """The columns at ``index`` (rows of each matrix, one gather per dtype), in the packed order."""
    rows = [*mats[0][:, index], *mats[1][:, index], *mats[2][:, index]]
    return [rows[i] for i in order]
