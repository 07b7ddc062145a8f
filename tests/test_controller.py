"""The exported controller (onnxruntime, no torch): closed loop on every board cycle, safe at its inputs.

Tolerances: actions within 1e-5 of SB3's ``predict(deterministic=True)`` (float32 normalisation in the
graph against the env's float64); metrics within 1e-6 relative (and 1e-6 absolute) of the SB3 model's
rollout (the action differences move SOC and fuel by about 1e-8 relative over a cycle).
"""

from __future__ import annotations

import json
import logging
import math
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import polars as pl
import pytest
from onnx import TensorProto, helper
from test_agents_train import creep_cycle, tiny_config
from typer.testing import CliRunner

from workbench import agents
from workbench.agents.export import export_run
from workbench.cli import app
from workbench.config import EnvConfig, WorkbenchConfig
from workbench.controller import Decision, OnnxController, engine_torque_nm, run_cycle
from workbench.controller.spec import POLICY_FILE, action_map_record, normalise
from workbench.data import load_cycle, load_pool
from workbench.data.vehicles import load_powertrain
from workbench.envs import action_to_engine_torque_nm, rollout
from workbench.metrics import summarize
from workbench.studies.board_spec import board_cycles, load_leaderboard

ROOT = Path(__file__).resolve().parents[1]
REL = 1e-6


pytestmark = pytest.mark.usefixtures("dp_cache")


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[WorkbenchConfig, str, Path]:
    """A tiny PPO (128 steps) exported to a folder and logged to its run."""
    store = tmp_path_factory.mktemp("controller")
    cfg = tiny_config(store)
    run_id = agents.train(cfg, [creep_cycle()], seed=0, steps=128).run_id
    folder = store / "ctl"
    export_run(run_id, cfg, out=folder)
    return cfg, run_id, folder


def _board_cycle_ids() -> list[str]:
    """Every cycle the paper board evaluates: the targets (as pool ids), held-out and certification."""
    targets = dict(zip(("TDC1", "TDC2"), load_pool().targets, strict=True))
    return [targets.get(c, c) for c, _ in board_cycles(load_leaderboard(), "paper")]


def test_the_controller_acts_and_scores_as_the_sb3_model_on_every_board_cycle(
    exported: tuple[WorkbenchConfig, str, Path],
) -> None:
    """Per cycle: the controller's actions against ``predict`` on the same observations, and the
    summarised metrics against the SB3 model's own rollout (``evaluate``'s policy). The reference gaps
    are functions of these (final SOC, fuel), checked end to end in the CLI test."""
    cfg, run_id, folder = exported
    controller = OnnxController(folder)
    model = agents.load_model(run_id, cfg)
    battery = load_powertrain(controller.spec.env.vehicle).params.battery
    ids = _board_cycle_ids()
    assert len(ids) == 16
    for cycle_id in ids:
        cycle = load_cycle(cycle_id)
        run = run_cycle(controller, cycle, with_metrics=False)
        expected, _ = model.predict(normalise(run.observations, controller.spec.features), deterministic=True)
        diff = float(np.max(np.abs(np.asarray(expected, dtype=np.float64).ravel() - run.actions)))
        assert diff <= 1e-5, f"{cycle_id}: max |ONNX - predict| = {diff}"
        sb3 = rollout(
            cycle, lambda obs, t: model.predict(obs, deterministic=True)[0], config=controller.spec.env
        )
        ours = summarize(run.trajectory, battery.capacity_ah, battery.open_circuit_voltage_v).to_dict()
        theirs = summarize(sb3, battery.capacity_ah, battery.open_circuit_voltage_v).to_dict()
        for key, value in theirs.items():
            assert math.isclose(ours[key], value, rel_tol=REL, abs_tol=1e-6), (
                cycle_id,
                key,
                ours[key],
                value,
            )


