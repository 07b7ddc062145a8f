"""Study runner: the paper's three experiments and PPO tuning as Optuna studies tracked in MLflow.

Definitions live in ``studies/<name>.toml`` (:mod:`~workbench.studies.definition`); a grid study
enqueues one Optuna trial per cell (design levels x seeds) and claims them exactly once across resumes
and workers (:mod:`~workbench.studies.storage`); ``tune_ppo`` uses TPE with median pruning
(:mod:`~workbench.studies.tuning`). Experts are shared through a registry in the same storage
(:mod:`~workbench.studies.experts`). MLflow: one parent run per study, one nested run per trial, the
agents' runs nested under it (:mod:`~workbench.studies.mlruns`). Results: :mod:`~workbench.studies.results`.
"""

from __future__ import annotations

from workbench.studies.context import RunSpec, TrialContext, TrialOutcome
from workbench.studies.definition import (
    STUDY_NAMES,
    Cell,
    Claim,
    Design,
    Profile,
    StudyDefinition,
    cells,
    load_definition,
    parse_definition,
)
from workbench.studies.records import progress_of
from workbench.studies.runner import RunReport, prepare, run, worker

__all__ = [
    "STUDY_NAMES",
    "Cell",
    "Claim",
    "Design",
    "Profile",
    "RunReport",
    "RunSpec",
    "StudyDefinition",
    "TrialContext",
    "TrialOutcome",
    "cells",
    "load_definition",
    "parse_definition",
    "prepare",
    "progress_of",
    "run",
    "worker",
]
