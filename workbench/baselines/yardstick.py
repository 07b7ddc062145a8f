"""The yardstick: the least fuel the model can reach on a cycle from a rollout's initial SOC to its final SOC.

Every fuel gap of the workbench (``gap_to_dp_pct``, defined in :mod:`workbench.metrics`) is measured
against it. For a rollout from ``soc_0`` ending at ``soc_N``:

    Y(soc_N) = F + v (soc_N - soc_R)

where ``F`` is the fuel of the DP optimum from ``soc_0`` with the terminal bound ``soc_N' >= b``,
``b = soc_N`` rounded down to a node of the DP SOC grid, replayed closed-loop through the env (it ends at
``soc_R >= b``, in practice within 1e-4 of ``b`` at the default grid), and ``v`` the slope of the
equal-SOC frontier there (below). The term ``v (soc_N - soc_R)`` carries the solved point along the
frontier to the rollout's own final SOC: without it, the bin would flatter every rollout by up to one SOC
step of charge (0.001 x 275 g = 0.27 g, 0.15 % of TDC1's fuel, the size of the gaps compared).

Invariants
    * ``F`` is the fuel of a real trajectory of the same model on the same cycle from ``soc_0``: the
      charge-sustaining DP of :mod:`workbench.baselines.dp` with its terminal bound moved to ``b``
      (objective ``fuel``, ``min_final_soc=b``).
    * A feasible rollout lies at most the DP grid's error
      (:data:`~workbench.baselines.dp.GRID_TOLERANCE_PCT`) below ``Y``, never by an advantage in charge.
      Rounding *down* makes the solved bound no stricter than the rollout's final SOC, so the rollout is a
      candidate of the problem solved; and the carried term is the frontier's tangent at ``soc_R``, which
      lies below the frontier because the frontier is convex (its slope rises with the final SOC, e.g.
      250.7 to 253.0 g per unit SOC from 0.64 to 0.70 on HWFET), so it never lifts ``Y`` above the true
      minimum by more than the curvature over one step (about 1e-5 g). Rounding up instead would solve a
      problem the rollout is no candidate of.
    * One solve per (cycle, initial SOC, bin, env config, grid, code version), cached on disk by
      :func:`workbench.baselines.dp.dp_record` (temporary file per process, atomic rename).

Fuel value of charge. ``charge_value_g_per_soc`` is the slope ``dY/db`` of the equal-SOC frontier at
the bin, taken from the same solve as ``-dV_0/dsoc_0``, the slope of the DP's cost-to-go in the *initial*
SOC (:meth:`~workbench.baselines.dp.DpSolution.initial_charge_value_g_per_soc`). The two are equal
because the problem is shift-invariant: at nominal SOCs neither fuel nor ``delta_soc`` of a torque
depends on the SOC (:mod:`workbench.baselines._actions`), so starting one unit higher is the same
problem as ending one unit lower (exact while the optimal trajectories keep off the vehicle's SOC limits
by more than a step's charge; near them the number is the value of initial charge). Differencing
neighbouring bins would need two more solves per bin, and over one grid step the fuel changes by about
0.25 g, the size of the DP's own grid error; the value-function slope agrees with the difference of
``Y`` over bins 0.01 apart within 0.1 g per unit SOC on UDDS and HWFET.

Grid. The tolerance is that of the default SOC step 0.001. On a coarse grid the infinite cost below the
terminal bound, interpolated between nodes, tightens the bound and the replay overshoots it (at SOC step
0.005 on US06 it ends 0.04 above its bin); the carried term takes that surplus back along the frontier,
so there the eq. (7) DP's gap is 0.58 % against 0.57 % at step 0.001 (``reached_final_soc`` shows the
overshoot).
"""

from __future__ import annotations

import dataclasses
import math

import polars as pl

from workbench.baselines.dp import INFEASIBLE_COST, DpGrid, FloatArray, dp_record, dp_reference, soc_nodes
from workbench.config import EnvConfig, WorkbenchConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import load_powertrain
from workbench.metrics import dp_gaps, summarize
from workbench.powertrain import Powertrain

MAX_BINS_DOWN = 10  # lower nodes tried when the DP grid cannot reach a rollout's bin (then an error)
BIN_TOLERANCE_SOC = 1e-9  # a final SOC this close below a node counts as on it (float rounding)


@dataclasses.dataclass(frozen=True)
class Yardstick:
    """The minimum fuel at a final SOC (module docstring).

    ``fuel_g``: ``Y`` at ``final_soc``; ``bin_fuel_g``: the env replay's fuel ``F`` for the bound
    ``final_soc_bin`` (the requested final SOC rounded down to the grid, or a lower node if the grid
    cannot reach it), ending at ``reached_final_soc``; ``charge_value_g_per_soc``: the frontier's slope
    ``v`` there; ``dp_cost_g``: the DP's own arithmetic for the bound.
    """

    initial_soc: float
    final_soc: float
    fuel_g: float
    final_soc_bin: float
    bin_fuel_g: float
    reached_final_soc: float
    charge_value_g_per_soc: float
    dp_cost_g: float


def _bin_index(final_soc: float, nodes: FloatArray, soc_step: float) -> int:
    i = math.floor((final_soc - float(nodes[0]) + BIN_TOLERANCE_SOC) / soc_step)
    return min(max(i, 0), nodes.size - 1)


