"""Dynamic programming: the global optimum of one known cycle, the yardstick of every other EMS.

Backward DP (Bellman) over a uniform SOC grid x the requested-engine-torque grid of
:mod:`workbench.baselines._actions`, with linear interpolation of the cost-to-go between SOC nodes.
Infeasible torques never enter: each grid torque is replaced by its projection onto the model's
feasible set (engine-off, the interval ``[lo, hi]``), exactly what the env applies.

Objectives
    ``reward``: the paper's cost, eq. (7): per step ``fuel_g + lambda min(soc_next - soc_ref, 0)^2``,
    no terminal cost, so ``-cost`` is directly comparable with a PPO episode's total reward.
    ``fuel``: fuel only, charge-sustaining: the terminal cost is 0 for ``soc_N >= soc_0`` and infinite
    below (with surplus charge never free, the optimum ends within about a grid step of ``soc_0``).
    ``min_final_soc`` replaces ``soc_0`` in that bound (``soc_N >= min_final_soc``, for either
    objective): the minimum fuel at a given final SOC, :mod:`workbench.baselines.yardstick`.

Fast path. With V_oc and r0 constant (eq. (5)), ``delta_soc`` of a torque does not depend on the SOC at
nominal states (see :mod:`workbench.baselines._actions`), so on the uniform grid ``soc_i + delta_soc``
is the grid shifted by a constant per torque: one integer offset and one weight per torque, the same
for every node. The cost-to-go update is then a gather of shifted rows (no per-node interpolation
search) in float32. The penalty of eq. (7) is added at the nodes and interpolated with it; the
interpolation error of the quadratic, ``-lambda h^2 w (1 - w)`` per interval below ``soc_ref``, is
subtracted exactly (``soc_ref`` is a grid node on the default grids). SOC nodes whose battery bounds are
not nominal (within a step's charge of the SOC limits) are evaluated exactly with the model, reusing
the table where the braking split is unchanged. If the property fails for a vehicle
(:func:`~workbench.baselines._actions.soc_independent`), a general path evaluates the model at every
node and step (correct, about 25x slower).

The optimal trajectory is obtained by replaying the DP policy (argmin of stage cost + interpolated
cost-to-go at the env's own SOC) closed-loop through the env: :func:`run_dp`. Both the DP's own cost and
the replayed one are reported; they agree within :data:`REPLAY_TOLERANCE_PCT`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import numpy.typing as npt
import polars as pl
from numpy.lib.stride_tricks import sliding_window_view

from workbench.baselines._actions import (
    ActionTable,
    Controller,
    _column,
    build_action_table,
    run_controller,
    soc_independent,
)
from workbench.baselines._memo import ByteLru, freeze
from workbench.config import EnvConfig, WorkbenchConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain, vehicle_hash
from workbench.metrics import EmsMetrics, summarize
from workbench.powertrain import Powertrain, feasible_engine_torque, soc_penalty, step

FloatArray = npt.NDArray[np.float64]
Objective = Literal["reward", "fuel"]
OBJECTIVES: tuple[Objective, ...] = ("reward", "fuel")

BIG = 1e30  # cost of an infeasible state (finite, so that 0 * BIG = 0 in the interpolation)
INFEASIBLE_COST = 1e20  # costs above this are infeasible
# Default grid, measured on the 22 pool cycles: the DP's own cost lies 0.00-0.23 % above the env replay
# of its policy (the interpolated cost-to-go overestimates), and halving the SOC step changes it by at
# most 0.17 %. The tolerances below state these with margin.
REPLAY_TOLERANCE_PCT = 0.5  # DP's own cost vs the env replay of its policy
GRID_TOLERANCE_PCT = 0.5  # how far a policy through the env may beat the DP (the grid's error)
CHARGE_VALUE_SPAN_NODES = 5  # half-width of the difference in DpSolution.initial_charge_value_g_per_soc
# The per-cycle tables a solve builds whatever its terminal bound (workbench.baselines._memo).
_TABLES: ByteLru[ActionTable] = ByteLru()
SpecialTables = tuple[FloatArray, npt.NDArray[np.intp], FloatArray]
_SPECIAL: ByteLru[tuple[SpecialTables, ActionTable]] = ByteLru()


@dataclasses.dataclass(frozen=True)
class DpGrid:
    """The DP grid: SOC step (fraction) and requested-torque step (Nm).

    The SOC nodes are ``soc_min + i * soc_step`` over the vehicle's SOC bounds; choose a step that
    divides ``soc_max - soc_min`` and puts ``soc_ref`` and the initial SOC on nodes (0.001 does, for
    the paper and prius-nhw20 vehicles and the defaults 0.65).
    """

    soc_step: float = 0.001
    torque_step_nm: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.soc_step <= 0.1:
            raise ValueError(f"soc_step must be in (0, 0.1], got {self.soc_step}")
        if not self.torque_step_nm > 0.0:
            raise ValueError(f"torque_step_nm must be > 0, got {self.torque_step_nm}")


@dataclasses.dataclass(frozen=True, eq=False)
class DpSolution:
    """The cost-to-go of one cycle and what is needed to act on it.

    ``cost_to_go[k, i]``: optimal cost from node ``i`` at the start of step ``k`` (``k = n_steps`` is
    the terminal cost); ``cost``: the DP's own optimal cost from the initial SOC.
    """

    table: ActionTable
    grid: DpGrid
    objective: Objective
    env: EnvConfig
    soc_nodes: FloatArray
    cost_to_go: npt.NDArray[np.float32]
    cost: float
    fast_path: bool
    solve_s: float

    def stage_and_future(self, k: int, soc: float) -> tuple[FloatArray, FloatArray]:
        """(requests Nm, stage cost + interpolated cost-to-go) of every candidate at step ``k``."""
        requests, fuel_g, soc_next = self.table.evaluate(k, soc)
        nodes = self.soc_nodes
        soc_next = np.where(np.abs(soc_next - nodes[-1]) < 1e-12, nodes[-1], soc_next)
        soc_next = np.where(np.abs(soc_next - nodes[0]) < 1e-12, nodes[0], soc_next)
        future = np.interp(soc_next, nodes, self.cost_to_go[k + 1].astype(np.float64), left=BIG, right=BIG)
        return requests, fuel_g + stage_penalty(self.objective, self.env, soc_next) + future

    def controller(self) -> Controller:
        """The DP policy: at (step, SOC) the torque minimising stage cost + interpolated cost-to-go."""

        def act(k: int, soc: float) -> float:
            requests, q = self.stage_and_future(k, soc)
            return float(requests[int(np.argmin(q))])

        return act

    def initial_charge_value_g_per_soc(self, span_nodes: int = CHARGE_VALUE_SPAN_NODES) -> float:
        """``-dV_0/dsoc`` at the initial SOC: the cost one more unit of initial charge saves (g per SOC).

        A central difference of the interpolated cost-to-go over ``span_nodes`` grid steps either side
        (one-sided where a side leaves the grid or is infeasible); the slope of the piecewise linear
        ``V_0`` is the same over 1, 5 or 10 steps within 0.1 g per unit SOC on UDDS and HWFET, and the
        span keeps float32 rounding of ``V_0`` (about 1e-4 g) out of it. NaN unless two of the three
        points (``soc_0`` and either side) are feasible.
        """
        nodes = self.soc_nodes
        v0 = self.cost_to_go[0].astype(np.float64)
        d = span_nodes * self.grid.soc_step
        s0 = self.env.initial_soc
        lo, hi = max(s0 - d, float(nodes[0])), min(s0 + d, float(nodes[-1]))
        socs = [lo, s0, hi]
        values = [float(v) for v in np.interp(socs, nodes, v0)]
        feasible = [(s, v) for s, v in zip(socs, values, strict=True) if v < INFEASIBLE_COST]
        if len(feasible) < 2 or feasible[-1][0] == feasible[0][0]:
            return math.nan
        (s_a, v_a), (s_b, v_b) = feasible[0], feasible[-1]
        return -(v_b - v_a) / (s_b - s_a)


@dataclasses.dataclass(frozen=True, eq=False)
class DpResult:
    """DP solution, the env replay of its policy, and the replay's metrics.

    ``dp_cost`` is the DP's own arithmetic; ``replayed_cost`` is the same objective from the env's
    trajectory (``-total_reward`` for ``reward``, ``fuel_g`` for ``fuel``).
    """

    solution: DpSolution
    trajectory: pl.DataFrame
    metrics: EmsMetrics
    dp_cost: float
    replayed_cost: float


def stage_penalty(objective: str, env: EnvConfig, soc_next: npt.ArrayLike) -> FloatArray:
    """Eq. (7)'s SOC term ``lambda min(soc_next - soc_ref, 0)^2`` (zero for the fuel objective)."""
    if objective == "fuel":
        return np.zeros_like(np.asarray(soc_next, dtype=np.float64))
    return soc_penalty(soc_next, env.soc_ref, env.soc_penalty_weight)