def test_controller_run_cli_imports_no_torch_and_matches_evaluate(
    exported: tuple[WorkbenchConfig, str, Path], tmp_path: Path
) -> None:
    """``workbench controller run`` in a fresh interpreter, the model loaded from the run's artifacts:
    neither torch nor stable-baselines3 is imported, the metrics are ``evaluate``'s within 1e-6
    relative, the trajectory file has ``evaluate``'s columns."""
    cfg, run_id, _ = exported
    base = [
        "--set",
        f"tracking.mlflow_uri={cfg.tracking.mlflow_uri}",
        "--set",
        "tracking.experiment=agents-test",
    ]
    args = ["controller", "run", "--model", f"runs:/{run_id}/controller", "--cycle", "hwfet", "--json"]
    args += ["--out", str(tmp_path / "sil"), "--log", *base]
    script = (
        "import sys\n"
        "from workbench.cli import app\n"
        f"try:\n    app({args!r})\nexcept SystemExit as exc:\n    assert not exc.code, exc.code\n"
        "heavy = sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules)\n"
        "print('HEAVY=' + ','.join(heavy))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT), "WORKBENCH_ROOT": str(ROOT)}
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, cwd=ROOT)
    assert done.returncode == 0, done.stderr
    out, _, heavy = done.stdout.rpartition("HEAVY=")
    assert heavy.strip() == "", f"controller run imported {heavy.strip()}"
    (sil,) = json.loads(out)
    (evaluated,) = agents.evaluate_cycles(run_id, ["hwfet"], cfg=cfg, log=False)
    assert sil["metrics"].keys() == evaluated.metrics.keys()
    for key, value in evaluated.metrics.items():
        assert math.isclose(sil["metrics"][key], value, rel_tol=REL, abs_tol=1e-6), key
    trajectory = pl.read_parquet(tmp_path / "sil" / "trajectories" / "hwfet.parquet")
    assert (
        trajectory.columns == evaluated.trajectory.columns
        and trajectory.height == evaluated.trajectory.height
    )
    logged = agents.artifacts.tracking_client(cfg).get_run(run_id).data.metrics
    assert math.isclose(logged["controller/hwfet/fuel_g"], evaluated.metrics["fuel_g"], rel_tol=REL)


def test_controller_cli_usage_errors_exit_2(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["controller", "run", "--cycle", "udds"])
    assert res.exit_code == 2 and "--model" in res.output
    res = runner.invoke(app, ["controller", "run", "--model", str(tmp_path), "--cycle", "udds"])
    assert res.exit_code == 2 and "controller.json: no such file" in res.output


# --- safe inputs ------------------------------------------------------------------------------------


@pytest.fixture()
def controller(exported: tuple[WorkbenchConfig, str, Path]) -> OnnxController:
    return OnnxController(exported[2])


def _check(controller: OnnxController, obs: list[float], rule: str, action: float | None) -> float:
    decision = controller.decide(obs)
    assert decision.rule == rule
    assert math.isfinite(decision.engine_torque_nm) and 0.0 <= decision.engine_torque_nm <= 115.0
    if action is not None:
        assert decision.action == action
    assert controller.warnings[rule] == 1
    controller.decide(obs)
    assert controller.warnings[rule] == 2  # counted every time
    return decision.engine_torque_nm


def test_soc_nan_charges_with_the_engine_on_the_operating_line(controller: OnnxController) -> None:
    assert _check(controller, [10.0, 0.0, math.nan], "soc_invalid", 1.0) == 115.0
    controller.warnings.clear()
    assert _check(controller, [10.0, 0.0, math.inf], "soc_invalid", 1.0) == 115.0


def test_soc_below_the_vehicle_bound_charges(controller: OnnxController) -> None:
    assert controller.spec.soc_min == 0.0
    assert _check(controller, [10.0, 0.0, -0.05], "soc_low", 1.0) == 115.0


def test_soc_above_the_vehicle_bound_drives_electric(controller: OnnxController) -> None:
    assert _check(controller, [10.0, 0.0, 1.02], "soc_high", -1.0) == 0.0


@pytest.mark.parametrize("column", [0, 1])
def test_nan_speed_or_acceleration_sustains_the_charge(controller: OnnxController, column: int) -> None:
    name = ("speed_m_per_s", "accel_m_per_s2")[column]
    low, high = [10.0, 0.0, 0.5], [10.0, 0.0, 0.8]
    low[column] = high[column] = math.nan
    assert _check(controller, low, f"{name}_invalid", 1.0) == 115.0  # below soc_ref: charge
    controller.warnings.clear()
    assert _check(controller, high, f"{name}_invalid", -1.0) == 0.0  # above: electric drive


@pytest.mark.parametrize(("column", "value", "bound"), [(0, 60.0, 45.0), (0, -3.0, 0.0), (1, -9.0, -5.0)])
def test_out_of_range_speed_or_acceleration_is_clipped_and_counted(
    controller: OnnxController, column: int, value: float, bound: float
) -> None:
    name = ("speed_m_per_s", "accel_m_per_s2")[column]
    obs, clipped = [20.0, 1.0, 0.6], [20.0, 1.0, 0.6]
    obs[column], clipped[column] = value, bound
    expected = controller.decide(clipped)
    assert not controller.warnings
    decision = controller.decide(obs)
    assert decision.rule == "policy" and decision.action == expected.action
    assert controller.warnings == {f"{name}_out_of_range": 1}


