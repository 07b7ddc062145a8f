"""The action set every baseline chooses from, and the env replay that turns a controller into numbers.

One model: every number here comes from :mod:`workbench.powertrain` (``cycle_demand``,
``feasible_engine_torque``, ``step``); nothing is re-derived.

Action set. A controller picks a requested engine torque from a uniform grid ``0, dT, 2 dT, ...,
T_max`` (``T_max`` = the powertrain's engine maximum, always included); the env projects it onto the
feasible set (:func:`workbench.powertrain.project_engine_torque`). The baselines choose among the
*applied* outcomes, so the feasible-interval ends ``lo``/``hi`` (the projections of the grid torques
outside it) and engine-off are always candidates, and an infeasible torque never is.

Nominal states. With V_oc and r0 constant (eq. (5)), the battery power of a step depends on the engine
torque but not on the SOC; the SOC enters only through the battery power bounds (eq. (9)), which equal
their nominal values (power and current limits) except within about one step's charge of the SOC
bounds. For a nominal SOC the outcome of every grid torque, fuel and ``delta_soc = soc_next - soc``, is
therefore one table per cycle (:class:`ActionTable`); other SOCs are evaluated exactly with the model
(:meth:`ActionTable.evaluate`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
import polars as pl

from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.powertrain import (
    Demand,
    Feasible,
    Powertrain,
    battery_power_bounds,
    cycle_demand,
    feasible_cache,
    feasible_engine_torque,
    step,
)
from workbench.powertrain.model import nominal_battery_power_bounds

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

Controller = Callable[[int, float], float]
"""``controller(t_s, soc) -> requested engine torque in Nm`` for step ``t_s`` starting at ``soc``."""


def torque_grid_nm(pt: Powertrain, torque_step_nm: float) -> FloatArray:
    """Requested torques ``0, dT, ..., T_max`` with the engine maximum ``T_max`` always included."""
    if not torque_step_nm > 0.0:
        raise ValueError(f"torque_step_nm must be > 0, got {torque_step_nm}")
    t_max = pt.engine_max_torque_nm
    n = int(np.floor(t_max / torque_step_nm + 1e-9))
    grid = np.arange(n + 1, dtype=np.float64) * torque_step_nm
    if t_max - grid[-1] > 1e-9:
        grid = np.append(grid, t_max)
    return grid


def _column(f: Feasible) -> Feasible:
    """Feasible fields of shape (n,) as (n, 1), to broadcast over a torque axis."""
    return Feasible._make(np.asarray(x)[..., None] for x in f)


@dataclasses.dataclass(frozen=True, eq=False)
class ActionTable:
    """Outcome of every grid torque at every step of one cycle, for a nominal SOC.

    Arrays are ``(n_steps, n_torque)``: ``applied_nm`` (after projection), ``fuel_g`` (fuel of the 1 s
    step), ``delta_soc`` (``soc_next - soc``). ``soc_nominal_lo``/``soc_nominal_hi``: the SOC range in
    which the table holds (battery bounds at their nominal values).
    """

    pt: Powertrain
    cycle: Cycle
    demand: Demand
    nominal: Feasible
    caches: tuple[Feasible, Feasible, Feasible]  # nominal, SOC at soc_max, SOC at soc_min
    requested_nm: FloatArray
    applied_nm: FloatArray
    engine_on: BoolArray
    fuel_g: FloatArray
    delta_soc: FloatArray
    soc_nominal_lo: float
    soc_nominal_hi: float

    @property
    def n_steps(self) -> int:
        return int(self.applied_nm.shape[0])

    def is_nominal(self, soc: npt.ArrayLike) -> BoolArray:
        """Whether the battery bounds at ``soc`` are the nominal ones (the table then holds exactly)."""
        p_lo, p_hi, _, _ = battery_power_bounds(self.pt, soc)
        p_lo_nom, p_hi_nom = nominal_battery_power_bounds(self.pt)
        return np.asarray((p_lo == p_lo_nom) & (p_hi == p_hi_nom))

    def evaluate(self, k: int, soc: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(requests Nm, fuel g, soc_next) of every candidate action at step ``k`` from ``soc``.

        Nominal ``soc``: the table row (requests = the applied torques, which the projection leaves
        unchanged). Otherwise the model is evaluated exactly for the grid torques, the table row's
        applied torques and the state's own feasible-interval ends.
        """
        if self.soc_nominal_lo <= soc <= self.soc_nominal_hi:  # the nominal SOCs form this interval
            return self.applied_nm[k], self.fuel_g[k], soc + self.delta_soc[k]
        d = self.demand.take(k)
        f = feasible_engine_torque(self.pt, d, soc, nominal=[c.take(k) for c in self.caches])
        ends = np.array(
            [
                np.nan_to_num(float(f.engine_on_lo_nm), nan=0.0),
                np.nan_to_num(float(f.engine_on_hi_nm), nan=self.pt.engine_max_torque_nm),
            ]
        )
        requests = np.unique(np.concatenate([self.requested_nm, self.applied_nm[k], ends]))
        r = step(self.pt, d, soc, requests, feasible=f)
        return r.engine_torque_nm, r.fuel_rate_g_per_s * 1.0, r.soc_next