def soc_nodes(pt: Powertrain, soc_step: float) -> FloatArray:
    """``soc_min + i * soc_step`` for all nodes within the vehicle's SOC bounds."""
    b = pt.params.battery
    n = math.floor((b.soc_max - b.soc_min) / soc_step + 1e-9) + 1
    return b.soc_min + np.arange(n, dtype=np.float64) * soc_step


def _on_node(nodes: FloatArray, soc: float, step: float) -> int | None:
    pos = (soc - nodes[0]) / step
    i = round(pos)
    return i if abs(pos - i) < 1e-6 and 0 <= i < nodes.size else None


def _check_objective(objective: str) -> Objective:
    if objective not in OBJECTIVES:
        raise ValueError(f"unknown DP objective {objective!r}; choose one of {', '.join(OBJECTIVES)}")
    return objective


def solve(
    cycle: Cycle,
    env: EnvConfig | None = None,
    grid: DpGrid | None = None,
    objective: Objective = "reward",
    pt: Powertrain | None = None,
    force_general: bool = False,
    min_final_soc: float | None = None,
) -> DpSolution:
    """Backward DP over ``cycle`` (see the module docstring); ``force_general`` skips the fast path.

    ``min_final_soc``: the terminal bound ``soc_N >= min_final_soc`` (default: ``soc_0`` for ``fuel``,
    none for ``reward``); nodes below it are infeasible, so a bound between nodes acts as the next node up.
    """
    env = env or EnvConfig()
    grid = grid or DpGrid()
    objective = _check_objective(objective)
    pt = pt or load_powertrain(env.vehicle)
    t0 = time.perf_counter()
    table = action_table(pt, cycle, grid.torque_step_nm)
    nodes = soc_nodes(pt, grid.soc_step)
    b = pt.params.battery
    if not b.soc_min <= env.initial_soc <= b.soc_max:
        raise ValueError(
            f"initial_soc {env.initial_soc} is outside the vehicle's bounds [{b.soc_min}, {b.soc_max}]"
        )
    terminal = np.zeros(nodes.size, dtype=np.float32)
    if min_final_soc is None and objective == "fuel":  # charge-sustaining: soc_N >= soc_0
        min_final_soc = env.initial_soc
    if min_final_soc is not None:
        if not b.soc_min <= min_final_soc <= b.soc_max:
            raise ValueError(
                f"min_final_soc {min_final_soc} is outside the vehicle's bounds [{b.soc_min}, {b.soc_max}]"
            )
        terminal[nodes < min_final_soc - 1e-9] = BIG
    probe = table.soc_nominal_lo + 0.25 * (table.soc_nominal_hi - table.soc_nominal_lo)
    fast = not force_general and soc_independent(table, probe)
    if fast:
        v = _backward_fast(table, nodes, grid.soc_step, objective, env, terminal)
    else:
        v = _backward_general(table, nodes, grid.soc_step, objective, env, terminal)
    cost = float(np.interp(env.initial_soc, nodes, v[0].astype(np.float64)))
    return DpSolution(
        table=table,
        grid=grid,
        objective=objective,
        env=env,
        soc_nodes=nodes,
        cost_to_go=v,
        cost=cost,
        fast_path=fast,
        solve_s=time.perf_counter() - t0,
    )


