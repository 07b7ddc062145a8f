"""``workbench export``: each learner's policy as ``policy.onnx`` + ``controller.json``, real MLflow store.

Round trip: the graph in onnxruntime, fed the raw observations of a closed-loop controller run, acts as
SB3's ``predict(deterministic=True)`` on the env's normalised observations, within 1e-5 (the graph
normalises in float32, the env in float64). Tiny budgets: the networks are untrained but not trivial.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import mlflow.onnx
import numpy as np
import onnx
import pytest
from mlflow.tracking import MlflowClient
from test_agents_train import creep_cycle, tiny_config, urban_cycle
from typer.testing import CliRunner

from workbench import agents
from workbench.agents.export import EXPORT_TOLERANCE, export_run
from workbench.cli import app
from workbench.config import EnvConfig, WorkbenchConfig
from workbench.controller import ARTIFACT_PATH, OnnxController, load_controller, read_spec, run_cycle
from workbench.controller.sil import raw_features
from workbench.controller.spec import normalise, observation_features
from workbench.data.vehicles import load_powertrain, vehicle_hash
from workbench.envs import HybridEnergyEnv, rollout

OFFPOLICY = ("offpolicy.buffer_size=5000", "offpolicy.batch_size=32", "offpolicy.learning_starts=64")
LEARNERS: dict[str, tuple[tuple[str, ...], int]] = {
    "ppo": ((), 128),
    "ppo-vectorised": (("ppo.trainer=vectorised",), 128),
    "dp-clone": (("agent.algo=dp-clone", "clone.epochs=2", "clone.initial_socs=0.65"), 128),
    "sac": (("agent.algo=sac", *OFFPOLICY), 200),
    "td3": (("agent.algo=td3", *OFFPOLICY), 200),
    "td3-vectorised": (("agent.algo=td3", "ppo.trainer=vectorised", *OFFPOLICY), 200),
    "sac-vectorised": (("agent.algo=sac", "ppo.trainer=vectorised", *OFFPOLICY), 200),
    "ppo-band-power-map": (("env.soc_observation=band", "env.action_map=power"), 128),
    "ppo-power-history": (("env.power_history_s=30",), 128),
}


pytestmark = pytest.mark.usefixtures("dp_cache")


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module", params=list(LEARNERS))
def trained(request: pytest.FixtureRequest, store: Path) -> tuple[str, WorkbenchConfig, str]:
    name = str(request.param)
    overrides, steps = LEARNERS[name]
    cfg = tiny_config(store, *overrides)
    result = agents.train(cfg, [creep_cycle()], seed=0, steps=steps)
    assert result.status == "FINISHED", result.failure_reason
    return name, cfg, result.run_id


def test_the_graph_acts_as_predict_in_closed_loop(
    trained: tuple[str, WorkbenchConfig, str], tmp_path: Path
) -> None:
    name, cfg, run_id = trained
    result = export_run(run_id, cfg, out=tmp_path / "ctl", log=False)
    assert result.max_abs_diff <= EXPORT_TOLERANCE
    onnx.checker.check_model(onnx.load(str(tmp_path / "ctl" / "policy.onnx")), full_check=True)
    controller = OnnxController(tmp_path / "ctl")
    model = agents.load_model(run_id, cfg)
    run = run_cycle(controller, urban_cycle())
    expected, _ = model.predict(normalise(run.observations, controller.spec.features), deterministic=True)
    diff = np.abs(np.asarray(expected, dtype=np.float64).ravel() - run.actions)
    assert diff.max() <= 1e-5, f"{name}: max |ONNX - predict| = {diff.max()}"
    assert set(run.rules) == {"policy"} and not run.warnings
    # the SB3 model through the same env: the same trajectory within the float32 tolerance
    trained_env = agents.run_config(run_id, cfg).env
    sb3 = rollout(urban_cycle(), lambda obs, t: model.predict(obs, deterministic=True)[0], config=trained_env)
    assert np.allclose(run.trajectory["soc_next"].to_numpy(), sb3["soc_next"].to_numpy(), atol=1e-6)
    assert math.isclose(run.metrics["fuel_g"], float(sb3["fuel_g"].sum()), rel_tol=1e-6, abs_tol=1e-6)


def test_controller_json_records_the_vehicle_features_and_provenance(
    trained: tuple[str, WorkbenchConfig, str], tmp_path: Path
) -> None:
    _, cfg, run_id = trained
    export_run(run_id, cfg, out=tmp_path, log=False)
    spec = read_spec(tmp_path)
    env = agents.run_config(run_id, cfg).env
    pt = load_powertrain(env.vehicle)
    params = MlflowClient(cfg.tracking.mlflow_uri).get_run(run_id).data.params
    assert spec.source_run_id == run_id and spec.learner == cfg.agent.algo
    assert spec.vehicle == {"name": pt.name, "content_hash": vehicle_hash(pt)}
    history = [("wheel_power_mean_kw", "kW")] if env.power_history_s > 0 else []
    expected = [("speed_m_per_s", "m/s"), ("accel_m_per_s2", "m/s^2"), ("soc", "1"), *history]
    assert [(f.name, f.unit) for f in spec.features] == expected
    assert (spec.soc_min, spec.soc_max) == (pt.params.battery.soc_min, pt.params.battery.soc_max)
    assert spec.provenance["data_hash"] == params["data_hash"]
    assert spec.provenance["source_git_sha"] == params["git_sha"]
    assert spec.action_map["name"] == env.action_map
    threshold = {"linear": -1.0, "on-off": 0.0}.get(env.action_map)
    if threshold is not None:
        assert spec.action_map["engine_on_threshold_action"] == threshold
    else:
        assert -1.0 < spec.action_map["engine_on_threshold_action"] < 0.0


def test_the_exported_files_are_logged_to_the_run_and_reload_from_it(store: Path, tmp_path: Path) -> None:
    cfg = tiny_config(store)
    run_id = agents.train(cfg, [creep_cycle()], seed=1, steps=128).run_id
    result = export_run(run_id, cfg, out=tmp_path / "local")
    assert result.artifact_uri == f"runs:/{run_id}/{ARTIFACT_PATH}"
    listed = {a.path for a in MlflowClient(cfg.tracking.mlflow_uri).list_artifacts(run_id, ARTIFACT_PATH)}
    assert {f"{ARTIFACT_PATH}/policy.onnx", f"{ARTIFACT_PATH}/controller.json"} <= listed
    reloaded = load_controller(result.artifact_uri, cfg)
    assert reloaded.folder != tmp_path / "local"
    assert json.loads((reloaded.folder / "controller.json").read_text()) == json.loads(
        (tmp_path / "local" / "controller.json").read_text()
    )
    raw = np.array([[10.0, 0.5, 0.6], [0.0, -1.0, 0.3]], dtype=np.float32)
    local = OnnxController(tmp_path / "local")
    np.testing.assert_array_equal(reloaded.policy_action(raw), local.policy_action(raw))
    # the MLflow ONNX flavour of the same graph
    flavour = mlflow.onnx.load_model(f"runs:/{run_id}/{ARTIFACT_PATH}/mlflow_onnx")
    assert flavour.graph.input[0].name == "observation"
    assert onnx.load(str(tmp_path / "local" / "policy.onnx")).graph == flavour.graph


def test_cli_export_end_to_end_and_its_usage_errors(store: Path, tmp_path: Path) -> None:
    cfg = tiny_config(store)
    run_id = agents.train(cfg, [creep_cycle()], seed=2, steps=128).run_id
    base = [
        "--set",
        f"tracking.mlflow_uri={cfg.tracking.mlflow_uri}",
        "--set",
        "tracking.experiment=agents-test",
    ]
    out = tmp_path / "cli"
    runner = CliRunner()
    res = runner.invoke(app, ["export", "--run", run_id, "--out", str(out), "--json", *base])
    assert res.exit_code == 0, res.output
    payload = json.loads(res.output)
    assert payload["artifact_uri"] == f"runs:/{run_id}/controller" and payload["max_abs_diff"] <= 1e-5
    assert (out / "policy.onnx").is_file() and (out / "controller.json").is_file()
    bad = runner.invoke(app, ["export", "--run", run_id, "--format", "tflite", *base])
    assert bad.exit_code == 2 and "--format must be one of onnx" in bad.output
    missing = runner.invoke(app, ["export", "--run", "0" * 32, "--no-log", *base])
    assert missing.exit_code == 2 and "has no model/model.zip" in missing.output


@pytest.mark.parametrize(
    "env",
    [
        EnvConfig(),
        EnvConfig(soc_observation="band"),
        EnvConfig(vehicle="prius-nhw20", soc_observation="band", power_history_s=10, initial_soc=0.6),
    ],
    ids=["unit", "band", "prius-band-history"],
)
def test_the_features_normalise_as_the_env_observes(env: EnvConfig) -> None:
    """The graph's normalisation constants reproduce the env's observation from the raw features, for
    each SOC option and the power history (float64, then float32: the same arithmetic)."""
    hev = HybridEnergyEnv(urban_cycle(), config=env)
    features = observation_features(env, hev.powertrain)
    at = raw_features(hev, [f.name for f in features])
    obs, _ = hev.reset()
    done, t = False, 0
    while not done:
        np.testing.assert_array_equal(normalise(at(t), features), obs)
        obs, _, done, _, _ = hev.step(np.array([0.3 * math.sin(t / 7.0)], dtype=np.float32))
        t += 1
    assert len(features) == (4 if env.power_history_s else 3)
