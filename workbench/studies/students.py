"""The student cache: a transfer cell that several studies share is trained and evaluated once.

source_count's 20-SDC-including cells, target_inclusion's "include" cells and transfer_vs_scratch's
"expert" cells are one computation (same expert, target, init, episodes, seed and config). The first
worker that needs one computes it (expert fetch, zero-shot evaluation, student training, evaluation,
learning-efficiency metrics); the others wait and reuse its metrics and its MLflow run, which each
study's trial run links (tag ``workbench.student_run_id``). The registry is an Optuna study
(``workbench-students``) in the studies' storage with the claim/wait/stale semantics of
:func:`workbench.studies.experts.get_or_run`, so a kill -9 resumes and a recorded failure fails every
trial that needs the student.
"""

from __future__ import annotations

import optuna

from workbench.config import WorkbenchConfig
from workbench.studies.experts import SharedFailedError, config_key, registry_study

REGISTRY_STUDY = "workbench-students"


class StudentFailedError(SharedFailedError):
    """The shared student of a key failed (diverged or raised); every trial that needs it fails too."""


def student_key(
    cfg: WorkbenchConfig,
    expert_key: str | None,
    target: str,
    init: str,
    episodes: int,
    seed: int,
    data_hash: str,
    tracking_uri: str,
) -> str:
    """Hash of what decides a student's result: its expert's key (None from scratch), target cycle id,
    init, episodes, seed, the ``ppo`` and ``env`` config, the dataset and its hash, and the MLflow store."""
    fields = {"expert": expert_key, "target": target, "init": init, "episodes": episodes, "seed": seed}
    return config_key(cfg, data_hash, tracking_uri, fields)


def registry(storage: optuna.storages.BaseStorage) -> optuna.Study:
    """The student registry study (created on first use)."""
    return registry_study(storage, REGISTRY_STUDY)