def action_table(pt: Powertrain, cycle: Cycle, torque_step_nm: float) -> ActionTable:
    """:func:`~workbench.baselines._actions.build_action_table`, memoised per (vehicle object, cycle
    content, torque step) and read-only."""
    key = (id(pt), cycle.cycle_id, cycle.content_hash(), torque_step_nm)
    table = _TABLES.get(key, lambda: freeze(build_action_table(pt, cycle, torque_step_nm), (pt, cycle)))
    assert table.pt is pt  # the entry holds its vehicle, so no other object can have its id
    return table


def _candidates(table: ActionTable) -> npt.NDArray[np.bool_]:
    """Mask of the distinct outcomes per step (equal outcomes are adjacent: the projection is monotone)."""
    keep = np.ones(table.fuel_g.shape, dtype=np.bool_)
    keep[:, 1:] = (table.fuel_g[:, 1:] != table.fuel_g[:, :-1]) | (
        table.delta_soc[:, 1:] != table.delta_soc[:, :-1]
    )
    return keep


def _interp_index(
    soc_next: FloatArray, nodes: FloatArray, h: float
) -> tuple[npt.NDArray[np.intp], FloatArray, npt.NDArray[np.bool_]]:
    """Lower node index, weight and in-grid flag of ``soc_next`` on the uniform grid."""
    pos = (soc_next - nodes[0]) / h
    n = nodes.size
    pos = np.where(np.abs(pos - (n - 1)) < 1e-7, n - 1, np.where(np.abs(pos) < 1e-7, 0.0, pos))
    inside = (pos >= 0.0) & (pos <= n - 1)
    m = np.clip(np.floor(pos), 0, n - 2).astype(np.intp)
    return m, np.clip(pos - m, 0.0, 1.0), inside


