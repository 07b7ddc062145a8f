"""The cross_vehicle study end to end with real PPO agents on temporary stores (an Optuna journal, an
MLflow SQLite store): each expert trains on its source vehicle, each student on its target vehicle, and
cells with another source vehicle use another expert. The committed definition is shrunk as in
tests/test_studies_e2e.py (tiny networks, 256 expert steps, one student episode, one target cycle)."""

from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path

import mlflow
import pytest
from optuna.trial import TrialState
from test_studies_e2e import temp_spec

from workbench.agents.training import _check_same_setup
from workbench.config import ConfigError, EnvConfig, load_config, to_dict
from workbench.data.vehicles import load_powertrain, vehicle_hash, vehicle_identity, vehicles_dir
from workbench.envs._kernel import action_max_torque_nm, engine_torque_from_action
from workbench.envs.hev import HybridEnergyEnv
from workbench.figures.build import build_study
from workbench.figures.tracked import load_study
from workbench.studies import RunSpec, load_definition, run, runner
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies.definition import Profile, Profiles, cells, parse_definition, vehicle_source
from workbench.studies.trials import cell_work
from workbench.studies.trials import with_vehicle as replace_vehicle
from workbench.tags import REGISTRY_RUN_ID, VEHICLE_HASH

SUV = "fastsim-2016-toyota-highlander-hybrid"
TINY = ("ppo.net_arch=8,8", "ppo.n_steps=64", "ppo.batch_size=64", "ppo.n_epochs=2", "ppo.n_envs=2")


def _tiny(tmp_path: Path) -> RunSpec:
    defn = load_definition("cross_vehicle")
    quick = Profile(seeds=1, expert_steps=256, student_episodes=1)
    design = dataclasses.replace(
        defn.design, target=("TDC2",), source_vehicle=("paper", SUV), target_vehicle=(SUV,)
    )
    defn = dataclasses.replace(defn, profiles=Profiles(quick=quick, paper=defn.profiles.paper), design=design)
    return temp_spec(defn, tmp_path, "xv", *TINY)


@pytest.mark.realdata  # the vehicles' maps
def test_committed_grid_pairs_every_source_with_every_target_and_one_scratch_cell() -> None:
    defn = load_definition("cross_vehicle")
    grid = cells(defn, defn.profile("quick"))
    experts = [c for c in grid if c.params["init"] == "expert"]
    scratch = [c for c in grid if c.params["init"] == "scratch"]
    design = defn.design
    assert len(experts) == len(design.source_vehicle) * len(design.target_vehicle) * len(design.target)
    assert len(scratch) == len(design.target_vehicle) * len(design.target)  # no copy per source vehicle
    assert all("source_vehicle" not in c.params for c in scratch)


@pytest.mark.realdata  # the pool's splits
def test_expert_keys_follow_the_source_vehicle_content(tmp_path: Path) -> None:
    """One expert key per source vehicle, shared by the target vehicles; a vehicle file's content enters
    the key: two files at one path, one with another mass, give two keys. The paper vehicle's committed
    content stays out of its keys (they predate the hash)."""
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
    assert len({next(iter(k)) for k in by_source.values()}) == len(defn.design.source_vehicle)

    text = (
        (vehicles_dir() / f"{SUV}.toml").read_text().replace('folder = "', f'folder = "{vehicles_dir()}/', 1)
    )
    car = tmp_path / "car.toml"
    keys = []
    for mass in ("2403.9620349013", "2500.0"):
        car.write_text(text.replace("mass_kg = 2403.9620349013", f"mass_kg = {mass}", 1))
        os.utime(car, ns=(time.time_ns(), time.time_ns() + len(keys)))  # a new modification time
        keys.append(ex.config_key(replace_vehicle(cfg, str(car)), "d", "u", {}))
    assert keys[0] != keys[1]
    assert vehicle_identity("paper") == {} and vehicle_identity(SUV) == {"vehicle_hash": vehicle_hash(SUV)}


@pytest.mark.slow
@pytest.mark.realdata  # trains on real pool cycles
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
    assert data.levels == ("from paper", "from Highlander", "PPO without TL")
    assert data.env is not None and data.env.vehicle == SUV
    assert ("dp", data.targets[0]) in data.baselines  # the study's DP run on the SUV, found by its env
    pages = build_study(client, "cross_vehicle", "quick", tmp_path / "dash", png=False)
    assert pages and all(p.html_path.exists() for p in pages)
    assert (tmp_path / "dash" / f"cross_vehicle-{SUV}-quick" / "index.html").exists()


def _grid(**design: object) -> dict[str, object]:
    profile = {"seeds": 1, "expert_steps": 64, "student_episodes": 1}
    return {
        "name": "t",
        "design": {"init": ["expert", "scratch"], **design},
        "profiles": {"quick": profile, "paper": profile},
    }