def build_action_table(pt: Powertrain, cycle: Cycle, torque_step_nm: float = 1.0) -> ActionTable:
    """The :class:`ActionTable` of ``cycle`` (one vectorised model call over steps x torques).

    Raises ``RuntimeError`` if the outcome is not SOC-independent between two nominal SOCs (the
    property the DP's fast path needs; it holds for the paper and prius-nhw20 vehicles of eq. (5)).
    """
    requests = torque_grid_nm(pt, torque_step_nm)
    demand = cycle_demand(pt, cycle.speed_m_per_s, cycle.accel_m_per_s2)
    caches = feasible_cache(pt, demand)
    nominal = caches[0]
    lo, hi = nominal_soc_range(pt)
    soc_a = 0.5 * (lo + hi)
    d2 = demand.reshape(-1, 1)
    f2 = _column(nominal)
    r = step(pt, d2, soc_a, requests[None, :], feasible=f2)
    delta = r.soc_next - soc_a
    return ActionTable(
        pt=pt,
        cycle=cycle,
        demand=demand,
        nominal=nominal,
        caches=caches,
        requested_nm=requests,
        applied_nm=np.ascontiguousarray(r.engine_torque_nm),
        engine_on=np.ascontiguousarray(r.engine_on),
        fuel_g=np.ascontiguousarray(r.fuel_rate_g_per_s * 1.0),  # x dt = 1 s
        delta_soc=np.ascontiguousarray(delta),
        soc_nominal_lo=lo,
        soc_nominal_hi=hi,
    )


def soc_independent(table: ActionTable, soc: float, tol: float = 1e-12) -> bool:
    """Check the fast-path property: the table's ``delta_soc`` and fuel also hold at nominal ``soc``."""
    f2 = _column(table.nominal)
    r = step(table.pt, table.demand.reshape(-1, 1), soc, table.requested_nm[None, :], feasible=f2)
    ok_delta = np.max(np.abs((r.soc_next - soc) - table.delta_soc)) <= tol
    ok_fuel = np.array_equal(r.fuel_rate_g_per_s, table.fuel_g)
    return bool(ok_delta and ok_fuel)


def nominal_soc_range(pt: Powertrain, resolution: float = 1e-5) -> tuple[float, float]:
    """[lo, hi]: the SOCs whose battery bounds are the nominal ones (found on a fine scan)."""
    b = pt.params.battery
    socs = np.linspace(b.soc_min, b.soc_max, round((b.soc_max - b.soc_min) / resolution) + 1)
    p_lo, p_hi, _, _ = battery_power_bounds(pt, socs)
    p_lo_nom, p_hi_nom = nominal_battery_power_bounds(pt)
    ok = (p_lo == p_lo_nom) & (p_hi == p_hi_nom)
    if not np.any(ok):
        raise ValueError(
            f"vehicle {pt.name!r}: no SOC in [{b.soc_min}, {b.soc_max}] has nominal battery bounds; the SOC"
            " window is narrower than one step's charge"
        )
    idx = np.flatnonzero(ok)
    return float(socs[idx[0]]), float(socs[idx[-1]])


def run_controller(
    cycle: Cycle,
    controller: Controller,
    config: EnvConfig,
    pt: Powertrain,
) -> pl.DataFrame:
    """Replay ``controller`` closed-loop through :class:`~workbench.envs.HybridEnergyEnv` on ``cycle``.

    The controller sees the env's own SOC at every step, and every request goes through the env's
    projection, so the returned trajectory (the env's ``info`` columns) is the env's, not the
    controller's own arithmetic.
    """
    from workbench.envs import HybridEnergyEnv, rollout

    env = HybridEnergyEnv(cycle, config=config, powertrain=pt)

    def policy(_obs: npt.NDArray[np.float32], t_s: int) -> float:
        return controller(t_s, env.soc)

    return rollout(env, policy, action_in_nm=True)


class EpisodeSummary(NamedTuple):
    """Episode totals of one controller from the batched env: eq. (7) reward, fuel, final SOC."""

    total_reward: float
    fuel_g: float
    final_soc: float


def evaluate_controllers(
    cycle: Cycle,
    controllers: Sequence[Controller],
    config: EnvConfig,
    pt: Powertrain,
) -> list[EpisodeSummary]:
    """Episode totals of several controllers on ``cycle``, stepped together in one batched env.

    :class:`~workbench.envs.BatchedHybridEnv` is the same model as the single env (bit-identical), so
    this is :func:`run_controller` without the per-second trajectory, for many controllers at once.
    """
    from workbench.envs import BatchedHybridEnv

    env = BatchedHybridEnv([cycle] * len(controllers), config=config, powertrain=pt)
    env.reset()
    out: list[EpisodeSummary] = []
    for k in range(cycle.duration_s):
        soc = env.soc
        requests = np.array([ctrl(k, float(soc[i])) for i, ctrl in enumerate(controllers)])
        _, _, dones, infos = env.step_torque(requests)
        if bool(np.all(dones)):
            out = [
                EpisodeSummary(
                    float(i["episode"]["r"]), float(i["episode_fuel_g"]), float(i["episode_final_soc"])
                )
                for i in infos
            ]
    return out