def _special_tables(
    table: ActionTable,
    nodes: FloatArray,
    special: npt.NDArray[np.intp],
    h: float,
    objective: Objective,
    env: EnvConfig,
) -> SpecialTables:
    """Exact (stage cost, lower index, weight) of every candidate at the non-nominal nodes, all steps.

    Shapes ``(n_steps, n_special, n_torque + 2)``: the table's outcomes where the node's feasible set
    admits them and the braking split equals the nominal one (then the outcome of an applied torque is
    the same), the node's own interval ends, and a full model evaluation where the split differs.
    Infeasible entries cost :data:`BIG`.
    """
    pt, nominal = table.pt, table.nominal
    socs = nodes[special]
    n_steps, n_torque = table.applied_nm.shape
    d2 = table.demand.reshape(-1, 1)
    f = feasible_engine_torque(pt, d2, socs[None, :], nominal=_column(nominal))
    same = f.friction_ring_torque_nm == np.asarray(nominal.friction_ring_torque_nm)[:, None]
    app = table.applied_nm[:, None, :]
    on = table.engine_on[:, None, :]
    lo = f.engine_on_lo_nm[..., None]
    hi = f.engine_on_hi_nm[..., None]
    on_ok = f.engine_on_ok[..., None]
    off_ok = f.engine_off_ok[..., None]
    valid_on = on & on_ok & (app >= lo) & (app <= hi) & ((app > 0.0) | ~off_ok)
    valid = same[..., None] & (valid_on | (~on & off_ok))
    fuel = np.where(valid, table.fuel_g[:, None, :], np.nan)
    soc_next = socs[None, :, None] + table.delta_soc[:, None, :]
    # The node's own interval ends (also covers "nothing feasible": both requests give the relaxed torque).
    ends = np.stack(
        [
            np.nan_to_num(f.engine_on_lo_nm, nan=0.0),
            np.nan_to_num(f.engine_on_hi_nm, nan=pt.engine_max_torque_nm),
        ],
        axis=-1,
    )
    f3 = _column(f)
    r_end = step(pt, table.demand.reshape(-1, 1, 1), socs[None, :, None], ends, feasible=f3)
    # Full evaluation where the braking split differs from the nominal one.
    ks, js = np.nonzero(~same)
    if ks.size:
        sub_d = table.demand.take(ks).reshape(-1, 1)
        sub_f = feasible_engine_torque(pt, sub_d, socs[js][:, None])
        r_full = step(pt, sub_d, socs[js][:, None], table.requested_nm[None, :], feasible=sub_f)
        fuel[ks, js, :] = r_full.fuel_rate_g_per_s
        soc_next[ks, js, :] = r_full.soc_next
    fuel = np.concatenate([fuel, r_end.fuel_rate_g_per_s], axis=-1)
    soc_next = np.concatenate([soc_next, r_end.soc_next], axis=-1)
    m, w, inside = _interp_index(soc_next, nodes, h)
    cost = fuel + stage_penalty(objective, env, soc_next)
    cost = np.where(np.isfinite(cost) & inside, cost, BIG)
    assert cost.shape == (n_steps, socs.size, n_torque + 2)
    return cost, m, w


