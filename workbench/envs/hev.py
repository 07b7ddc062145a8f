"""``HybridEnergyEnv``: the paper's energy-management problem as a Gymnasium env (``workbench/HEV-v0``)."""

from __future__ import annotations

import operator
from collections.abc import Sequence
from pathlib import Path
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import numpy.typing as npt

from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.envs._kernel import (
    ACCEL_MAX_M_PER_S2,
    DEFAULT_CYCLE_ID,
    SPEED_MAX_M_PER_S,
    CyclePool,
    action_max_torque_nm,
    as_cycles,
    check_config,
    check_soc,
    engine_torque_from_action,
    observation_box,
    observation_soc,
    power_action_map,
    soc_observation,
)
from workbench.powertrain import CONSTRAINT_NAMES, Powertrain, StepResult
from workbench.powertrain import kernel as kn

INFO_KEYS = (
    "cycle_id",
    "t_s",
    "speed_m_per_s",
    "accel_m_per_s2",
    "soc",
    "soc_next",
    "engine_torque_requested_nm",
    "engine_torque_nm",
    "engine_on",
    "engine_speed_rpm",
    "engine_power_kw",
    "engine_loss_kw",
    "fuel_power_kw",
    "battery_power_kw",
    "battery_current_a",
    "battery_chemical_power_kw",
    "battery_loss_kw",
    "mg1_torque_nm",
    "mg1_speed_rpm",
    "mg1_power_kw",
    "mg1_loss_kw",
    "mg2_torque_nm",
    "mg2_speed_rpm",
    "mg2_power_kw",
    "mg2_loss_kw",
    "wheel_power_kw",
    "friction_brake_power_kw",
    "unmet_power_kw",
    "fuel_rate_g_per_s",
    "fuel_g",
    "fuel_total_g",
    "distance_m",
    "reward",
    "reward_fuel",
    "reward_soc",
    "binding_constraint",
    "binding_code",
)
"""The per-step ``info`` keys (trajectory columns), in order; see :class:`HybridEnergyEnv`."""

# INFO_KEYS from "soc" to "fuel_rate_g_per_s" are columns of the kernel's step output ("engine_on" is a
# placeholder there, set from the boolean output), in INFO_KEYS order.
_RESULT_KEYS = tuple(k for k in INFO_KEYS if k in StepResult._fields and k != "binding_constraint")
_RESULT_COLUMNS = operator.itemgetter(
    *(kn.STEP_FLOAT_FIELDS.index(k) if k != "engine_on" else kn.O_FUEL for k in _RESULT_KEYS)
)


def step_info(
    cycle_id: str,
    t_s: int,
    speed_m_per_s: float,
    accel_m_per_s2: float,
    row: list[float],
    engine_on: bool,
    code: int,
    fuel_total_g: float,
    distance_m: float,
) -> dict[str, Any]:
    """The ``info`` dict of one step from one row of the kernel's output (``CyclePool.advance_packed``)."""
    info: dict[str, Any] = {"cycle_id": cycle_id, "t_s": t_s, "speed_m_per_s": speed_m_per_s}
    info["accel_m_per_s2"] = accel_m_per_s2
    info.update(zip(_RESULT_KEYS, _RESULT_COLUMNS(row), strict=True))
    info["engine_on"] = engine_on
    info["fuel_g"] = row[kn.O_FUEL]  # x dt = 1 s
    info["fuel_total_g"] = fuel_total_g
    info["distance_m"] = distance_m
    info["reward"] = row[kn.O_REWARD]
    info["reward_fuel"] = row[kn.O_REWARD + 1]
    info["reward_soc"] = row[kn.O_REWARD + 2]
    info["binding_constraint"] = CONSTRAINT_NAMES[code]
    info["binding_code"] = code
    return info


