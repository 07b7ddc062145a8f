"""The shared stepping kernel of the single and the batched env: a packed pool of cycles.

Every cycle's cycle-only quantities (:class:`~workbench.powertrain.model.Demand`) are computed once and
packed into one matrix (a row per step, the columns of :data:`workbench.powertrain.kernel.DEMAND_ROWS`),
so a step of any number of envs is one call of the compiled model
(:func:`workbench.powertrain.kernel.advance_array`: battery bounds, feasibility, projection, step and
eq. (7)'s reward, state by state). Both envs call the same :meth:`CyclePool.advance_packed`, and
:func:`workbench.powertrain.step` runs the same compiled code, so env, DP and API are one model.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from workbench.config import EnvConfig
from workbench.cycles import ACCEL_MAX_M_PER_S2 as ACCEL_MAX_M_PER_S2
from workbench.cycles import SPEED_MAX_M_PER_S as SPEED_MAX_M_PER_S
from workbench.cycles import Cycle
from workbench.powertrain import Powertrain, cycle_demand, feasible_cache, preset
from workbench.powertrain import kernel as kn
from workbench.powertrain.maps import FloatArray
from workbench.powertrain.model import pack_feasible

# Fixed observation bounds of eq. (8): speed and acceleration are the ones of workbench.cycles (imported
# above, re-exported), which the ingest clips cycles to.


def action_max_torque_nm(config: EnvConfig | None = None) -> float:
    """The top of the action's torque range in Nm, eq. (8): ``engine.action_max_torque_nm`` of the
    config's preset (115 Nm for both presets); ``None`` is the default :class:`EnvConfig`."""
    return preset((config if config is not None else EnvConfig()).preset).engine.action_max_torque_nm


def action_to_engine_torque_nm(action: npt.ArrayLike, config: EnvConfig | None = None) -> FloatArray:
    """Normalised action in [-1, 1] (clipped) to the engine torque request in [0, T_max] Nm, eq. (8).

    ``T_max`` = :func:`action_max_torque_nm`. ``config.action_map`` (default ``"linear"``, the paper):
    ``(a + 1) / 2 * T_max``; ``"on-off"``: 0 for ``a <= 0``, else ``T_on + a (T_max - T_on)`` with
    ``T_on = config.engine_on_min_torque_nm``.
    """
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    top = action_max_torque_nm(config)
    if config is None or config.action_map == "linear":
        return np.asarray((a + 1.0) * (0.5 * top))
    low = config.engine_on_min_torque_nm
    return np.asarray(np.where(a <= 0.0, 0.0, low + a * (top - low)))


def engine_torque_to_action(torque_nm: npt.ArrayLike, config: EnvConfig | None = None) -> FloatArray:
    """Inverse of :func:`action_to_engine_torque_nm` (torque clipped to [0, T_max] Nm).

    Under ``"on-off"`` torque 0 gives -1 (engine off) and a torque in (0, T_on) has no action of its
    own: it gives the smallest running request, T_on (the action just above 0).
    """
    top = action_max_torque_nm(config)
    t = np.clip(np.asarray(torque_nm, dtype=np.float64), 0.0, top)
    if config is None or config.action_map == "linear":
        return np.asarray(t / (0.5 * top) - 1.0)
    low = config.engine_on_min_torque_nm
    running = np.maximum((t - low) / (top - low), np.nextafter(0.0, 1.0))
    return np.asarray(np.where(t <= 0.0, -1.0, running))


