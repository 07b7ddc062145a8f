"""Baselines of the energy-management problem: the DP optimum, ECMS, adaptive ECMS and a rule-based EMS.

All of them choose engine-torque requests from the same grid, evaluated with the same powertrain model
as the env (:mod:`workbench.powertrain`), and are reported from the env replay of their decisions::

    from workbench.baselines import dp_reference, run_baseline
    ref = dp_reference("udds", cfg)                 # cached DP optimum metrics (eq. (7) objective)
    run = run_baseline("aecms", cycle, cfg.env)     # BaselineRun: trajectory, metrics, details
"""

from __future__ import annotations

from workbench.baselines.dp import (
    GRID_TOLERANCE_PCT,
    OBJECTIVES,
    REPLAY_TOLERANCE_PCT,
    DpGrid,
    DpResult,
    DpSolution,
    dp_reference,
    dp_trajectory,
    run_dp,
    solve,
)
from workbench.baselines.suite import BASELINES, CERT_BASELINE_IDS, BaselineRun, run_baseline, run_suite

__all__ = [
    "BASELINES",
    "CERT_BASELINE_IDS",
    "GRID_TOLERANCE_PCT",
    "OBJECTIVES",
    "REPLAY_TOLERANCE_PCT",
    "BaselineRun",
    "DpGrid",
    "DpResult",
    "DpSolution",
    "dp_reference",
    "dp_trajectory",
    "run_baseline",
    "run_dp",
    "run_suite",
    "solve",
]
