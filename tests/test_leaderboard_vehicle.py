"""``workbench leaderboard --vehicle``: every strategy's study runs on the given vehicle (experts,
students, baselines, DP yardstick and held-out rollouts all read the study's config), under a study name
of its own, and the board's JSON records the vehicle's name and content hash."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from test_leaderboard import TINY, _tiny_board_file
from typer.testing import CliRunner

from workbench.baselines.dp import cache_key
from workbench.cli import app
from workbench.config import ConfigError
from workbench.data import load_cycle
from workbench.data.vehicles import vehicle_hash, vehicles_dir
from workbench.studies.baselines import GRID, OBJECTIVE
from workbench.studies.board_spec import checked_specs, load_leaderboard
from workbench.studies.definition import cells, resolve_target, study_pool
from workbench.studies.trials import cell_work

pytestmark = pytest.mark.realdata  # the pool, its cycles and the held-out list

SUV = "fastsim-2016-toyota-highlander-hybrid"


def test_every_strategy_gets_the_vehicle_and_a_study_of_its_own() -> None:
    board = load_leaderboard().for_profile("quick")
    own = checked_specs(board, "quick", None, (), None)
    on_suv = checked_specs(board, "quick", None, (), None, vehicle=SUV)
    assert {s.config().env.vehicle for s in own} == {"paper"}
    for base, spec in zip(own, on_suv, strict=True):
        cfg = spec.config()
        assert cfg.env.vehicle == SUV  # what the experts, students, baselines and held-out rollouts read
        assert spec.name == f"{base.definition.name}-{SUV}-{vehicle_hash(SUV)[:8]}-quick"
        assert spec.config_hash() != base.config_hash()
        cell = cells(spec.definition, spec.budget)[0]
        work = cell_work(spec, cfg, cell)
        assert work.expert_cfg.env.vehicle == SUV and work.student_cfg.env.vehicle == SUV
        assert work.expert_key != cell_work(base, base.config(), cell).expert_key
        pool = study_pool(cfg)
        cycle = load_cycle(resolve_target(pool, "TDC1"), cfg.data.dataset)
        assert cache_key(cycle, cfg.env, GRID, OBJECTIVE) != cache_key(
            cycle, base.config().env, GRID, OBJECTIVE
        )
    # the strategies' own vehicle named explicitly: the same studies as without --vehicle
    assert [s.name for s in checked_specs(board, "quick", None, (), None, vehicle="paper")] == [
        s.name for s in own
    ]
    with pytest.raises(ConfigError, match="--vehicle 'no-such-car'"):
        checked_specs(board, "quick", None, (), None, vehicle="no-such-car")


def test_leaderboard_vehicle_from_a_path_is_recorded_in_the_json(tmp_path: Path) -> None:
    """Read-only (``--no-train``): nothing trains; the JSON names the vehicle file's name and hash."""
    car = tmp_path / "my-suv.toml"
    text = (vehicles_dir() / f"{SUV}.toml").read_text()
    car.write_text(text.replace('folder = "', f'folder = "{vehicles_dir()}/', 1))
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    opts = [
        "leaderboard",
        "--profile",
        "quick",
        "--file",
        str(_tiny_board_file(tmp_path)),
        "--storage",
        str(tmp_path / "journal.log"),
        "--no-page",
        "--no-train",
        "--json",
        "--vehicle",
        str(car),
        *(x for s in (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=lb") for x in ("--set", s)),
    ]
    result = CliRunner().invoke(app, opts)
    assert result.exit_code == 0, result.output
    vehicle = json.loads(result.stdout)["vehicle"]
    assert vehicle["name"] == SUV and vehicle["file"] == str(car)
    assert vehicle["content_hash"] == vehicle_hash(SUV) == vehicle_hash(car)
