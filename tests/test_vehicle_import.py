"""``import-fastsim`` on a small wheel of FASTSim's own vehicle files: valid files with the source values,
the committed imports reproduced, the sha256 pin and unknown names refused."""

from __future__ import annotations

import hashlib
import os
import zipfile
from pathlib import Path

import pytest

from workbench.data import fetch as fetch_mod
from workbench.data.errors import DataError
from workbench.data.fastsim_vehicles import (
    DB_MEMBER,
    VEHDB_PREFIX,
    battery_rule,
    import_hybrid,
    read_hybrids,
)
from workbench.data.vehicles import check_vehicle, read_vehicle, vehicles_dir
from workbench.paths import maps_dir

FIXTURES = Path(__file__).parent / "fixtures" / "fastsim"
PINNED_SHA256 = fetch_mod.WHEEL_SHA256  # the real wheel's, recorded in the committed imports
WHEEL_NAME = "fastsim-2.1.5-cp311-cp311-manylinux_2_17_x86_64.manylinux2014_x86_64.whl"
IMPORTED = {
    "prius two": "fastsim-2016-toyota-prius-two-fwd",
    "yaris hybrid": "fastsim-2022-toyota-yaris-hybrid-mid",
    "highlander hybrid": "fastsim-2016-toyota-highlander-hybrid",
}


@pytest.fixture
def wheel(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A wheel holding the fixture files at the real members' paths, pinned as the wheel to trust."""
    path = tmp_path / WHEEL_NAME
    with zipfile.ZipFile(path, "w") as zf:
        zf.write(FIXTURES / "FASTSim_py_veh_db.csv", DB_MEMBER)
        for name in ("2016_TOYOTA_Prius_Two.csv", "2022_TOYOTA_Yaris_Hybrid_Mid.csv"):
            zf.write(FIXTURES / name, VEHDB_PREFIX + name)
    monkeypatch.setattr(fetch_mod, "WHEEL_SHA256", hashlib.sha256(path.read_bytes()).hexdigest())
    return path


def test_standalone_files_win_and_every_hybrid_is_listed(wheel: Path) -> None:
    hybrids = read_hybrids(wheel)
    assert set(IMPORTED.values()) <= set(hybrids)
    assert hybrids["fastsim-2016-toyota-prius-two-fwd"].member == VEHDB_PREFIX + "2016_TOYOTA_Prius_Two.csv"
    assert hybrids["fastsim-2016-toyota-highlander-hybrid"].member == DB_MEMBER


@pytest.mark.parametrize("name", list(IMPORTED))
def test_import_reproduces_the_committed_file_and_passes_the_check(
    wheel: Path, tmp_path: Path, name: str
) -> None:
    out = tmp_path / "out"
    path = import_hybrid(name, wheel, out)
    assert path.name == f"{IMPORTED[name]}.toml"
    check_vehicle(path)  # its maps folder points from out/ to data/maps
    text = path.read_text().replace(fetch_mod.WHEEL_SHA256, PINNED_SHA256)  # the small wheel's own sha
    text = text.replace(f'folder = "{os.path.relpath(maps_dir(), out)}"', 'folder = "../maps"')
    assert text == (vehicles_dir() / path.name).read_text()


def test_prius_values_are_the_source_values_with_their_comments(wheel: Path, tmp_path: Path) -> None:
    path = import_hybrid("fastsim-2016-toyota-prius-two-fwd", wheel, tmp_path)
    vf = read_vehicle(path)
    v, b = vf.params.vehicle, vf.params.battery
    assert (v.mass_kg, v.drag_coeff, v.frontal_area_m2, v.wheel_radius_m) == (1635.0, 0.306, 2.22, 0.3175)
    assert (b.soc_min, b.soc_max) == (0.25, 0.95)
    assert b.capacity_ah * b.open_circuit_voltage_v / 1e3 == pytest.approx(0.75, rel=1e-9)  # ess_max_kwh
    assert vf.maps.engine_torque_scale == pytest.approx(71.0 / 57.0, rel=1e-9)  # fc_max_kw / reference
    assert vf.maps.mg2_torque_scale == pytest.approx(53.0 / 50.0, rel=1e-9)  # mc_max_kw / reference
    text = path.read_text()
    assert "drag_coef = 0.306; EPA target ABC coefficients" in text  # FASTSim's own source comment
    assert "P195/65R15" in text


def test_yaris_pack_voltage_comes_from_its_v_times_ah_comment(wheel: Path, tmp_path: Path) -> None:
    b = read_vehicle(import_hybrid("yaris", wheel, tmp_path)).params.battery
    assert (b.open_circuit_voltage_v, b.power_max_kw) == (177.6, 25.0)
    assert b.capacity_ah == pytest.approx(0.764e3 / 177.6, rel=1e-9)


def test_glider_suv_mass_follows_fastsims_mass_rule_and_is_labelled(wheel: Path, tmp_path: Path) -> None:
    vf = read_vehicle(import_hybrid("highlander", wheel, tmp_path))
    # cargo + glider + 1.4 (trans + battery + motor + engine + fuel store), FASTSim Vehicle.set_veh_mass
    parts = 114 + (2 * 8 + 75) + (21.6 + 0.833 * 123) + (172 / 2.13 + 61) + 574 / 9.89
    assert vf.params.vehicle.mass_kg == pytest.approx(136 + 1527.574 + 1.4 * parts, abs=1e-6)
    assert "built from a FASTSim glider" in vf.provenance["label"]
    assert vf.label is not None and vf.label.udds_mpgge == 27.0


def test_battery_rule_gives_the_reference_resistance() -> None:
    b = battery_rule(1.31, 21.0, 201.6)  # the NHW20 pack
    assert b["internal_resistance_ohm"] == pytest.approx(0.2419, abs=1e-4)  # 0.25 ohm assumed there
    p_max_kw = b["open_circuit_voltage_v"] ** 2 / (4 * b["internal_resistance_ohm"]) / 1e3
    assert p_max_kw == pytest.approx(2 * 21.0)


def test_altered_wheel_and_unknown_name_are_refused(
    wheel: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    with pytest.raises(DataError, match=r"'corolla' matches none of the wheel's hybrids: .*prius-two-fwd"):
        import_hybrid("corolla", wheel, tmp_path)
    with pytest.raises(DataError, match=r"'toyota' matches several"):
        import_hybrid("toyota", wheel, tmp_path)
    monkeypatch.setattr(fetch_mod, "WHEEL_SHA256", "0" * 64)
    with pytest.raises(DataError, match=r"does not match the pinned 0{64} of fastsim==2\.1\.5"):
        read_hybrids(wheel)