def test_a_non_finite_graph_output_falls_back_and_warns_once(
    exported: tuple[WorkbenchConfig, str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A graph that returns NaN (0 / 0): the controller falls back by SOC and logs the rule once."""
    (tmp_path / "controller.json").write_text((exported[2] / "controller.json").read_text())
    obs = helper.make_tensor_value_info("observation", TensorProto.FLOAT, ["batch", 3])
    action = helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", 1])
    nodes = [
        helper.make_node("Sub", ["observation", "observation"], ["zero"]),
        helper.make_node("Div", ["zero", "zero"], ["nan"]),
        helper.make_node("ReduceSum", ["nan"], ["action"], keepdims=1, axes=[1]),
    ]
    model = helper.make_model(
        helper.make_graph(nodes, "nan", [obs], [action]), opset_imports=[helper.make_opsetid("", 11)]
    )
    onnx.checker.check_model(model)
    onnx.save(model, str(tmp_path / POLICY_FILE))
    broken = OnnxController(tmp_path)
    with caplog.at_level(logging.WARNING, logger="workbench.controller.policy"):
        first = broken.decide([10.0, 0.0, 0.5])
        second = broken.decide([10.0, 0.0, 0.7])
    assert (first.rule, first.action, first.engine_torque_nm) == ("action_invalid", 1.0, 115.0)
    assert (second.action, second.engine_torque_nm) == (-1.0, 0.0)
    assert broken.warnings == {"action_invalid": 2}
    assert sum("action_invalid" in r.getMessage() for r in caplog.records) == 1


def test_a_sensor_fault_in_closed_loop_never_gives_a_nan_torque(
    exported: tuple[WorkbenchConfig, str, Path],
) -> None:
    """NaN speed for 20 s of a cycle: the env runs on, the fallback steps are counted."""
    controller = OnnxController(exported[2])
    decide = controller.decide

    def faulty(obs: np.ndarray[Any, Any]) -> Decision:
        x = np.array(obs, dtype=np.float64)
        if 30 <= len(torques) < 50:
            x[0] = math.nan
        decision = decide(x)
        torques.append(decision.engine_torque_nm)
        return decision

    torques: list[float] = []
    controller.decide = faulty  # type: ignore[method-assign]
    run = run_cycle(controller, creep_cycle())
    assert run.warnings == {"speed_m_per_s_invalid": 20}
    assert (
        all(math.isfinite(t) for t in torques) and run.rules.count("policy") == creep_cycle().duration_s - 20
    )
    assert run.trajectory["soc_next"].is_finite().all()


@pytest.mark.parametrize("env", [EnvConfig(), EnvConfig(action_map="on-off"), EnvConfig(action_map="power")])
def test_the_recorded_action_map_gives_the_env_torque(env: EnvConfig) -> None:
    """controller.json's action map (formula and parameters) against the env's own mapping."""
    record = json.loads(json.dumps(action_map_record(env, load_powertrain(env.vehicle))))
    actions = np.concatenate([np.linspace(-1.2, 1.2, 241), [0.0, record["engine_on_threshold_action"]]])
    expected = action_to_engine_torque_nm(actions, env)
    got = np.array([engine_torque_nm(float(a), record) for a in actions])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-9)


def test_a_bad_controller_json_names_the_file_field_and_value(
    exported: tuple[WorkbenchConfig, str, Path], tmp_path: Path
) -> None:
    good = json.loads((exported[2] / "controller.json").read_text())
    (tmp_path / POLICY_FILE).write_bytes((exported[2] / POLICY_FILE).read_bytes())
    path = tmp_path / "controller.json"
    for change, message in [
        (lambda d: d["action_map"].update(name="cubic"), "action_map.name = 'cubic' is not one of"),
        (lambda d: d["soc_bounds"].pop("soc_min"), "soc_bounds: missing field 'soc_min'"),
        (lambda d: d["observation_features"][1].update(scale="x"), "field 'scale' = 'x' is not of type"),
        (lambda d: d.update(format=7), "field 'format' = 7; this workbench reads format 1"),
    ]:
        data = json.loads(json.dumps(good))
        change(data)
        path.write_text(json.dumps(data))
        with pytest.raises(ValueError, match=message) as info:
            OnnxController(tmp_path)
        assert str(path) in str(info.value)