def _special_memo(
    table: ActionTable, key: tuple[object, ...], compute: Callable[[], SpecialTables]
) -> SpecialTables:
    """``compute()`` (:func:`_special_tables` of ``table``), memoised per table object and ``key`` (what
    else they depend on: the grid and eq. (7)'s penalty); the entry holds its table, so no other table
    can have its id."""

    def entry() -> tuple[tuple[SpecialTables, ActionTable], int]:
        tables, size = freeze(compute())
        return (tables, table), size

    tables, held = _SPECIAL.get((id(table), *key), entry)
    assert held is table
    return tables


def _backward_fast(
    table: ActionTable,
    nodes: FloatArray,
    h: float,
    objective: Objective,
    env: EnvConfig,
    terminal: npt.NDArray[np.float32],
) -> npt.NDArray[np.float32]:
    """The shifted-row backward recursion (module docstring); returns the cost-to-go, float32."""
    n_steps = table.n_steps
    n = nodes.size
    keep = _candidates(table)
    pos = table.delta_soc / h
    offset = np.floor(pos).astype(np.intp)
    weight = (pos - offset).astype(np.float32)
    pad = int(np.max(np.abs(offset[keep]))) + 2
    fuel32 = table.fuel_g.astype(np.float32)
    reward = objective == "reward"
    i_ref = _on_node(nodes, env.soc_ref, h) if reward else None
    lam = env.soc_penalty_weight
    pen_nodes = stage_penalty(objective, env, nodes).astype(np.float32)
    # Exact correction of the interpolated quadratic (module docstring): per candidate, on node columns
    # whose interval lies below soc_ref, i.e. i < i_ref - offset.
    corr = (lam * h * h * weight * (1.0 - weight)).astype(np.float32) if reward else None
    special = np.flatnonzero(~table.is_nominal(nodes))
    key = (nodes.tobytes(), special.tobytes(), h, objective, env.soc_ref, env.soc_penalty_weight)
    sp_cost, sp_m, sp_w = (
        _special_memo(table, key, lambda: _special_tables(table, nodes, special, h, objective, env))
        if special.size
        else (
            np.empty((n_steps, 0, 0)),
            np.empty((n_steps, 0, 0), dtype=np.intp),
            np.empty((n_steps, 0, 0)),
        )
    )

    v = np.empty((n_steps + 1, n), dtype=np.float32)
    v[n_steps] = terminal
    w_pad = np.full(n + 2 * pad + 1, BIG, dtype=np.float32)
    d_pad = np.empty(n + 2 * pad, dtype=np.float32)
    win_w = sliding_window_view(w_pad[:-1], n)
    win_d = sliding_window_view(d_pad, n)
    cols = np.arange(n)
    for k in range(n_steps - 1, -1, -1):
        v_next = v[k + 1]
        np.add(v_next, pen_nodes, out=w_pad[pad : pad + n])
        np.subtract(w_pad[1:], w_pad[:-1], out=d_pad)
        sel = keep[k]
        rows = pad + offset[k, sel]
        wk = weight[k, sel]
        q = win_w[rows]
        dq = win_d[rows]
        dq *= wk[:, None]
        q += dq
        q += fuel32[k, sel][:, None]
        if corr is not None:
            if i_ref is None:  # soc_ref off the grid: exact penalty on the shifted grid instead
                soc_next = nodes[None, :] + table.delta_soc[k, sel][:, None]
                q += (stage_penalty(objective, env, soc_next) - np.interp(soc_next, nodes, pen_nodes)).astype(
                    np.float32
                )
            else:
                length = np.clip(i_ref - offset[k, sel], 0, n)
                ck = corr[k, sel]
                lo_len, hi_len = int(length.min()), int(length.max())
                q[:, :lo_len] -= ck[:, None]
                if hi_len > lo_len:
                    band = cols[None, lo_len:hi_len] < length[:, None]
                    q[:, lo_len:hi_len] -= ck[:, None] * band
        vk = q.min(axis=0)
        if special.size:
            vn = v_next.astype(np.float64)
            m, wgt = sp_m[k], sp_w[k]
            qs = sp_cost[k] + vn[m] + wgt * (vn[m + 1] - vn[m])
            vk[special] = qs.min(axis=-1)
        np.minimum(vk, BIG, out=vk)
        v[k] = vk
    return v


