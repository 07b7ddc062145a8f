"""The cross_vehicle study end to end with real PPO agents on temporary stores (an Optuna journal, an
MLflow SQLite store): each expert trains on its source vehicle, each student on its target vehicle, and
cells with another source vehicle use another expert. The committed definition is shrunk as in
tests/test_studies_e2e.py (tiny networks, 256 expert steps, one student episode, one target cycle)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import mlflow
import pytest
from optuna.trial import TrialState

from workbench.data.vehicles import load_powertrain, vehicle_hash
from workbench.figures.build import build_study
from workbench.figures.tracked import load_study
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies.definition import Profile, Profiles, cells
from workbench.studies.trials import cell_work
from workbench.tags import REGISTRY_RUN_ID, VEHICLE_HASH

pytestmark = [pytest.mark.slow, pytest.mark.realdata]

SUV = "fastsim-2016-toyota-highlander-hybrid"
TINY = ("ppo.net_arch=8,8", "ppo.n_steps=64", "ppo.batch_size=64", "ppo.n_epochs=2", "ppo.n_envs=2")


def _tiny(tmp_path: Path) -> RunSpec:
    defn = load_definition("cross_vehicle")
    quick = Profile(seeds=1, expert_steps=256, student_episodes=1)
    design = dataclasses.replace(
        defn.design, target=("TDC2",), source_vehicle=("paper", SUV), target_vehicle=(SUV,)
    )
    defn = dataclasses.replace(defn, profiles=Profiles(quick=quick, paper=defn.profiles.paper), design=design)
    return RunSpec(
        definition=defn,
        profile="quick",
        storage_url=str(tmp_path / "journal.log"),
        overrides=(
            *TINY,
            f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
            "tracking.experiment=xv",
        ),
        results_dir=str(tmp_path / "results"),
    )


def test_committed_grid_pairs_every_source_with_every_target_and_one_scratch_cell() -> None:
    defn = load_definition("cross_vehicle")
    grid = cells(defn, defn.profile("quick"))
    experts = [c for c in grid if c.params["init"] == "expert"]
    scratch = [c for c in grid if c.params["init"] == "scratch"]
    design = defn.design
    assert len(experts) == len(design.source_vehicle) * len(design.target_vehicle) * len(design.target)
    assert len(scratch) == len(design.target_vehicle) * len(design.target)  # no copy per source vehicle
    assert all("source_vehicle" not in c.params for c in scratch)


def test_expert_keys_follow_the_source_vehicle_content() -> None:
    """Two source vehicles: two expert keys; the target vehicle leaves the expert's key alone; the same
    vehicle given by path hashes its content into the key as by name."""
    defn = load_definition("cross_vehicle")
    spec = RunSpec(defn, "quick")
    cfg = spec.config()
    works = [cell_work(spec, cfg, c) for c in cells(defn, spec.budget) if c.params["init"] == "expert"]
    by_source: dict[str, set[str]] = {}
    for w in works:
        by_source.setdefault(w.cell.params["source_vehicle"], set()).add(str(w.expert_key))
        assert w.expert_cfg.env.vehicle == w.cell.params["source_vehicle"]
        assert w.student_cfg.env.vehicle == w.cell.params["target_vehicle"]
    assert all(len(keys) == 1 for keys in by_source.values())  # shared by both target vehicles
    keys = [next(iter(k)) for k in by_source.values()]
    assert len(set(keys)) == len(defn.design.source_vehicle)
    suv = next(w for w in works if w.cell.params["source_vehicle"] == SUV)
    payload_hash = ex.config_key(suv.expert_cfg, "d", "u", {})
    assert payload_hash != ex.config_key(dataclasses.replace(cfg, env=cfg.env), "d", "u", {})
    assert vehicle_hash(SUV) != vehicle_hash("paper")


def test_cross_vehicle_quick_end_to_end(tmp_path: Path) -> None:
    spec = _tiny(tmp_path)
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    suv_hash, paper_hash = vehicle_hash(SUV), vehicle_hash("paper")
    suv_top_nm = load_powertrain(SUV).params.engine.action_max_torque_nm
    reg = ex.registry(st.open_storage(spec.storage_url))
    experts = {str(t.user_attrs[REGISTRY_RUN_ID]) for t in reg.get_trials(states=(TrialState.COMPLETE,))}
    assert len(experts) == 2  # one per source vehicle
    seen: dict[str, str] = {}
    for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,)):
        levels = t.user_attrs[runner.CELL]["levels"]
        info = t.user_attrs[runner.INFO]
        student = client.get_run(info["student_run_id"])
        assert student.data.tags[VEHICLE_HASH] == suv_hash  # every student learns on the SUV
        assert student.data.params["cfg.env.vehicle"] == SUV
        trajectory = client.download_artifacts(student.info.run_id, "trajectories")
        assert Path(trajectory).is_dir()
        if levels["init"] == "scratch":
            assert "expert_run_id" not in info
            continue
        expert = client.get_run(info["expert_run_id"])
        source = levels["source_vehicle"]
        assert expert.data.tags[VEHICLE_HASH] == (suv_hash if source == SUV else paper_hash)
        assert expert.data.params["cfg.env.vehicle"] == source
        seen[source] = info["expert_run_id"]
        if source != SUV:
            assert student.data.params["expert_vehicle"] == "paper"
    assert set(seen) == {"paper", SUV} and seen["paper"] != seen[SUV]
    summary = report.summary
    assert summary is not None
    assert set(summary.trials["vehicle_source"].to_list()) == {"same", "other", "scratch"}
    targets = {v.target for v in summary.verdicts}
    assert targets == {f"{SUV}/TDC2"}, targets
    assert {b["target"] for b in summary.baselines} == {f"{SUV}/TDC2"}
    dp = next(b for b in summary.baselines if b["baseline"] == "dp")
    dp_run = client.get_run(dp["mlflow_run_id"])
    assert dp_run.data.tags[VEHICLE_HASH] == suv_hash  # the DP yardstick is the target vehicle's
    assert suv_top_nm > 300.0  # the SUV's action range, 3x the paper's 115 Nm

    # the dashboard: one page per target vehicle, a level per source vehicle and scratch, one env (the SUV's)
    data = load_study(client, "cross_vehicle", "quick", SUV)
    assert set(data.levels) == {"paper", SUV, "PPO without TL"}
    assert data.env is not None and data.env.vehicle == SUV
    assert ("dp", data.targets[0]) in data.baselines  # the study's DP run on the SUV, found by its env
    pages = build_study(client, "cross_vehicle", "quick", tmp_path / "dash", png=False)
    assert pages and all(p.html_path.exists() for p in pages)
    assert (tmp_path / "dash" / f"cross_vehicle-{SUV}-quick" / "index.html").exists()
