"""The cross_vehicle_clone study: a DP clone of one vehicle evaluated zero-shot on another vehicle.

The committed grid and its registry keys as they are; then the study end to end on temporary stores (an
Optuna journal, an MLflow SQLite store) with the real DP clone shrunk as in
tests/test_studies_clone_transfer.py (2 epochs, no DAgger, one initial SOC) on one target: each clone
fits its source vehicle's DP, each zero-shot student runs on the target vehicle with no RL step, and its
gap is to the target vehicle's DP.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import mlflow
import pytest
from optuna.trial import TrialState
from test_studies_clone_transfer import SMALL_CLONE, TINY
from test_studies_e2e import temp_spec

from workbench.data.vehicles import vehicle_hash
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies.definition import STUDY_NAMES, cells, vehicle_source
from workbench.studies.trials import cell_work
from workbench.tags import EXPERT_RUN_ID, REGISTRY_RUN_ID, VEHICLE_HASH

SUV = "fastsim-2016-toyota-highlander-hybrid"


@pytest.mark.realdata  # the pool's splits and the vehicles' maps
def test_committed_grid_one_clone_per_source_vehicle_and_the_paper_clone_is_clone_transfers() -> None:
    assert "cross_vehicle_clone" in STUDY_NAMES
    defn = load_definition("cross_vehicle_clone")
    design = defn.design
    assert design.init == ("clone-zero-shot",) and design.include_targets == (False,)
    spec = RunSpec(defn, "quick")
    cfg = spec.config()
    grid = cells(defn, spec.budget)
    assert len(grid) == len(design.source_vehicle) * len(design.target_vehicle) * len(design.target)
    works = [cell_work(spec, cfg, c) for c in grid]
    keys: dict[str, set[str]] = {}
    for w in works:
        keys.setdefault(w.cell.params["source_vehicle"], set()).add(str(w.expert_key))
        assert w.expert_cfg.env.vehicle == w.cell.params["source_vehicle"]
        assert w.student_cfg.env.vehicle == w.cell.params["target_vehicle"]
        assert w.student_cfg.agent.algo == "dp-clone" and w.student_cfg.clone.fine_tune == "none"
        assert w.student_cfg.env.action_map == "power"
    assert all(len(k) == 1 for k in keys.values())  # one clone per source vehicle, both targets share it
    assert {vehicle_source(c.params) for c in grid} == {"same", "other"}
    for claim in defn.claims:  # each claim tests the metric its statement names, in its direction
        assert (claim.metric == "gap_to_dp_pct") == ("gap to DP" in claim.statement), claim
        assert claim.better == ("lower" if claim.metric == "gap_to_dp_pct" else "higher"), claim
    # the paper vehicle's clone is clone_transfer's expert (and the board row's): one key, trained once
    ct = load_definition("clone_transfer")
    ct_spec = RunSpec(ct, "quick")
    ct_work = cell_work(ct_spec, ct_spec.config(), cells(ct, ct_spec.budget)[0])
    assert keys["paper"] == {ct_work.expert_key}


@pytest.mark.slow
@pytest.mark.realdata  # the pool's cycles
def test_quick_study_end_to_end_each_clone_on_its_vehicle_each_student_on_the_target(tmp_path: Path) -> None:
    defn = load_definition("cross_vehicle_clone")
    quick = dataclasses.replace(defn.profiles.quick, expert_steps=256, student_episodes=1)
    defn = dataclasses.replace(
        defn,
        profiles=dataclasses.replace(defn.profiles, quick=quick),
        design=dataclasses.replace(
            defn.design, target=("TDC2",), source_vehicle=("paper", SUV), target_vehicle=(SUV,)
        ),
    )
    spec = temp_spec(defn, tmp_path, "xv-clone", *TINY, *SMALL_CLONE)
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    reg = ex.registry(st.open_storage(spec.storage_url))
    assert len(reg.get_trials(states=(TrialState.COMPLETE,))) == 2  # a clone per source vehicle
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    hashes = {"paper": vehicle_hash("paper"), SUV: vehicle_hash(SUV)}
    gaps = {}
    for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,)):
        levels, info = t.user_attrs[runner.CELL]["levels"], t.user_attrs[runner.INFO]
        expert = client.get_run(info["expert_run_id"])
        student = client.get_run(info["student_run_id"])
        assert expert.data.params["cfg.agent.algo"] == "dp-clone" and expert.data.metrics["timesteps"] == 0
        assert expert.data.params["cfg.env.vehicle"] == levels["source_vehicle"]
        assert expert.data.tags[VEHICLE_HASH] == hashes[levels["source_vehicle"]]
        assert (
            student.data.params["cfg.env.vehicle"] == SUV and student.data.tags[VEHICLE_HASH] == hashes[SUV]
        )
        assert (
            student.data.metrics["timesteps"] == 0 and student.data.tags[EXPERT_RUN_ID] == expert.info.run_id
        )
        metrics = t.user_attrs[runner.METRICS]
        assert metrics["total_reward"] == pytest.approx(metrics["expert_total_reward"], rel=1e-9)
        gaps[levels["source_vehicle"]] = metrics["gap_to_dp_pct"]
    assert set(gaps) == {"paper", SUV} and all(g is not None and g > -0.5 for g in gaps.values())
    assert str(reg.get_trials(states=(TrialState.COMPLETE,))[0].user_attrs[REGISTRY_RUN_ID])
    written = json.loads((tmp_path / "results" / "claims.json").read_text())
    statements = [c["statement"] for c in written["claims"]]
    assert all(any(s.startswith(c.statement) for s in statements) for c in spec.definition.claims)