def _backward_general(
    table: ActionTable,
    nodes: FloatArray,
    h: float,
    objective: Objective,
    env: EnvConfig,
    terminal: npt.NDArray[np.float32],
) -> npt.NDArray[np.float32]:
    """The model at every (node, torque) and step, exact interpolation: for vehicles without the property."""
    pt = table.pt
    n_steps = table.n_steps
    v = np.empty((n_steps + 1, nodes.size), dtype=np.float32)
    v[n_steps] = terminal
    socs = nodes[:, None]
    for k in range(n_steps - 1, -1, -1):
        d = table.demand.take(k)
        f = feasible_engine_torque(pt, d, socs, nominal=table.nominal.take(k))
        ends = np.stack(
            [
                np.nan_to_num(f.engine_on_lo_nm, nan=0.0),
                np.nan_to_num(f.engine_on_hi_nm, nan=pt.engine_max_torque_nm),
            ],
            axis=-1,
        )[:, 0, :]
        requests = np.concatenate(
            [np.broadcast_to(table.requested_nm, (nodes.size, table.requested_nm.size)), ends], 1
        )
        r = step(pt, d, socs, requests, feasible=f)
        m, w, inside = _interp_index(r.soc_next, nodes, h)
        vn = v[k + 1].astype(np.float64)
        q = r.fuel_rate_g_per_s + stage_penalty(objective, env, r.soc_next) + vn[m] + w * (vn[m + 1] - vn[m])
        q = np.where(inside, q, BIG)
        v[k] = np.minimum(q.min(axis=1), BIG)
    return v


def replayed_cost(objective: Objective, trajectory: pl.DataFrame) -> float:
    """The objective of a trajectory as the env computed it (``-total_reward`` or ``fuel_g``)."""
    if objective == "reward":
        return -float(trajectory["reward"].sum())
    return float(trajectory["fuel_g"].sum())


def run_dp(
    cycle: Cycle,
    env: EnvConfig | None = None,
    grid: DpGrid | None = None,
    objective: Objective = "reward",
    pt: Powertrain | None = None,
    min_final_soc: float | None = None,
) -> DpResult:
    """Solve the DP (``min_final_soc`` as in :func:`solve`), replay its policy closed-loop in the env."""
    env = env or EnvConfig()
    pt = pt or load_powertrain(env.vehicle)
    sol = solve(cycle, env, grid, objective, pt, min_final_soc=min_final_soc)
    trajectory = run_controller(cycle, sol.controller(), env, pt)
    b = pt.params.battery
    metrics = summarize(trajectory, b.capacity_ah, b.open_circuit_voltage_v)
    return DpResult(sol, trajectory, metrics, sol.cost, replayed_cost(sol.objective, trajectory))


