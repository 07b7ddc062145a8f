"""``workbench baseline``: --json, --out trajectories, errors, and `all` logging to a real MLflow store."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from workbench.baselines import dp as dp_module
from workbench.baselines.yardstick import yardstick
from workbench.cli import app
from workbench.config import load_config
from workbench.data.vehicles import vehicle_hash
from workbench.tags import VEHICLE_HASH

pytestmark = pytest.mark.realdata

runner = CliRunner()
COARSE = ["--soc-step", "0.005", "--torque-step", "5"]


@pytest.fixture(autouse=True)
def _dp_cache_in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path / "dp-cache")


def test_dp_json_reports_the_shared_metrics() -> None:
    result = runner.invoke(app, ["baseline", "dp", "--cycle", "us06", "--json", *COARSE])
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    assert payload["baseline"] == "dp" and payload["cycle_id"] == "us06" and payload["objective"] == "reward"
    m = payload["metrics"]
    for key in ("total_reward", "fuel_g", "fuel_l_per_100km", "soc_corrected_fuel_l_per_100km", "final_soc"):
        assert isinstance(m[key], float)
    assert m["reward_gap_to_dp_pct"] == 0.0  # the eq. (7) DP is its own reward reference
    # Its fuel gap is to the yardstick at its own final SOC (tests/test_baselines_yardstick.py checks the
    # yardstick's properties at the default grid).
    assert m["yardstick_final_soc"] <= m["final_soc"] < m["yardstick_final_soc"] + 0.005
    assert m["gap_to_dp_pct"] == pytest.approx((m["fuel_g"] / m["yardstick_fuel_g"] - 1.0) * 100)
    assert payload["details"]["replayed_cost"] == pytest.approx(-m["total_reward"])
    assert payload["grid"] == {"soc_step": 0.005, "torque_step_nm": 5.0}


def test_aecms_writes_its_trajectory_and_its_gap_to_dp(tmp_path: Path) -> None:
    out = tmp_path / "aecms.parquet"
    result = runner.invoke(
        app,
        ["baseline", "aecms", "--cycle", "us06", "--objective", "fuel", "--json", "--out", str(out), *COARSE],
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)
    traj = pl.read_parquet(out)
    assert traj.height == 601 and {"soc", "engine_torque_nm", "reward", "fuel_g"} <= set(traj.columns)
    assert payload["metrics"]["fuel_g"] == pytest.approx(float(traj["fuel_g"].sum()))
    # The fuel gap refers to the yardstick at A-ECMS's own final SOC on the same grid, the reward gap to
    # the eq. (7) DP: two DP entries, solved once and cached.
    assert len(list((tmp_path / "dp-cache").glob("*.json"))) == 2
    m, grid = payload["metrics"], dp_module.DpGrid(0.005, 5.0)
    ys = yardstick("us06", load_config(), 0.65, m["final_soc"], grid)
    assert ys.final_soc_bin <= m["final_soc"] < ys.final_soc_bin + grid.soc_step
    assert m["yardstick_fuel_g"] == ys.fuel_g
    assert m["gap_to_dp_pct"] == pytest.approx((m["fuel_g"] / ys.fuel_g - 1.0) * 100)
    assert m["soc_corrected_fuel_g"] == pytest.approx(
        m["fuel_g"] + ys.charge_value_g_per_soc * (0.65 - m["final_soc"])
    )
    eq7 = dp_module.dp_reference("us06", load_config(), "reward", grid)
    assert m["dp_total_reward"] == eq7["total_reward"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["baseline", "ecms", "--cycle", "us06", "--objective", "cost"], "unknown objective 'cost'"),
        (["baseline", "rule", "--cycle", "no-such-cycle"], "no-such-cycle"),
        (["baseline", "dp", "--cycle", "us06", "--soc-step", "0"], "soc_step"),
        (["baseline", "all", "--baselines", "dp,ppo", "--no-log"], "ppo"),
    ],
)
def test_errors_name_the_bad_value(args: list[str], message: str) -> None:
    result = runner.invoke(app, args)
    assert result.exit_code != 0
    assert message in result.output


def test_all_logs_every_baseline_and_cycle_to_mlflow(tmp_path: Path) -> None:
    from mlflow import MlflowClient

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    result = runner.invoke(
        app,
        [
            "baseline",
            "all",
            "--cycles",
            "us06",
            "--baselines",
            "dp,rule",
            "--json",
            *COARSE,
            "--set",
            f"tracking.mlflow_uri={uri}",
            "--set",
            "tracking.experiment=baselines-test",
        ],
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.stdout)  # MLflow's store set-up logs to stderr
    assert [(r["cycle"], r["baseline"]) for r in payload["runs"]] == [("us06", "dp"), ("us06", "rule")]
    client = MlflowClient(uri)
    exp = client.get_experiment_by_name("baselines-test")
    assert exp is not None
    runs = client.search_runs([exp.experiment_id], "tags.`workbench.role` = 'baseline'")
    assert sorted(r.data.tags["workbench.baseline"] for r in runs) == ["dp", "rule"]
    for run in runs:
        tags, metrics, params = run.data.tags, run.data.metrics, run.data.params
        assert tags["workbench.cycle"] == "us06" and tags["workbench.objective"] == "reward"
        assert run.info.status == "FINISHED"
        for key in (
            "total_reward",
            "fuel_l_per_100km",
            "soc_corrected_fuel_l_per_100km",
            "final_soc",
            "gap_to_dp_pct",
            "reward_gap_to_dp_pct",
        ):
            assert key in metrics
        assert (
            params["grid.soc_step"] == "0.005"
            and "git_sha" in params
            and params["data_hash"].startswith("cert:")
        )
        assert run.data.tags[VEHICLE_HASH] == vehicle_hash("paper")
        artifacts = [a.path for a in client.list_artifacts(run.info.run_id, "trajectories")]
        assert artifacts == ["trajectories/us06.parquet"]
        local = client.download_artifacts(run.info.run_id, "trajectories/us06.parquet", str(tmp_path))
        assert pl.read_parquet(local)["reward"].sum() == pytest.approx(metrics["total_reward"])
    rule = next(r for r in runs if r.data.tags["workbench.baseline"] == "rule")
    assert rule.data.metrics["reward_gap_to_dp_pct"] > 0.0