def final_soc_bin(final_soc: float, pt: Powertrain, grid: DpGrid) -> float:
    """The DP SOC node at or just below ``final_soc`` (clamped to the vehicle's SOC bounds)."""
    nodes = soc_nodes(pt, grid.soc_step)
    return float(nodes[_bin_index(final_soc, nodes, grid.soc_step)])


def _with_initial_soc(cfg: WorkbenchConfig | EnvConfig, initial_soc: float) -> WorkbenchConfig | EnvConfig:
    if isinstance(cfg, WorkbenchConfig):
        return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, initial_soc=initial_soc))
    return dataclasses.replace(cfg, initial_soc=initial_soc)


def _env(cfg: WorkbenchConfig | EnvConfig) -> EnvConfig:
    return cfg.env if isinstance(cfg, WorkbenchConfig) else cfg


def yardstick(
    cycle_or_id: Cycle | str,
    cfg: WorkbenchConfig | EnvConfig,
    initial_soc: float,
    final_soc: float,
    grid: DpGrid | None = None,
) -> Yardstick:
    """The minimum fuel on ``cycle_or_id`` from ``initial_soc`` ending at ``soc_N >= final_soc``'s bin.

    ``cfg`` gives the vehicle and the rest of the env config (its ``initial_soc`` is replaced), as for
    :func:`~workbench.baselines.dp.dp_reference`; ``grid`` defaults to :class:`DpGrid` (SOC step 0.001).
    Cached on disk: the first call per bin solves (about one DP solve and one env replay), later ones
    read a file.
    """
    grid = grid or DpGrid()
    at_soc = _with_initial_soc(cfg, initial_soc)
    pt = load_powertrain(_env(cfg).vehicle)
    nodes = soc_nodes(pt, grid.soc_step)
    first = _bin_index(final_soc, nodes, grid.soc_step)
    for i in range(first, max(first - MAX_BINS_DOWN, 0) - 1, -1):
        bound = float(nodes[i])
        record = dp_record(cycle_or_id, at_soc, "fuel", grid, min_final_soc=bound)
        reached = record.metrics["final_soc"]
        value = record.initial_charge_value_g_per_soc
        if record.dp_cost < INFEASIBLE_COST and reached >= bound - BIN_TOLERANCE_SOC and math.isfinite(value):
            bin_fuel_g = record.metrics["fuel_g"]
            return Yardstick(
                initial_soc=initial_soc,
                final_soc=final_soc,
                fuel_g=bin_fuel_g + value * (final_soc - reached),
                final_soc_bin=bound,
                bin_fuel_g=bin_fuel_g,
                reached_final_soc=reached,
                charge_value_g_per_soc=value,
                dp_cost_g=record.dp_cost,
            )
    name = cycle_or_id.cycle_id if isinstance(cycle_or_id, Cycle) else cycle_or_id
    raise ValueError(
        f"cycle {name!r}: the DP grid (SOC step {grid.soc_step}) reaches no final SOC in "
        f"[{nodes[max(first - MAX_BINS_DOWN, 0)]:.4f}, {nodes[first]:.4f}] from initial SOC {initial_soc}; "
        f"a rollout ending at {final_soc} has no yardstick on this grid (try a finer --soc-step)"
    )


def reference_gaps(
    metrics: dict[str, float],
    cycle_or_id: Cycle | str,
    cfg: WorkbenchConfig | EnvConfig,
    grid: DpGrid | None = None,
    dp_total_reward: float | None = None,
) -> dict[str, float]:
    """:func:`workbench.metrics.dp_gaps` of a rollout's :func:`~workbench.metrics.summarize` metrics.

    The yardstick at the rollout's own initial and final SOC, and the eq. (7) DP optimum of the same
    cycle and env config from the same initial SOC (``dp_total_reward`` if the caller has it, else
    :func:`~workbench.baselines.dp.dp_reference`, cached).
    """
    ys = yardstick(cycle_or_id, cfg, metrics["initial_soc"], metrics["final_soc"], grid)
    if dp_total_reward is None:
        eq7 = dp_reference(cycle_or_id, _with_initial_soc(cfg, metrics["initial_soc"]), "reward", grid)
        dp_total_reward = eq7["total_reward"]
    return dp_gaps(
        metrics,
        yardstick_fuel_g=ys.fuel_g,
        yardstick_final_soc=ys.final_soc_bin,
        charge_value_g_per_soc=ys.charge_value_g_per_soc,
        dp_total_reward=dp_total_reward,
    )


def evaluation_metrics(
    trajectory: pl.DataFrame,
    cycle_or_id: Cycle | str,
    cfg: WorkbenchConfig | EnvConfig,
    grid: DpGrid | None = None,
) -> dict[str, float]:
    """Every metric of a rollout on a cycle: :func:`~workbench.metrics.summarize` with the battery of
    ``cfg``'s vehicle, plus :func:`reference_gaps` (the gaps, SOC-corrected fuel and their references).

    The one call for an evaluation (PPO or any other policy through the env).
    """
    battery = load_powertrain(_env(cfg).vehicle).params.battery
    metrics = {
        k: float(v)
        for k, v in summarize(trajectory, battery.capacity_ah, battery.open_circuit_voltage_v)
        .to_dict()
        .items()
    }
    metrics.update(reference_gaps(metrics, cycle_or_id, cfg, grid))
    return metrics