# --------------------------------------------------------------------------------------------------
# The cached DP reference for other modules (PPO evaluation, studies, figures)
# --------------------------------------------------------------------------------------------------

_CODE_FILES = (
    "workbench/baselines/dp.py",
    "workbench/baselines/_actions.py",
    "workbench/metrics.py",
)
_CODE_DIRS = ("workbench/powertrain", "workbench/envs")


def code_version() -> str:
    """Short hash of the code and maps a DP result depends on (the cache key's code part)."""
    from workbench.paths import maps_dir, project_root

    root = project_root()
    h = hashlib.sha256()
    files = [root / p for p in _CODE_FILES]
    for folder in _CODE_DIRS:
        files.extend(sorted((root / folder).glob("*.py")))
    files.extend(sorted(maps_dir().glob("*.csv")))
    for path in files:
        if path.is_file():
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def cache_dir() -> Path:
    """``data/cache/dp/`` (git-ignored), or ``$WORKBENCH_DP_CACHE`` if set (e.g. a cold benchmark)."""
    from workbench.paths import data_dir

    override = os.environ.get("WORKBENCH_DP_CACHE")
    return Path(override) if override else data_dir() / "cache" / "dp"


# EnvConfig fields that only say how a policy's normalised action becomes a torque request or what the
# policy observes: DP searches the torque grid itself, sees the exact SOC and replays torques in Nm, so
# its result does not depend on them.
_POLICY_ONLY_ENV_FIELDS = (
    "action_map",
    "engine_on_min_torque_nm",
    "engine_on_min_power_kw",
    "soc_observation",
    "soc_observation_low",
    "soc_observation_high",
    "power_history_s",
)


def _dp_env(env: EnvConfig) -> dict[str, object]:
    """The env config as far as the DP result depends on it."""
    return {k: v for k, v in dataclasses.asdict(env).items() if k not in _POLICY_ONLY_ENV_FIELDS}


def cache_key(
    cycle: Cycle, env: EnvConfig, grid: DpGrid, objective: Objective, min_final_soc: float | None = None
) -> str:
    """Key of a DP result: cycle content, vehicle content (:func:`~workbench.data.vehicles.vehicle_hash`)
    and env config, grid, objective, terminal bound, code."""
    payload: dict[str, object] = {
        "cycle": cycle.content_hash(),
        "vehicle": vehicle_hash(env.vehicle),
        "cycle_id": cycle.cycle_id,
        "env": _dp_env(env),
        "grid": dataclasses.asdict(grid),
        "objective": objective,
        "code": code_version(),
    }
    if min_final_soc is not None:  # absent for the objective's default bound (dp_reference's entries)
        payload["min_final_soc"] = round(min_final_soc, 10)
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:24]


def _resolve(cycle_or_id: Cycle | str, cfg: WorkbenchConfig | EnvConfig) -> tuple[Cycle, EnvConfig]:
    env = cfg if isinstance(cfg, EnvConfig) else cfg.env
    if isinstance(cycle_or_id, Cycle):
        return cycle_or_id, env
    from workbench.data import load_cycle

    dataset = cfg.data.dataset if isinstance(cfg, WorkbenchConfig) else "cmap"
    return load_cycle(cycle_or_id, dataset), env


@dataclasses.dataclass(frozen=True)
class DpRecord:
    """One cached DP result: the replay's metrics and trajectory file, the DP's numbers.

    ``metrics``: :class:`~workbench.metrics.EmsMetrics` of the env replay (as a dict); ``dp_cost`` and
    ``replayed_cost`` as in :class:`DpResult`; ``initial_charge_value_g_per_soc``:
    :meth:`DpSolution.initial_charge_value_g_per_soc`; ``min_final_soc``: the terminal bound solved
    with (``None``: the objective's default).
    """

    metrics: dict[str, float]
    dp_cost: float
    replayed_cost: float
    initial_charge_value_g_per_soc: float
    min_final_soc: float | None
    trajectory_path: Path


