"""Baselines of the energy-management problem: the DP optimum, ECMS, adaptive ECMS and a rule-based EMS.

All of them choose engine-torque requests from the same grid, evaluated with the same powertrain model
as the env (:mod:`workbench.powertrain`), and are reported from the env replay of their decisions::

    from workbench.baselines import dp_reference, evaluation_metrics, run_baseline, yardstick
    ref = dp_reference("udds", cfg)                 # cached DP optimum metrics (eq. (7) objective)
    run = run_baseline("aecms", cycle, cfg.env)     # BaselineRun: trajectory, metrics, details
    ys = yardstick("udds", cfg, 0.65, 0.68)         # least fuel from SOC 0.65 ending at >= 0.68 (cached)
    m = evaluation_metrics(trajectory, cycle, cfg)  # summarize + gaps of any rollout on the cycle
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
from workbench.baselines.yardstick import Yardstick, evaluation_metrics, reference_gaps, yardstick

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
    "Yardstick",
    "dp_reference",
    "dp_trajectory",
    "evaluation_metrics",
    "reference_gaps",
    "run_baseline",
    "run_dp",
    "run_suite",
    "solve",
    "yardstick",
]
