"""Component maps: calibration anchors, the committed CSVs, user-map validation and the OOL."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from workbench.data.vehicles import load_powertrain
from workbench.paths import maps_dir
from workbench.powertrain import MapError
from workbench.powertrain.maps import (
    ENGINE_FUEL_MAP_FILE,
    MG1_LOSS_FILE,
    MG2_LOSS_FILE,
    RPM_TO_RAD_PER_S,
    full_load_torque_nm,
    generate_engine_map,
    generate_motor_maps,
    read_engine_map,
    read_motor_map,
    write_maps,
)


def _bsfc_g_per_kwh(fuel_g_per_s: np.ndarray, torque_nm: np.ndarray, speed_rpm: np.ndarray) -> np.ndarray:
    power_kw = torque_nm * speed_rpm * RPM_TO_RAD_PER_S * 1e-3
    out = np.full(np.broadcast(fuel_g_per_s, power_kw).shape, np.inf)
    return np.divide(fuel_g_per_s * 3600.0, power_kw, out=out, where=power_kw > 0)


def test_full_load_anchors() -> None:
    assert full_load_torque_nm(4200.0) == pytest.approx(115.0)
    n = np.arange(1000.0, 5001.0, 10.0)
    t = full_load_torque_nm(n)
    assert t.max() == pytest.approx(115.0)
    assert n[np.argmax(t)] == pytest.approx(4200.0)
    p_kw = t * n * RPM_TO_RAD_PER_S * 1e-3
    assert p_kw.max() == pytest.approx(57.0, rel=1e-9)
    assert n[np.argmax(p_kw)] == pytest.approx(5000.0)


def test_minimum_bsfc_anchor_on_the_committed_map() -> None:
    engine = read_engine_map(maps_dir())
    n = engine.speed_rpm[:, None]
    t = engine.torque_nm[None, :]
    tmax = np.interp(engine.speed_rpm, engine.full_load_speed_rpm, engine.full_load_torque_nm)[:, None]
    valid = (t > 0) & (t <= tmax + 1e-9)
    bsfc = np.where(valid, _bsfc_g_per_kwh(engine.fuel_rate_g_per_s, t + 0 * n, n + 0 * t), np.inf)
    i, j = np.unravel_index(np.argmin(bsfc), bsfc.shape)
    assert bsfc[i, j] == pytest.approx(225.0, abs=2.0)
    assert 1500.0 <= engine.speed_rpm[i] <= 2500.0
    assert engine.torque_nm[j] >= 0.8 * tmax[i, 0]  # high load
    # LHV 42.6 MJ/kg: 225 g/kWh is a brake efficiency of 3.6e6 / (225 * 42600) = 37.6 %.
    assert 3.6e6 / (bsfc[i, j] * 42600.0) == pytest.approx(0.376, abs=0.005)


def test_mg_peak_efficiency_about_095() -> None:
    for mg in generate_motor_maps():
        w = mg.speed_rpm[1:, None] * RPM_TO_RAD_PER_S
        t = np.linspace(0.01, 1.0, 400)[None, :] * mg.max_torque_nm[1:, None]
        loss = (
            mg.loss_c0_kw[1:, None]
            + mg.loss_c1_kw_per_nm[1:, None] * t
            + mg.loss_c2_kw_per_nm2[1:, None] * t**2
        )
        p_mech = 1e-3 * t * w
        eta = p_mech / (p_mech + loss)
        assert eta.max() == pytest.approx(0.95, abs=0.01), mg.name


# The committed maps are generated floats written with repr; a different numpy/BLAS/CPU changes the last
# one or two of 17 significant digits (seen: ...633994 vs ...633998 on a fresh machine). 1e-12 relative is
# far below anything physical (the maps' own calibration is good to about 1e-3) and far above that noise,
# so a real change of the generator still fails.
MAP_RTOL = 1e-12


def _csv_cells(path: Path) -> tuple[list[str], list[list[str]]]:
    rows = [line.split(",") for line in path.read_text().splitlines()]
    return rows[0], rows[1:]


def test_committed_maps_match_the_generator(tmp_path: Path) -> None:
    """data/maps is what the generator writes: same header, shape and text cells, numbers within MAP_RTOL."""
    write_maps(tmp_path)
    for name in (ENGINE_FUEL_MAP_FILE, "engine_full_load.csv", MG1_LOSS_FILE, MG2_LOSS_FILE):
        header_new, rows_new = _csv_cells(tmp_path / name)
        header_old, rows_old = _csv_cells(maps_dir() / name)
        assert header_new == header_old, name
        assert [len(r) for r in rows_new] == [len(r) for r in rows_old], name
        new = np.array(rows_new, dtype=float)
        old = np.array(rows_old, dtype=float)
        np.testing.assert_allclose(new, old, rtol=MAP_RTOL, atol=1e-15, err_msg=name)
    assert (maps_dir() / "PROVENANCE.md").exists()


def test_csv_round_trip_is_exact(tmp_path: Path) -> None:
    write_maps(tmp_path)
    engine = read_engine_map(tmp_path)
    gen = generate_engine_map()
    np.testing.assert_array_equal(engine.fuel_rate_g_per_s, gen.fuel_rate_g_per_s)
    mg1 = read_motor_map(tmp_path / MG1_LOSS_FILE, "mg1")
    np.testing.assert_array_equal(mg1.loss_c2_kw_per_nm2, generate_motor_maps()[0].loss_c2_kw_per_nm2)


def _copy_maps(tmp_path: Path) -> Path:
    folder = tmp_path / "maps"
    shutil.copytree(maps_dir(), folder)
    return folder


def test_user_map_is_used(tmp_path: Path) -> None:
    """A user map of the same shape is loaded from its folder: 10 % more fuel, 10 % more OOL fuel."""
    folder = _copy_maps(tmp_path)
    path = folder / ENGINE_FUEL_MAP_FILE
    lines = path.read_text().splitlines()
    out = [lines[0]]
    for line in lines[1:]:
        n, t, f = line.split(",")
        out.append(f"{n},{t},{float(f) * 1.1!r}")
    path.write_text("\n".join(out) + "\n")
    user = load_powertrain("paper", folder)
    ref = load_powertrain("paper")
    np.testing.assert_allclose(user.ool.fuel_rate_g_per_s, 1.1 * ref.ool.fuel_rate_g_per_s, rtol=1e-12)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace("fuel_rate_g_per_s", "fuel_g_per_s", 1), r"header is .* expected"),
        (
            lambda s: s.replace("\n1000.0,2.5,", "\n1000.0,abc,", 1),
            r"row 3, field torque_nm: 'abc' is not a number",
        ),
        (lambda s: s.replace("\n1000.0,2.5,", "\n1000.0,-2.5,", 1), r"row 3, field torque_nm: -2.5 breaks"),
        (lambda s: "\n".join(s.splitlines()[:-1]) + "\n", r"rows but the grid has"),
        (lambda s: s.replace("\n1000.0,2.5,", "\n1000.0,2.5,nan\n1000.0,2.6,", 1), r"not finite"),
    ],
)
def test_bad_engine_map_names_file_field_value(tmp_path: Path, edit: object, message: str) -> None:
    folder = _copy_maps(tmp_path)
    path = folder / ENGINE_FUEL_MAP_FILE
    path.write_text(edit(path.read_text()))  # type: ignore[operator]
    with pytest.raises(MapError, match=message) as info:
        load_powertrain("paper", folder)
    assert ENGINE_FUEL_MAP_FILE in str(info.value)


def test_bad_motor_map_names_the_field(tmp_path: Path) -> None:
    folder = _copy_maps(tmp_path)
    path = folder / MG2_LOSS_FILE
    lines = path.read_text().splitlines()
    cells = lines[5].split(",")
    cells[4] = "0.0"
    lines[5] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(MapError, match=r"mg2_loss_map.csv: row 6, field loss_c2_kw_per_nm2: 0.0 breaks"):
        load_powertrain("paper", folder)


def test_missing_map_file(tmp_path: Path) -> None:
    folder = _copy_maps(tmp_path)
    (folder / MG1_LOSS_FILE).unlink()
    with pytest.raises(MapError, match=r"mg1_loss_map\.csv: map file not found"):
        load_powertrain("paper", folder)


def test_unknown_vehicle() -> None:
    with pytest.raises(ValueError, match=r"unknown vehicle 'prius'; choose one of .*paper, prius-nhw20"):
        load_powertrain("prius")


@pytest.mark.parametrize("vehicle", ["paper", "prius-nhw20"])
def test_ool_is_monotone_and_on_or_below_full_load(vehicle: str) -> None:
    pt = load_powertrain(vehicle)
    ool = pt.ool
    assert ool.torque_nm[0] == 0.0
    assert ool.torque_nm[-1] == pytest.approx(115.0)
    assert np.all(np.diff(ool.torque_nm) > 0)
    assert np.all(np.diff(ool.speed_rad_per_s) >= 0)
    assert np.all(np.diff(ool.power_kw) > 0)
    speed_rpm = ool.speed_rad_per_s / RPM_TO_RAD_PER_S
    assert speed_rpm[0] == pytest.approx(pt.params.engine.speed_min_rpm)
    assert speed_rpm[-1] <= pt.params.engine.speed_max_rpm
    assert np.all(ool.torque_nm <= full_load_torque_nm(speed_rpm) + 1e-9)
    # Minimum fuel for its power: no other speed on the fine grid gives the same power for less fuel.
    engine = pt.engine_map
    from workbench.powertrain.maps import bilinear

    for k in range(100, ool.torque_nm.size, 97):
        p_kw = ool.power_kw[k]
        n = np.arange(1000.0, pt.params.engine.speed_max_rpm + 1.0, 5.0)
        t = p_kw * 1e3 / (n * RPM_TO_RAD_PER_S)
        ok = t <= full_load_torque_nm(n)
        fuel = bilinear(engine.speed_rpm, engine.torque_nm, engine.fuel_rate_g_per_s, n[ok], t[ok])
        assert ool.fuel_rate_g_per_s[k] <= fuel.min() * (1 + 2e-3)
