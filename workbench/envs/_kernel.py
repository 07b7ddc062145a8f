"""The shared stepping kernel of the single and the batched env: a packed pool of cycles.

Every cycle's cycle-only quantities (:class:`~workbench.powertrain.model.Demand`) are computed once and
packed into one matrix (a row per step, the columns of :data:`workbench.powertrain.kernel.DEMAND_ROWS`),
so a step of any number of envs is one call of the compiled model
(:func:`workbench.powertrain.kernel.advance_array`: battery bounds, feasibility, projection, step and
eq. (7)'s reward, state by state). Both envs call the same :meth:`CyclePool.advance_packed`, and
:func:`workbench.powertrain.step` runs the same compiled code, so env, DP and API are one model.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from typing import get_args, get_type_hints

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from workbench.config import EnvConfig
from workbench.cycles import ACCEL_MAX_M_PER_S2 as ACCEL_MAX_M_PER_S2
from workbench.cycles import SPEED_MAX_M_PER_S as SPEED_MAX_M_PER_S
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.powertrain import Powertrain, cycle_demand, feasible_cache
from workbench.powertrain import kernel as kn
from workbench.powertrain.maps import FloatArray
from workbench.powertrain.model import pack_feasible

# Fixed observation bounds of eq. (8): speed and acceleration are the ones of workbench.cycles (imported
# above, re-exported), which the ingest clips cycles to.


def action_max_torque_nm(config: EnvConfig | None = None, powertrain: Powertrain | None = None) -> float:
    """The top of the action's torque range in Nm, eq. (8): ``engine.action_max_torque_nm`` of
    ``powertrain``, else of the config's vehicle (115 Nm for paper and prius-nhw20); ``None`` is the
    default :class:`EnvConfig`. Envs pass their powertrain: a step reads no vehicle file."""
    if powertrain is not None:
        return powertrain.params.engine.action_max_torque_nm
    return load_powertrain(
        (config if config is not None else EnvConfig()).vehicle
    ).params.engine.action_max_torque_nm


ACTION_MAPS: tuple[str, ...] = get_args(get_type_hints(EnvConfig)["action_map"])
SOC_OBSERVATIONS: tuple[str, ...] = get_args(get_type_hints(EnvConfig)["soc_observation"])


@dataclasses.dataclass(frozen=True, eq=False)
class PowerActionMap:
    """The parameters of ``action_map = "power"``: the action is engine power along the OOL.

    ``P(a) = (a + 1) / 2 * top_power_kw`` for ``a`` in [-1, 1]; the engine is off (torque 0) for
    ``a < threshold_action``, the action at which ``P`` reaches ``min_power_kw``
    (``EnvConfig.engine_on_min_power_kw``); at and above it the torque is the OOL's torque at ``P``
    (``np.interp`` over the OOL's power table, as :mod:`workbench.baselines.rule` and the kernel's
    battery-bound solver read it). ``top_power_kw`` is the OOL's power at the action's top torque
    (:func:`action_max_torque_nm`), so ``a = 1`` requests the same 115 Nm as on the other maps.

    Why (measured on the 1NZ-FXE map's OOL, paper and prius-nhw20): the OOL runs near full load, so engine
    power 10-50 kW lies between 90.5 and 115.0 Nm: actions 0.574-1.000 on ``"linear"`` (a width of
    0.43, 21 % of the action range; 1-3 kW per Nm over 10-40 kW, 29 kW per Nm at 50 kW) and 0.674-1.000
    on ``"on-off"`` (0.33). On ``"power"`` the same powers span actions -0.605-0.977 (a width of 1.58,
    79 % of the range, 3.7 times the linear map's; 25.3 kW per unit action everywhere); the engine is
    off below -0.763 (6 kW, 57.3 Nm on the OOL).
    """

    top_power_kw: float
    min_power_kw: float
    threshold_action: float
    ool_power_kw: FloatArray
    ool_torque_nm: FloatArray


def ool_top_power_kw(config: EnvConfig, pt: Powertrain) -> float:
    """The engine power on ``pt``'s OOL at the top of the action range (:func:`action_max_torque_nm`):
    the ``"power"`` map's full scale (50.6 kW on the 1NZ-FXE map), also the power history's scale."""
    return float(np.interp(action_max_torque_nm(config, pt), pt.ool.torque_nm, pt.ool.power_kw))


def trailing_mean(values: FloatArray, lengths: npt.NDArray[np.int64], window: int) -> FloatArray:
    """The mean of ``values`` over each step's last ``window`` steps (itself included), per cycle.

    ``values`` is a pool's concatenation of cycles of ``lengths``; a cycle's first ``window - 1`` steps
    average over the steps they have (step ``t`` over ``t + 1``), and no window reaches into the cycle
    before: a policy sees only the past of its own trip.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1 step, got {window}")
    out = np.empty_like(values, dtype=np.float64)
    start = 0
    for n in lengths.tolist():
        total = np.concatenate([[0.0], np.cumsum(values[start : start + n], dtype=np.float64)])
        t = np.arange(n)
        first = np.maximum(t - window + 1, 0)
        out[start : start + n] = (total[t + 1] - total[first]) / (t + 1 - first)
        start += n
    return out


@functools.lru_cache(maxsize=16)
def power_action_map(config: EnvConfig, powertrain: Powertrain | None = None) -> PowerActionMap:
    """The :class:`PowerActionMap` of ``config`` on ``powertrain`` (default: the config's vehicle).

    Raises ``ValueError`` naming ``engine_on_min_power_kw`` unless it lies in [0, top power).
    """
    pt = powertrain if powertrain is not None else load_powertrain(config.vehicle)
    ool = pt.ool
    top_kw = ool_top_power_kw(config, pt)
    min_kw = config.engine_on_min_power_kw
    if not 0.0 <= min_kw < top_kw:
        raise ValueError(
            f"engine_on_min_power_kw must be in [0, {top_kw:.3f}) kW (the {config.vehicle!r} vehicle's power "
            f"at the top of the action range), got {min_kw}"
        )
    return PowerActionMap(
        top_power_kw=top_kw,
        min_power_kw=min_kw,
        threshold_action=min_kw / (0.5 * top_kw) - 1.0,
        ool_power_kw=np.asarray(ool.power_kw, dtype=np.float64),
        ool_torque_nm=np.asarray(ool.torque_nm, dtype=np.float64),
    )


def action_to_engine_power_kw(action: npt.ArrayLike, pmap: PowerActionMap) -> FloatArray:
    """Action in [-1, 1] (clipped) to the engine power in [0, top] kW of the ``"power"`` map (before
    the off threshold)."""
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    return np.asarray((a + 1.0) * (0.5 * pmap.top_power_kw))


def engine_power_to_action(power_kw: npt.ArrayLike, pmap: PowerActionMap) -> FloatArray:
    """Inverse of :func:`action_to_engine_power_kw` (power clipped to [0, top] kW); exact up to rounding."""
    p = np.clip(np.asarray(power_kw, dtype=np.float64), 0.0, pmap.top_power_kw)
    return np.asarray(p / (0.5 * pmap.top_power_kw) - 1.0)


def ool_torque_at_power_nm(power_kw: npt.ArrayLike, pmap: PowerActionMap) -> FloatArray:
    """The engine torque on the OOL at ``power_kw`` (linear in the OOL's power table)."""
    return np.asarray(
        np.interp(np.asarray(power_kw, dtype=np.float64), pmap.ool_power_kw, pmap.ool_torque_nm)
    )


def ool_power_at_torque_kw(torque_nm: npt.ArrayLike, pmap: PowerActionMap) -> FloatArray:
    """The engine power on the OOL at ``torque_nm``: the inverse of :func:`ool_torque_at_power_nm`
    (the same piecewise-linear table read the other way)."""
    return np.asarray(
        np.interp(np.asarray(torque_nm, dtype=np.float64), pmap.ool_torque_nm, pmap.ool_power_kw)
    )


def action_to_engine_torque_nm(
    action: npt.ArrayLike, config: EnvConfig | None = None, powertrain: Powertrain | None = None
) -> FloatArray:
    """Normalised action in [-1, 1] (clipped) to the engine torque request in [0, T_max] Nm, eq. (8).

    ``T_max`` = :func:`action_max_torque_nm`. ``config.action_map`` (default ``"linear"``, the paper):
    ``(a + 1) / 2 * T_max``; ``"on-off"``: 0 for ``a <= 0``, else ``T_on + a (T_max - T_on)`` with
    ``T_on = config.engine_on_min_torque_nm``; ``"power"``: 0 below the threshold, else the OOL torque
    at the action's power (:class:`PowerActionMap` of ``powertrain``, default the config's vehicle).
    """
    a = np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0)
    if config is None or config.action_map == "linear":
        return np.asarray((a + 1.0) * (0.5 * action_max_torque_nm(config, powertrain)))
    if config.action_map == "power":
        pmap = power_action_map(config, powertrain)
        torque = ool_torque_at_power_nm(action_to_engine_power_kw(a, pmap), pmap)
        return np.asarray(np.where(a < pmap.threshold_action, 0.0, torque))
    top = action_max_torque_nm(config, powertrain)
    low = config.engine_on_min_torque_nm
    return np.asarray(np.where(a <= 0.0, 0.0, low + a * (top - low)))


def engine_torque_to_action(
    torque_nm: npt.ArrayLike, config: EnvConfig | None = None, powertrain: Powertrain | None = None
) -> FloatArray:
    """Inverse of :func:`action_to_engine_torque_nm` (torque clipped to [0, T_max] Nm).

    Under ``"on-off"`` torque 0 gives -1 (engine off) and a torque in (0, T_on) has no action of its
    own: it gives the smallest running request, T_on (the action just above 0). Under ``"power"`` the
    same holds with the threshold: 0 gives -1, a torque below the OOL's torque at
    ``engine_on_min_power_kw`` gives ``threshold_action``, a torque above it the action of its OOL power
    (never below the threshold, so the map reads it as running).
    """
    top = action_max_torque_nm(config, powertrain)
    t = np.clip(np.asarray(torque_nm, dtype=np.float64), 0.0, top)
    if config is None or config.action_map == "linear":
        return np.asarray(t / (0.5 * top) - 1.0)
    if config.action_map == "power":
        pmap = power_action_map(config, powertrain)
        running = np.maximum(
            engine_power_to_action(ool_power_at_torque_kw(t, pmap), pmap), pmap.threshold_action
        )
        return np.asarray(np.where(t <= 0.0, -1.0, running))
    low = config.engine_on_min_torque_nm
    running = np.maximum((t - low) / (top - low), np.nextafter(0.0, 1.0))
    return np.asarray(np.where(t <= 0.0, -1.0, running))


def engine_torque_from_action(
    action: float, config: EnvConfig, max_torque_nm: float, powertrain: Powertrain | None = None
) -> float:
    """:func:`action_to_engine_torque_nm` of one float, without numpy's per-call overhead (same result);
    ``max_torque_nm`` is :func:`action_max_torque_nm` of ``config`` (looked up once by the caller).
    ``"power"`` goes through the array function (one ``np.interp``), so it is the batched env's value."""
    a = min(max(action, -1.0), 1.0)
    if config.action_map == "linear":
        return (a + 1.0) * (0.5 * max_torque_nm)
    if config.action_map == "power":
        return float(action_to_engine_torque_nm(a, config, powertrain))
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
        va = normalise_observation(self.speed_m_per_s, self.accel_m_per_s2, zeros)
        if config.power_history_s > 0:  # the fourth column, cycle-only as well (EnvConfig.power_history_s)
            history = power_history_column(demand.wheel_power_kw, lengths, config, pt)
            va = np.concatenate([va, history[:, None].astype(np.float32)], axis=1)
        self.observation_va = va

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


@dataclasses.dataclass(frozen=True)
class SocObservation:
    """How SOC becomes the observation's third column: ``clip(SOC * scale + offset, low, high)``.

    ``"unit"`` (the paper's bounds, eq. (8)): scale 2, offset -1, clipped to [-1, 1] (SOC over [0, 1]).
    ``"band"``: ``[soc_observation_low, soc_observation_high]`` onto [-1, 1], clipped only at the
    vehicle's SOC bounds (eq. (9)): ``low``/``high`` are those bounds' images, the observation box.
    """

    scale: float
    offset: float
    low: float
    high: float


UNIT_SOC_OBSERVATION = SocObservation(float(_OBS_SCALE[2]), float(_OBS_OFFSET[2]), -1.0, 1.0)


def soc_observation(config: EnvConfig, pt: Powertrain) -> SocObservation:
    """The :class:`SocObservation` of ``config.soc_observation`` for ``pt``'s SOC bounds."""
    if config.soc_observation == "unit":
        return UNIT_SOC_OBSERVATION
    lo, hi = config.soc_observation_low, config.soc_observation_high
    scale = 2.0 / (hi - lo)
    offset = -(hi + lo) / (hi - lo)
    b = pt.params.battery
    return SocObservation(scale, offset, b.soc_min * scale + offset, b.soc_max * scale + offset)


def power_history_column(
    wheel_power_kw: FloatArray, lengths: npt.NDArray[np.int64], config: EnvConfig, pt: Powertrain
) -> FloatArray:
    """The observation's power-history column: :func:`trailing_mean` of P_req (eq. (1)) over
    ``config.power_history_s`` steps as ``2 P / P_top - 1`` (:func:`ool_top_power_kw`), clipped to
    [-1, 1]; a mean of 0 kW (standing, or braking as much as driving) reads -1."""
    mean_kw = trailing_mean(wheel_power_kw, lengths, config.power_history_s)
    return np.clip(mean_kw * (2.0 / ool_top_power_kw(config, pt)) - 1.0, -1.0, 1.0)


def observation_box(obs: SocObservation, config: EnvConfig) -> gym.spaces.Box[np.float32]:
    """The observation space: (v, a) in [-1, 1] (eq. (8)), SOC in [obs.low, obs.high], and with
    ``config.power_history_s > 0`` the power history in [-1, 1]; float32."""
    history = config.power_history_s > 0
    low = np.array([-1.0, -1.0, obs.low] + [-1.0] * history, dtype=np.float32)
    high = np.array([1.0, 1.0, obs.high] + [1.0] * history, dtype=np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


def observation_soc(soc: float, obs: SocObservation = UNIT_SOC_OBSERVATION) -> float:
    """The normalised SOC column for one SOC (before the float32 cast); ``"unit"`` is the column of
    :func:`normalise_observation`."""
    return min(max(soc * obs.scale + obs.offset, obs.low), obs.high)


def observation_soc_array(soc: FloatArray, obs: SocObservation = UNIT_SOC_OBSERVATION) -> FloatArray:
    """:func:`observation_soc` of an array of SOCs (the same operations elementwise)."""
    return np.minimum(np.maximum(soc * obs.scale + obs.offset, obs.low), obs.high)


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
    if cfg.action_map not in ACTION_MAPS:
        raise ValueError(f"action_map must be one of {', '.join(ACTION_MAPS)}, got {cfg.action_map!r}")
    if cfg.soc_observation not in SOC_OBSERVATIONS:
        raise ValueError(
            f"soc_observation must be one of {', '.join(SOC_OBSERVATIONS)}, got {cfg.soc_observation!r}"
        )
    lo, hi = cfg.soc_observation_low, cfg.soc_observation_high
    if not 0.0 <= lo < hi <= 1.0:
        raise ValueError(
            f"soc_observation_low and soc_observation_high must satisfy 0 <= low < high <= 1, got {lo}, {hi}"
        )
    if cfg.power_history_s < 0:
        raise ValueError(
            f"power_history_s must be >= 0 steps (0: no power history), got {cfg.power_history_s}"
        )
    top = action_max_torque_nm(cfg)
    if not 0.0 <= cfg.engine_on_min_torque_nm < top:
        raise ValueError(
            f"engine_on_min_torque_nm must be in [0, {top}) (the {cfg.vehicle!r} vehicle's action range), "
            f"got {cfg.engine_on_min_torque_nm}"
        )


def check_soc(pt: Powertrain, soc: float, name: str) -> None:
    """Reject a SOC outside the vehicle's bounds (``ValueError`` naming ``name`` and the bounds)."""
    b = pt.params.battery
    if not b.soc_min <= soc <= b.soc_max:
        raise ValueError(
            f"{name} = {soc} lies outside the {pt.name!r} vehicle's SOC bounds [{b.soc_min}, {b.soc_max}]"
        )