def test_vehicle_design_keys_are_checked() -> None:
    with pytest.raises(ConfigError, match=r"source_vehicle and design.target_vehicle go together"):
        parse_definition(_grid(source_vehicle=["paper"]), "t")
    with pytest.raises(ConfigError, match=r"t: design.target_vehicle 'no-such-car': .*unknown vehicle"):
        parse_definition(_grid(source_vehicle=["paper"], target_vehicle=["no-such-car"]), "t")
    claim = {
        "statement": "x",
        "metric": "total_reward",
        "factor": "vehicle_source",
        "levels": ["same", "other"],
    }
    with pytest.raises(ConfigError, match=r"claims\[0\]\.factor 'vehicle_source' is not a design key"):
        parse_definition({**_grid(), "claims": [claim]}, "t")
    ok = parse_definition({**_grid(source_vehicle=["paper"], target_vehicle=["paper"]), "claims": [claim]})
    assert ok.claim_factors()[-1] == "vehicle_source"
    bad = {**claim, "levels": ["same", "elsewhere"]}
    with pytest.raises(ConfigError, match=r"claims\[0\]\.levels"):
        parse_definition({**_grid(source_vehicle=["paper"], target_vehicle=["paper"]), "claims": [bad]}, "t")


def test_vehicle_source_of_a_cell() -> None:
    assert vehicle_source({"init": "expert", "source_vehicle": "a", "target_vehicle": "a"}) == "same"
    assert vehicle_source({"init": "expert", "source_vehicle": "a", "target_vehicle": "b"}) == "other"
    assert vehicle_source({"init": "scratch", "target_vehicle": "b"}) == "scratch"
    assert vehicle_source({"init": "expert", "n_source": 20}) is None  # a study without vehicles


def test_zero_shot_and_transfer_refuse_other_env_fields_across_vehicles() -> None:
    """Only env.vehicle may differ between expert and student (other_vehicle); any other env field is
    still an error naming it."""
    cfg = load_config(None, ["env.vehicle=paper"])
    spec = {"ppo": to_dict(cfg.ppo), "env": {**to_dict(cfg.env), "vehicle": SUV}, "agent": to_dict(cfg.agent)}
    with pytest.raises(ValueError, match=r"env.vehicle: expert '" + SUV):
        _check_same_setup(cfg, spec, "r")
    _check_same_setup(cfg, spec, "r", other_vehicle=True)
    spec["env"]["soc_ref"] = 0.5
    with pytest.raises(ValueError, match=r"env.soc_ref: expert 0.5"):
        _check_same_setup(cfg, spec, "r", other_vehicle=True)


@pytest.mark.realdata  # the vehicles' maps
def test_one_action_asks_each_vehicle_for_the_same_share_of_its_own_torque() -> None:
    """What a transferred policy's action means on the student's env: eq. (8) over that vehicle's own
    [0, action_max_torque_nm] (115 Nm on the paper vehicle, 347 Nm on the SUV)."""
    for vehicle in ("paper", SUV):
        env = HybridEnergyEnv(config=EnvConfig(vehicle=vehicle))
        top_nm = load_powertrain(vehicle).params.engine.action_max_torque_nm
        env.reset(seed=0)
        assert env.action_space.low[0] == -1.0 and env.action_space.high[0] == 1.0
        for action, share in ((1.0, 1.0), (0.0, 0.5), (-1.0, 0.0)):
            requested = engine_torque_from_action(action, env.config, action_max_torque_nm(env.config))
            assert requested == pytest.approx(share * top_nm, rel=1e-12)


@pytest.mark.slow
@pytest.mark.realdata
def test_vectorised_groups_train_each_vehicle_apart(tmp_path: Path) -> None:
    """With the vectorised trainer (the paper profile's) a group trains on one vehicle: the two source
    vehicles' experts are two groups, each expert on its own vehicle, the students on the target's."""
    base = _tiny(tmp_path)
    spec = dataclasses.replace(
        base,
        definition=dataclasses.replace(
            base.definition, design=dataclasses.replace(base.definition.design, init=("expert",))
        ),
        overrides=(*base.overrides, "ppo.trainer=vectorised"),
    )
    report = run(spec, workers=1, progress=False, summarize=False)
    assert report.complete and report.progress.failed == 0, runner.trials_table(runner.load_study(spec))
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    experts = set()
    for t in runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,)):
        info, levels = t.user_attrs[runner.INFO], t.user_attrs[runner.CELL]["levels"]
        expert = client.get_run(info["expert_run_id"])
        assert expert.data.params["cfg.env.vehicle"] == levels["source_vehicle"]
        assert expert.data.tags[VEHICLE_HASH] == vehicle_hash(levels["source_vehicle"])
        assert expert.data.tags["workbench.trainer"] == "vectorised"
        student = client.get_run(info["student_run_id"])
        assert student.data.tags[VEHICLE_HASH] == vehicle_hash(SUV)
        experts.add(expert.info.run_id)
    assert len(experts) == 2