class HybridEnergyEnv(gym.Env[npt.NDArray[np.float32], npt.NDArray[np.float32]]):
    """Energy management of the paper's power-split HEV (Chen et al., section 2), one cycle per episode.

    Backward-facing, 1 s steps: the cycle fixes speed and acceleration; the agent picks the engine
    torque; the powertrain model (:mod:`workbench.powertrain`) gives the engine speed (on its optimal
    operating line), MG1/MG2 torques and speeds, battery power and the next SOC (eq. (5)).

    ## Observation: ``Box(low, high, (3,), float32)``, fixed bounds of eq. (8), clipped

    | index | quantity | unit | physical range | normalisation |
    |---|---|---|---|---|
    | 0 | speed v[k] of the current sample | m/s | [0, 45] | 2 v / 45 - 1 |
    | 1 | acceleration a[k] = v[k+1] - v[k] of the coming step | m/s^2 | [-5, 5] | a / 5 |
    | 2 | battery SOC at the start of the step | - | [0, 1] | 2 SOC - 1 (``soc_observation``) |

    ``soc_observation = "unit"`` (default, the paper's bounds): the box is [-1, 1]^3. ``"band"``: SOC
    column ``(2 SOC - (lo + hi)) / (hi - lo)`` with lo, hi = ``soc_observation_low``/``_high`` (0.55,
    0.75), so the band is [-1, 1]; clipped only at the vehicle's SOC bounds, whose images are the box's
    SOC bounds (paper vehicle: [-6.5, 3.5]).

    ``power_history_s = W > 0`` (not in the paper) adds column 3: the mean wheel power demand P_req
    (eq. (1)) over the cycle's last W steps, the current one included (``2 P / P_top - 1``, P_top =
    50.6 kW, clipped to [-1, 1]; see ``EnvConfig.power_history_s``); the box is then 4-dimensional.

    ## Action: ``Box(-1, 1, (1,), float32)``

    | index | quantity | unit | mapping |
    |---|---|---|---|
    | 0 | requested engine torque | Nm | see below; [-1, 1] -> [0, T_max] |

    T_max is the vehicle's ``engine.action_max_torque_nm`` (115 Nm for the paper and prius-nhw20 vehicles).
    ``action_map = "linear"`` (default, eq. (8)): T = (action + 1) / 2 * T_max. ``"on-off"``: T = 0 for
    action <= 0, else T_on + action (T_max - T_on) with T_on = ``engine_on_min_torque_nm`` (40 Nm).
    ``"power"``: engine power P = (action + 1) / 2 * P_max along the optimal operating line (P_max its
    power at T_max, 50.6 kW), off for P < ``engine_on_min_power_kw`` (6 kW, action < -0.763), else the
    OOL's torque at P (:class:`~workbench.envs._kernel.PowerActionMap`).
    Torque 0 is engine off. The request is projected onto the feasible set (MG1/MG2 limits, battery
    power/current limits, SOC bounds; see :func:`workbench.powertrain.project_engine_torque`); ``info``
    reports the requested and applied torque and the binding constraint.

    ## Reward (eq. (7)), per 1 s step

    | term | value | unit |
    |---|---|---|
    | ``reward_fuel`` | -fuel rate x 1 s | g |
    | ``reward_soc`` | -lambda min(SOC_next - SOC_ref, 0)^2, lambda = ``soc_penalty_weight`` | g-equiv. |
    | ``reward`` | ``reward_fuel + reward_soc`` | g-equiv. |

    The penalty uses the SOC *after* the step (the state the action produced); SOC_ref = 0.65.

    ## Episode

    | | |
    |---|---|
    | start | a cycle of the set (``cycle_order``: ``sequential``, or ``sampled`` with the env's seed); |
    |  | t = 0; SOC = ``initial_soc`` (default SOC_ref) |
    | length | one step per cycle sample (``Cycle.duration_s``); the last step holds the last speed |
    | end | ``terminated = True`` after the cycle's last step; never truncated |
    | final observation | the last sample's v and a with the final SOC |

    ``reset(options=...)`` accepts ``cycle_index`` (int), ``cycle_id`` (str) and ``initial_soc``.

    ## Info (every step)

    The keys of :data:`INFO_KEYS`: ``t_s`` (s), ``speed_m_per_s`` and ``accel_m_per_s2`` (the sample),
    ``soc``/``soc_next``, engine torque requested/applied (Nm), speed (rpm), power and loss (kW), fuel
    power (kW), battery power/chemical power/loss (kW, positive discharging) and current (A), MG1/MG2
    torque (Nm), speed (rpm), electrical power and loss (kW), wheel power demand, friction braking and
    unmet traction (kW), ``fuel_rate_g_per_s``, ``fuel_g`` (this step), ``fuel_total_g`` (episode so
    far), ``distance_m`` (episode so far), the reward terms, and the binding constraint (name and code).

    ## Version history

    - v0: the only version; the options ``action_map = "power"``, ``soc_observation = "band"`` and
      ``power_history_s`` (0 by default) leave the default env unchanged.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (Gymnasium declares it an instance attribute)

    def __init__(
        self,
        cycles: Cycle | Sequence[Cycle] | None = None,
        config: EnvConfig | None = None,
        powertrain: Powertrain | None = None,
        maps_dir: str | Path | None = None,
    ) -> None:
        super().__init__()
        self.config = config if config is not None else EnvConfig()
        check_config(self.config)
        self.powertrain = (
            powertrain if powertrain is not None else load_powertrain(self.config.vehicle, maps_dir)
        )
        self.pool = CyclePool(self.powertrain, as_cycles(cycles), self.config)
        if self.config.action_map == "power":
            power_action_map(self.config, self.powertrain)  # rejects a bad engine_on_min_power_kw now
        self._soc_observation = soc_observation(self.config, self.powertrain)
        self.observation_space = observation_box(self._soc_observation, self.config)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)
        self._cycle = 0
        self._next_sequential = 0
        self._t = 0
        self._soc = self.config.initial_soc
        self._fuel_total_g = 0.0
        self._distance_m = 0.0
        self._done = True
        self._index = np.zeros(1, dtype=np.int64)  # one-element buffers of the kernel call
        self._soc_buf = np.zeros(1)
        self._torque_buf = np.zeros(1)
        self._action_max_torque_nm = action_max_torque_nm(self.config, self.powertrain)

    @property
    def cycle(self) -> Cycle:
        """The cycle of the current episode."""
        return self.pool.cycles[self._cycle]

    @property
    def t_s(self) -> int:
        """Steps taken in the current episode."""
        return self._t

    @property
    def soc(self) -> float:
        return self._soc

    def _observation(self) -> npt.NDArray[np.float32]:
        g = int(self.pool.offsets[self._cycle]) + min(self._t, int(self.pool.lengths[self._cycle]) - 1)
        obs: npt.NDArray[np.float32] = self.pool.observation_va[g].copy()
        obs[2] = observation_soc(self._soc, self._soc_observation)  # clip, then float32
        return obs

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[npt.NDArray[np.float32], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        n = len(self.pool.cycles)
        if "cycle_index" in options:
            index = int(options.pop("cycle_index"))
            if not 0 <= index < n:
                raise ValueError(f"cycle_index {index} out of range: the env has {n} cycle(s)")
        elif "cycle_id" in options:
            cid = options.pop("cycle_id")
            ids = [c.cycle_id for c in self.pool.cycles]
            if cid not in ids:
                raise ValueError(f"cycle_id {cid!r} is not in the env's cycles: {', '.join(ids)}")
            index = ids.index(cid)
        elif self.config.cycle_order == "sequential":
            index = self._next_sequential % n
            self._next_sequential += 1
        else:
            index = int(self.np_random.integers(n))
        soc = float(options.pop("initial_soc", self.config.initial_soc))
        if options:
            raise ValueError(
                f"unknown reset option(s) {sorted(options)}; valid: cycle_index, cycle_id, initial_soc"
            )
        check_soc(self.powertrain, soc, "initial_soc")
        self._cycle = index
        self._t = 0
        self._soc = soc
        self._fuel_total_g = 0.0
        self._distance_m = 0.0
        self._done = False
        return self._observation(), {"cycle_id": self.cycle.cycle_id, "soc": soc}

    def step(
        self, action: npt.ArrayLike
    ) -> tuple[npt.NDArray[np.float32], SupportsFloat, bool, bool, dict[str, Any]]:
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        a = float(np.asarray(action, dtype=np.float64).reshape(-1)[0])
        torque_nm = engine_torque_from_action(a, self.config, self._action_max_torque_nm, self.powertrain)
        return self.step_torque(torque_nm)

    def step_torque(
        self, engine_torque_nm: float
    ) -> tuple[npt.NDArray[np.float32], float, bool, bool, dict[str, Any]]:
        """Like :meth:`step` with the engine torque request in Nm instead of the normalised action."""
        if self._done:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        g = int(self.pool.offsets[self._cycle]) + self._t
        self._index[0] = g
        self._soc_buf[0] = self._soc
        self._torque_buf[0] = engine_torque_nm
        out, on, code = self.pool.advance_packed(self._index, self._soc_buf, self._torque_buf)
        row: list[float] = out[0].tolist()
        v = float(self.pool.speed_m_per_s[g])
        a = float(self.pool.accel_m_per_s2[g])
        self._fuel_total_g += row[kn.O_FUEL]
        self._distance_m += float(self.pool.demand.speed_m_per_s[g])
        info = step_info(
            self.cycle.cycle_id,
            self._t,
            v,
            a,
            row,
            bool(on[0]),
            int(code[0]),
            self._fuel_total_g,
            self._distance_m,
        )
        self._soc = row[kn.O_SOC_NEXT]
        self._t += 1
        terminated = self._t >= self.cycle.duration_s
        self._done = terminated
        return self._observation(), row[kn.O_REWARD], terminated, False, info


__all__ = [
    "ACCEL_MAX_M_PER_S2",
    "DEFAULT_CYCLE_ID",
    "INFO_KEYS",
    "SPEED_MAX_M_PER_S",
    "HybridEnergyEnv",
    "action_max_torque_nm",
    "step_info",
]
