"""``tune_ppo`` end to end with the real agents: the paper defaults as trial 0, TPE trials, best export."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from optuna.trial import TrialState
from test_studies_e2e import pytestmark  # noqa: F401  (same skips and markers)

from workbench.config import load_config
from workbench.data import load_pool
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies.context import REFERENCE
from workbench.studies.definition import Profile, Profiles
from workbench.studies.export import write_best_config


def test_tune_ppo_quick_end_to_end(tmp_path: Path) -> None:
    defn = load_definition("tune_ppo")
    space = dataclasses.replace(defn.tune.space, net_arch=("8x8", "64x64"))
    defn = dataclasses.replace(
        defn,
        profiles=Profiles(quick=Profile(seeds=1, expert_steps=256, n_trials=2), paper=defn.profiles.paper),
        tune=dataclasses.replace(defn.tune, n_validation=1, space=space),
    )
    tiny = ("ppo.n_envs=2", "ppo.n_steps=128")  # trial 0 (the paper defaults) must lie in the space
    spec = RunSpec(
        definition=defn,
        profile="quick",
        storage_url=str(tmp_path / "j.log"),
        overrides=(*tiny, f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}"),
        results_dir=str(tmp_path / "results"),
    )
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.progress.failed == 0
    trials = runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,))
    assert len(trials) == 2 and trials[0].user_attrs[REFERENCE] == "paper-defaults"
    assert trials[0].params["learning_rate"] == 0.01
    info = trials[1].user_attrs[runner.INFO]
    pool = load_pool()
    assert len(info["validation"]) == 1 and info["validation"][0] not in pool.targets  # never tuned on TDC
    assert report.summary is not None and report.summary.best is not None
    best = report.summary.best
    written = write_best_config(spec.config(), best, tmp_path / "best.toml")
    assert load_config(tmp_path / "best.toml") == written
