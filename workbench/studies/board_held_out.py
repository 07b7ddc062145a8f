"""The leaderboard's held-out cycles, evaluated zero-shot: no agent trains on them, expert or student.

Their rows are each seed's expert (the model a transfer starts from, trained on the 20 source cycles),
deterministically rolled out on the cycle (:func:`evaluate_held_out`, logged on the expert's run as
``eval/<cycle>/*``, so it is done once); their baselines are added to the study's record
(:func:`~workbench.studies.baselines.ensure_baselines` with ``extra``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from optuna.trial import TrialState

from workbench.studies import mlruns
from workbench.studies.board_verdicts import ROW_METRICS
from workbench.studies.context import RunSpec
from workbench.studies.records import load_study
from workbench.tags import CELL, INFO, evaluated_tag


def study_experts(study: Any) -> dict[int, str]:
    """Seed -> the MLflow run id of that seed's expert, from the study's complete cells."""
    out: dict[int, str] = {}
    for t in study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
        info = t.user_attrs.get(INFO) or {}
        cell = t.user_attrs.get(CELL) or {}
        if info.get("expert_run_id") and cell.get("seed") is not None:
            out.setdefault(int(cell["seed"]), str(info["expert_run_id"]))
    return dict(sorted(out.items()))


def _expert_eval(run: Any, cycle: str) -> dict[str, float] | None:
    """``eval/<cycle>/*`` of an expert's MLflow run when it was evaluated on ``cycle``, else None."""
    if run.data.tags.get(evaluated_tag(cycle)) != "true":
        return None
    prefix = f"eval/{cycle}/"
    return {k[len(prefix) :]: float(v) for k, v in run.data.metrics.items() if k.startswith(prefix)}


def expert_evaluated(run: Any, cycle: str) -> bool:
    """Whether an expert's MLflow run holds its rollout on ``cycle``."""
    return _expert_eval(run, cycle) is not None


def expert_runs(spec: RunSpec, study: Any) -> list[Any]:
    """The MLflow runs of the study's experts, one per seed (fetched once per strategy)."""
    cfg = spec.config()
    client, _ = mlruns.client_for(cfg.tracking.mlflow_uri, cfg.tracking.experiment)
    return [client.get_run(run_id) for run_id in study_experts(study).values()]


def evaluate_held_out(spec: RunSpec, levels: Sequence[str]) -> int:
    """Roll each seed's expert of ``spec``'s study out on the held-out cycles it was not evaluated on
    yet (logged on the expert's run, so done once); returns how many rollouts ran."""
    from workbench.agents import evaluate_cycles  # the agents stack: only when something is missing

    cfg = spec.config()
    ran = 0
    for run in expert_runs(spec, load_study(spec)):
        missing = [c for c in levels if _expert_eval(run, c) is None]
        if missing:
            evaluate_cycles(run.info.run_id, missing, cfg=cfg, log=True)
            ran += len(missing)
    return ran


def held_out_metrics(experts: Sequence[Any], level: str) -> dict[str, list[float]]:
    """The seeds' experts' zero-shot metrics on held-out cycle ``level`` (those evaluated)."""
    out: dict[str, list[float]] = {m: [] for m in ROW_METRICS}
    for run in experts:
        got = _expert_eval(run, level) or {}
        for m in ROW_METRICS:
            if m in got and math.isfinite(got[m]):
                out[m].append(got[m])
    return out
