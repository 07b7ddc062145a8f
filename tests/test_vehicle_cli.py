"""``workbench vehicle list / show / check / import-fastsim`` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from workbench.cli import app
from workbench.data.vehicles import list_vehicles, vehicle_hash, vehicles_dir
from workbench.paths import maps_dir

runner = CliRunner()


def test_list_shows_every_committed_vehicle_with_its_hash() -> None:
    result = runner.invoke(app, ["vehicle", "list", "--json"])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)
    assert [r["name"] for r in rows] == list_vehicles()
    assert {r["name"]: r["hash"] for r in rows}["paper"] == vehicle_hash("paper")
    masses = [r["mass_kg"] for r in rows]
    assert min(masses) < 1400.0 and max(masses) > 2300.0  # the files span a small car to an SUV


def test_show_gives_every_field_with_the_file() -> None:
    result = runner.invoke(app, ["vehicle", "show", "prius-nhw20", "--json"])
    assert result.exit_code == 0, result.output
    record = json.loads(result.output)
    assert record["vehicle"]["final_drive_ratio"] == 4.113
    assert record["battery"]["open_circuit_voltage_v"] == 201.6
    assert record["file"] == str(vehicles_dir() / "prius-nhw20.toml")


def test_check_passes_the_committed_files_and_fails_a_bad_one(tmp_path: Path) -> None:
    result = runner.invoke(app, ["vehicle", "check"])
    assert result.exit_code == 0, result.output
    assert result.output.count("ok  ") == len(list_vehicles())
    bad = tmp_path / "bad.toml"
    text = (
        (vehicles_dir() / "paper.toml").read_text().replace('folder = "../maps"', f'folder = "{maps_dir()}"')
    )
    bad.write_text(text.replace("mass_kg = 1325.0", "mass_kg = -1.0"))
    result = runner.invoke(app, ["vehicle", "check", "paper", str(bad)])
    assert result.exit_code == 1
    assert "ok  paper" in result.output
    assert f"BAD {bad}: vehicle.mass_kg = -1.0: must be > 0" in result.output


def test_import_fastsim_writes_a_checked_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import hashlib
    import zipfile

    from workbench.data import fetch as fetch_mod
    from workbench.data.fastsim_vehicles import VEHDB_PREFIX

    wheel = tmp_path / "fastsim.whl"
    with zipfile.ZipFile(wheel, "w") as zf:
        fixture = Path(__file__).parent / "fixtures" / "fastsim" / "2022_TOYOTA_Yaris_Hybrid_Mid.csv"
        zf.write(fixture, VEHDB_PREFIX + fixture.name)
    monkeypatch.setattr(fetch_mod, "WHEEL_SHA256", hashlib.sha256(wheel.read_bytes()).hexdigest())
    out = tmp_path / "vehicles"
    result = runner.invoke(
        app, ["vehicle", "import-fastsim", "yaris", "--wheel", str(wheel), "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    path = out / "fastsim-2022-toyota-yaris-hybrid-mid.toml"
    assert f"wrote {path} (checked, hash {vehicle_hash(path)})" in result.output.replace("\n", "")
    result = runner.invoke(
        app, ["vehicle", "import-fastsim", "prius", "--wheel", str(wheel), "--out", str(out)]
    )
    assert result.exit_code == 1
    assert "'prius' matches none of the wheel's hybrids" in result.output


def test_the_vehicles_snapshot_is_checked_and_rendered(tmp_path: Path) -> None:
    """The committed snapshot loads and renders its page; a snapshot without vehicle hashes is refused."""
    from workbench.studies.published import SnapshotError, load_snapshot, published_dir
    from workbench.studies.vehicle_page import render_vehicles

    snap = load_snapshot(published_dir() / "vehicles.json")
    assert set(snap["provenance"]["vehicle_hashes"]) == {v["vehicle"] for v in snap["vehicles"]}
    page = render_vehicles(snap, "vehicles.json")
    assert all(f"`{h}`" in page for h in snap["provenance"]["vehicle_hashes"].values())
    del snap["provenance"]["vehicle_hashes"]
    bad = tmp_path / "vehicles.json"
    bad.write_text(json.dumps(snap))
    with pytest.raises(SnapshotError, match=rf"{bad}: provenance needs 'vehicle_hashes'"):
        load_snapshot(bad)
