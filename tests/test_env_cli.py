"""``workbench env rollout``: metrics output, trajectory file, policy parsing."""

from __future__ import annotations

import json
from pathlib import Path

import polars as pl
import pytest
from typer.testing import CliRunner

from workbench.cli import app
from workbench.data.vehicles import vehicles_dir
from workbench.paths import maps_dir

runner = CliRunner()


@pytest.mark.realdata
def test_rollout_json_and_trajectory(tmp_path: Path) -> None:
    out = tmp_path / "traj.parquet"
    result = runner.invoke(
        app, ["env", "rollout", "--cycle", "udds", "--policy", "constant:0", "--json", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    payload = json.loads(result.output)
    df = pl.read_parquet(out)
    assert payload["duration_s"] == df.height == 1370
    assert payload["fuel_g"] == pytest.approx(df["fuel_g"].sum())
    assert payload["final_soc"] == pytest.approx(df["soc_next"][-1])
    assert payload["distance_km"] == pytest.approx(11.99, abs=0.01)
    assert sum(payload["binding_constraints"].values()) == 1370


@pytest.mark.parametrize(
    ("policy", "message"),
    [("constant:abc", "needs a torque"), ("greedy", "unknown policy"), ("constant:-1", "must lie")],
)
def test_bad_policy(policy: str, message: str) -> None:
    result = runner.invoke(app, ["env", "rollout", "--cycle", "udds", "--policy", policy])
    assert result.exit_code == 2
    assert message in result.output


def test_constant_torque_range_is_the_vehicles_action_range(tmp_path: Path) -> None:
    text = (
        (vehicles_dir() / "paper.toml")
        .read_text()
        .replace("action_max_torque_nm = 115.0", "action_max_torque_nm = 100.0")
    )
    path = tmp_path / "low.toml"
    path.write_text(text.replace('folder = "../maps"', f'folder = "{maps_dir()}"'))
    args = ["env", "rollout", "--cycle", "udds", "--policy", "constant:110", "--set", f"env.vehicle={path}"]
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "must lie in [0, 100] Nm" in result.output