def engine_torque_from_action(action: float, config: EnvConfig, max_torque_nm: float) -> float:
    """:func:`action_to_engine_torque_nm` of one float, without numpy's per-call overhead (same result);
    ``max_torque_nm`` is :func:`action_max_torque_nm` of ``config`` (looked up once by the caller)."""
    a = min(max(action, -1.0), 1.0)
    if config.action_map == "linear":
        return (a + 1.0) * (0.5 * max_torque_nm)
    low = config.engine_on_min_torque_nm
    return 0.0 if a <= 0.0 else low + a * (max_torque_nm - low)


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
        self.demand = demand
        self._packed = kn.pack_demand(demand._asdict(), self.speed_m_per_s.size)
        self._tables = kn.kernel_tables(pt)
        # Feasibility at the nominal battery bounds and with SOC exactly at soc_max / soc_min, where a
        # charge-sustaining or a random policy spends most steps (see kernel.advance_array).
        packed = [pack_feasible(f) for f in feasible_cache(pt, demand)]
        self._cache_f = np.ascontiguousarray(np.stack([f for f, _ in packed]))
        self._cache_i = np.ascontiguousarray(np.stack([i for _, i in packed]))
        # The normalised observation's (v, a) columns, cycle-only (elementwise the same operations as
        # normalise_observation); the SOC column is filled per step by observation_soc().
        zeros = np.zeros_like(self.speed_m_per_s)
        self.observation_va = normalise_observation(self.speed_m_per_s, self.accel_m_per_s2, zeros)

    def advance_packed(
        self, index: npt.NDArray[np.int64], soc: FloatArray, torque_nm: FloatArray
    ) -> tuple[FloatArray, npt.NDArray[np.bool_], npt.NDArray[np.int8]]:
        """Step the model at global ``index`` (1-D) from ``soc`` with requested engine torque ``torque_nm``.

        Returns the kernel's output: floats (a row per env; columns ``kernel.STEP_FLOAT_FIELDS`` then
        ``kernel.REWARD_FIELDS``), engine on, binding-constraint code.
        """
        n = index.size
        out = np.empty((n, kn.N_ADVANCE_FLOATS))
        on = np.empty(n, dtype=np.bool_)
        code = np.empty(n, dtype=np.int8)
        t = self._tables
        kn.advance_array(
            t.scalars,
            t.ool,
            t.ool_torque_index,
            t.ool_power_index,
            t.mg1,
            t.mg1_speed_index,
            self._packed,
            self._cache_f,
            self._cache_i,
            index,
            soc,
            torque_nm,
            self.config.soc_ref,
            self.config.soc_penalty_weight,
            out,
            on,
            code,
        )
        return out, on, code


def observation_soc(soc: float) -> float:
    """The normalised SOC column of :func:`normalise_observation` for one SOC (before the float32 cast)."""
    return min(max(soc * _OBS_SCALE_SOC + _OBS_OFFSET_SOC, -1.0), 1.0)


def observation_soc_array(soc: FloatArray) -> FloatArray:
    """:func:`observation_soc` of an array of SOCs."""
    return np.minimum(np.maximum(soc * _OBS_SCALE_SOC + _OBS_OFFSET_SOC, -1.0), 1.0)


_OBS_SCALE_SOC = float(_OBS_SCALE[2])
_OBS_OFFSET_SOC = float(_OBS_OFFSET[2])


# --------------------------------------------------------------------------------------------------
# Shared by the single and the batched env
# --------------------------------------------------------------------------------------------------

DEFAULT_CYCLE_ID = "udds"


def as_cycles(cycles: Cycle | Sequence[Cycle] | None) -> list[Cycle]:
    """The env's cycle set: a cycle, a sequence of cycles, or ``None`` for the default (UDDS)."""
    if cycles is None:
        from workbench.data import load_cycle  # the default cycle; the data layer must provide it

        return [load_cycle(DEFAULT_CYCLE_ID)]
    if isinstance(cycles, Cycle):
        return [cycles]
    return list(cycles)


def check_config(cfg: EnvConfig) -> None:
    """Reject an env config the envs cannot run (``ValueError`` naming the field and value)."""
    if cfg.soc_penalty_weight < 0:
        raise ValueError(f"soc_penalty_weight must be >= 0, got {cfg.soc_penalty_weight}")
    if not 0.0 <= cfg.soc_ref <= 1.0:
        raise ValueError(f"soc_ref must be in [0, 1], got {cfg.soc_ref}")
    top = action_max_torque_nm(cfg)
    if not 0.0 <= cfg.engine_on_min_torque_nm < top:
        raise ValueError(
            f"engine_on_min_torque_nm must be in [0, {top}) (the {cfg.preset!r} preset's action range), "
            f"got {cfg.engine_on_min_torque_nm}"
        )


def check_soc(pt: Powertrain, soc: float, name: str) -> None:
    """Reject a SOC outside the preset's bounds (``ValueError`` naming ``name`` and the bounds)."""
    b = pt.params.battery
    if not b.soc_min <= soc <= b.soc_max:
        raise ValueError(
            f"{name} = {soc} lies outside the {pt.name!r} preset's SOC bounds [{b.soc_min}, {b.soc_max}]"
        )