def _write_atomic(path: Path, write: Callable[[Path], object]) -> None:
    """``write`` to a temporary file of this process, then rename it onto ``path``.

    Processes that miss the cache together each solve and write their own temporary file; the atomic
    renames leave one complete entry (the results are identical).
    """
    tmp = path.with_name(f"{path.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp")
    write(tmp)
    tmp.replace(path)


def dp_record(
    cycle_or_id: Cycle | str,
    cfg: WorkbenchConfig | EnvConfig,
    objective: str = "reward",
    grid: DpGrid | None = None,
    min_final_soc: float | None = None,
) -> DpRecord:
    """The DP result of ``objective`` (terminal bound ``min_final_soc``, see :func:`solve`), cached on disk.

    Cached under ``data/cache/dp/`` keyed by :func:`cache_key` (the cycle's content hash, the env config
    with its vehicle, the grid, the objective, the bound and :func:`code_version`); the first call solves
    and replays (about 1-3 s per cycle), later ones read a file. ``cfg`` may be a whole
    :class:`WorkbenchConfig` (its ``data.dataset`` resolves cycle ids) or just the :class:`EnvConfig` a
    model was trained with.
    """
    objective = _check_objective(objective)
    grid = grid or DpGrid()
    cycle, env = _resolve(cycle_or_id, cfg)
    if objective == "fuel" and min_final_soc is not None and abs(min_final_soc - env.initial_soc) < 1e-12:
        min_final_soc = None  # the default bound: one entry for the charge-sustaining DP
    key = cache_key(cycle, env, grid, objective, min_final_soc)
    folder = cache_dir()
    meta_path, traj_path = folder / f"{key}.json", folder / f"{key}.parquet"
    if meta_path.is_file() and traj_path.is_file():
        record = json.loads(meta_path.read_text())
    else:
        result = run_dp(cycle, env, grid, objective, min_final_soc=min_final_soc)
        folder.mkdir(parents=True, exist_ok=True)
        record = {
            "cycle_id": cycle.cycle_id,
            "objective": objective,
            "min_final_soc": min_final_soc,
            "grid": dataclasses.asdict(grid),
            "env": _dp_env(env),
            "vehicle_hash": vehicle_hash(env.vehicle),
            "dp_cost": result.dp_cost,
            "replayed_cost": result.replayed_cost,
            "initial_charge_value_g_per_soc": result.solution.initial_charge_value_g_per_soc(),
            "metrics": {k: float(v) for k, v in result.metrics.to_dict().items()},
        }
        _write_atomic(traj_path, result.trajectory.write_parquet)
        _write_atomic(meta_path, lambda p: p.write_text(json.dumps(record, indent=2)))
    return DpRecord(
        metrics={k: float(v) for k, v in record["metrics"].items()},
        dp_cost=float(record["dp_cost"]),
        replayed_cost=float(record["replayed_cost"]),
        initial_charge_value_g_per_soc=float(record["initial_charge_value_g_per_soc"]),
        min_final_soc=record["min_final_soc"],
        trajectory_path=traj_path,
    )


def dp_reference(
    cycle_or_id: Cycle | str,
    cfg: WorkbenchConfig | EnvConfig,
    objective: str = "reward",
    grid: DpGrid | None = None,
) -> dict[str, float]:
    """The DP optimum's :class:`~workbench.metrics.EmsMetrics` (as a dict) on a cycle, cached on disk.

    The metrics of :func:`dp_record` with the objective's default terminal bound.
    """
    return dp_record(cycle_or_id, cfg, objective, grid).metrics


def dp_trajectory(
    cycle_or_id: Cycle | str,
    cfg: WorkbenchConfig | EnvConfig,
    objective: str = "reward",
    grid: DpGrid | None = None,
    min_final_soc: float | None = None,
) -> pl.DataFrame:
    """The DP optimum's per-second env trajectory on a cycle (cached like :func:`dp_reference`), with
    terminal bound ``min_final_soc`` (:func:`solve`; default: the objective's)."""
    return pl.read_parquet(dp_record(cycle_or_id, cfg, objective, grid, min_final_soc).trajectory_path)
