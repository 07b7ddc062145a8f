"""Vehicle files: the presets as files replay bit for bit, every bad file is refused naming file, field
and value, the content hash keys the caches, DP on every committed vehicle balances its energy."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from workbench.baselines import dp as dp_mod
from workbench.baselines import suite
from workbench.baselines.dp import DpGrid, run_dp
from workbench.config import EnvConfig
from workbench.cycles import Cycle
from workbench.data.vehicles import (
    VehicleError,
    check_vehicle,
    list_vehicles,
    load_powertrain,
    read_vehicle,
    vehicle_hash,
    vehicles_dir,
)
from workbench.envs import HybridEnergyEnv
from workbench.paths import maps_dir
from workbench.powertrain import build_powertrain
from workbench.powertrain.maps import MG1_LOSS_FILE, MG2_LOSS_FILE, read_engine_map, read_motor_map
from workbench.powertrain.params import (
    BatteryParams,
    EngineParams,
    GearParams,
    MotorParams,
    PowertrainParams,
    VehicleParams,
)

# The two presets as they were written in code (workbench/powertrain/params.py), the reference the files
# must reproduce.
_GEAR = GearParams(sun_teeth=30, ring_teeth=78)
IN_CODE = {
    "paper": PowertrainParams(
        name="paper",
        vehicle=VehicleParams(1325.0, 9.8, 0.012, 1.225, 2.16, 0.26, 0.287, 3.93),
        gear=_GEAR,
        engine=EngineParams(1000.0, 4500.0, 115.0),
        mg1=MotorParams(10000.0),
        mg2=MotorParams(6000.0),
        battery=BatteryParams(150.0, 8.1, 0.25, -200.0, 200.0, -21.0, 21.0, 0.0, 1.0),
    ),
    "prius-nhw20": PowertrainParams(
        name="prius-nhw20",
        vehicle=VehicleParams(1447.0, 9.81, 0.009, 1.2, 2.16, 0.26, 0.287, 4.113),
        gear=_GEAR,
        engine=EngineParams(1000.0, 5000.0, 115.0),
        mg1=MotorParams(10000.0),
        mg2=MotorParams(6000.0),
        battery=BatteryParams(201.6, 6.5, 0.25, -200.0, 200.0, -21.0, 21.0, 0.4, 0.8),
    ),
}


def _short_cycle(n: int = 120, seed: int = 3) -> Cycle:
    rng = np.random.default_rng(seed)
    speed = np.clip(np.cumsum(rng.normal(0.0, 0.9, n)), 0.0, 25.0)
    speed[-5:] = 0.0
    return Cycle.from_speed("short", speed)


def _replay(env: HybridEnergyEnv, n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    env.reset(seed=0)
    rows = []
    for _ in range(n):
        obs, reward, *_, info = env.step(rng.uniform(-1.0, 1.0, 1).astype(np.float32))
        rows.append([*obs, reward, info["fuel_rate_g_per_s"], info["soc"], info["mg2_torque_nm"]])
    return np.asarray(rows)


@pytest.mark.parametrize("name", ["paper", "prius-nhw20"])
def test_preset_file_replays_the_in_code_preset_bit_for_bit(name: str) -> None:
    """Same process, same maps: the file form must give exactly the in-code form's arrays (exact
    equality is right here, both run the same float operations in one process)."""
    folder = maps_dir()
    engine = read_engine_map(folder)
    in_code = build_powertrain(
        IN_CODE[name],
        engine,
        read_motor_map(folder / MG1_LOSS_FILE, "mg1"),
        read_motor_map(folder / MG2_LOSS_FILE, "mg2"),
        str(folder),
    )
    from_file = load_powertrain(name)
    assert from_file.params == IN_CODE[name]
    cycle = _short_cycle()
    cfg = EnvConfig(vehicle=name, initial_soc=0.6)
    a = _replay(HybridEnergyEnv(cycle, config=cfg, powertrain=in_code), cycle.duration_s)
    b = _replay(HybridEnergyEnv(cycle, config=cfg), cycle.duration_s)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(in_code.ool.fuel_rate_g_per_s, from_file.ool.fuel_rate_g_per_s)


# --- bad files --------------------------------------------------------------------------------------------


def _variant(tmp_path: Path, edits: dict[str, str], base: str = "paper", maps: Path | None = None) -> Path:
    """A copy of ``base``'s file with the first ``key = value`` line of each key replaced (comment kept)."""
    text = (vehicles_dir() / f"{base}.toml").read_text()
    text = text.replace('folder = "../maps"', f'folder = "{maps or maps_dir()}"')
    for key, value in edits.items():
        text, n = re.subn(rf"^{key} = [^#\n]*#", f"{key} = {value}  #", text, count=1, flags=re.M)
        assert n == 1, key
    path = tmp_path / "bad.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("edits", "message"),
    [
        ({"mass_kg": "0.0"}, r"vehicle\.mass_kg = 0\.0: must be > 0"),
        ({"mass_kg": "-1325.0"}, r"vehicle\.mass_kg = -1325\.0: must be > 0"),
        (
            {"current_max_a": "400.0"},
            r"battery\.current_max_a = 400\.0: must lie in \(0, V_oc / \(2 R0\)\) = \(0, 300\) A",
        ),
        (
            {"power_max_kw": "30.0"},
            r"battery\.power_max_kw = 30\.0: must lie in \(0, V_oc\^2 / \(4 R0\)\] = \(0, 22\.5\]",
        ),
        ({"current_min_a": "10.0"}, r"battery\.current_min_a = 10\.0: must be < 0 A"),
        ({"soc_max": "1.2"}, r"battery\.soc_max = 1\.2: must lie in \(battery\.soc_min = 0\.0, 1\]"),
        (
            {"soc_min": "0.9", "soc_max": "0.5"},
            r"battery\.soc_max = 0\.5: must lie in \(battery\.soc_min = 0\.9",
        ),
        ({"soc_min": "-0.1"}, r"battery\.soc_min = -0\.1: must lie in \[0, 1\)"),
        (
            {"speed_max_rpm": "6000.0"},
            r"engine\.speed_min_rpm\.\.speed_max_rpm = 1000\.0\.\.6000\.0: the engine maps",
        ),
        (
            {"action_max_torque_nm": "130.0"},
            r"engine\.action_max_torque_nm = 130\.0: the engine fuel map .* 120 Nm",
        ),
        (
            {"max_speed_rpm": "12000.0"},
            r"mg1\.max_speed_rpm = 12000\.0: the mg1 map .* reaches only 10000\.0 rpm",
        ),
        ({"engine_torque_scale": "0.0"}, r"maps\.engine_torque_scale = 0\.0: must be a finite number > 0"),
        ({"mass_kg": '"heavy"'}, r"vehicle\.mass_kg = 'heavy': must be a number"),
    ],
)
def test_bad_scalars_are_refused_naming_file_field_value(
    tmp_path: Path, edits: dict[str, str], message: str
) -> None:
    path = _variant(tmp_path, edits)
    with pytest.raises(VehicleError, match=message) as exc:
        check_vehicle(path)
    assert str(exc.value).startswith(str(path))


def test_missing_source_comment_and_unknown_key_are_refused(tmp_path: Path) -> None:
    path = _variant(tmp_path, {})
    path.write_text(path.read_text().replace("drag_coeff = 0.26  # paper Table 1", "drag_coeff = 0.26"))
    with pytest.raises(VehicleError, match=r"line \d+, vehicle\.drag_coeff: no source comment"):
        read_vehicle(path)
    path.write_text(path.read_text().replace("drag_coeff = 0.26", "drag_coef = 0.26  # typo"))
    with pytest.raises(
        VehicleError, match=r"unknown key vehicle\.drag_coef; the keys of \[vehicle\] are mass_kg"
    ):
        read_vehicle(path)


def _maps_copy(tmp_path: Path) -> Path:
    folder = tmp_path / "maps"
    shutil.copytree(maps_dir(), folder)
    return folder


def _edit_csv(path: Path, edit: object) -> None:
    df = pl.read_csv(path)
    df = edit(df)  # type: ignore[operator]
    df.write_csv(path)


@pytest.mark.parametrize(
    ("file", "edit", "message"),
    [
        (
            MG2_LOSS_FILE,
            lambda df: df.with_columns(
                pl.when(pl.col("speed_rpm") == 300.0)
                .then(250.0)
                .otherwise(pl.col("speed_rpm"))
                .alias("speed_rpm")
            ).with_columns(
                pl.when(pl.col("speed_rpm") == 200.0)
                .then(260.0)
                .otherwise(pl.col("speed_rpm"))
                .alias("speed_rpm")
            ),
            r"mg2_loss_map\.csv: row \d+, field speed_rpm: .* strictly increasing",
        ),
        (
            MG2_LOSS_FILE,
            lambda df: df.filter((pl.col("speed_rpm") < 1000.0) | (pl.col("speed_rpm") > 2000.0)),
            r"mg2_loss_map\.csv: field speed_rpm: a gap from 900\.0 to 2100\.0",
        ),
        (
            MG1_LOSS_FILE,
            lambda df: df.with_columns(
                pl.when(pl.col("speed_rpm") == 500.0)
                .then(float("nan"))
                .otherwise(pl.col("loss_c0_kw"))
                .alias("loss_c0_kw")
            ),
            r"mg1_loss_map\.csv: row 7, field loss_c0_kw: 'NaN' is not finite",
        ),
        (
            "engine_fuel_map.csv",
            lambda df: df.with_columns(
                pl.when((pl.col("speed_rpm") == 2000.0) & (pl.col("torque_nm") == 0.0))
                .then(-0.1)
                .otherwise(pl.col("fuel_rate_g_per_s"))
                .alias("fuel_rate_g_per_s")
            ),
            r"engine_fuel_map\.csv: row \d+, field fuel_rate_g_per_s: -0\.1 breaks: fuel rate must be >= 0",
        ),
        (
            "engine_fuel_map.csv",
            lambda df: df.filter(~((pl.col("speed_rpm") == 2000.0) & (pl.col("torque_nm") == 50.0))),
            r"engine_fuel_map\.csv: .* the grid has",
        ),
    ],
)
def test_bad_maps_are_refused_naming_vehicle_file_and_map_field(
    tmp_path: Path, file: str, edit: object, message: str
) -> None:
    folder = _maps_copy(tmp_path)
    _edit_csv(folder / file, edit)
    path = _variant(tmp_path, {}, maps=folder)
    with pytest.raises(VehicleError, match=message) as exc:
        check_vehicle(path)
    assert str(exc.value).startswith(f"{path}: maps.folder")


def test_unknown_vehicle_lists_the_files() -> None:
    with pytest.raises(VehicleError, match=r"unknown vehicle 'nope'; choose one of .*paper.*prius-nhw20"):
        load_powertrain("nope")


# --- the content hash and the cache keys ------------------------------------------------------------------


def test_hash_follows_content_not_name_and_keys_the_caches(tmp_path: Path) -> None:
    same = _variant(tmp_path, {})
    same.write_text(same.read_text().replace('name = "paper"', 'name = "paper-copy"'))
    assert vehicle_hash(same) == vehicle_hash("paper")
    heavier = tmp_path / "heavier.toml"
    heavier.write_text(same.read_text().replace("mass_kg = 1325.0", "mass_kg = 1400.0"))
    assert vehicle_hash(heavier) != vehicle_hash("paper")
    cycle, grid = _short_cycle(30), DpGrid(soc_step=0.01, torque_step_nm=5.0)
    env_a, env_b = EnvConfig(vehicle=str(same)), EnvConfig(vehicle=str(heavier))
    assert dp_mod.cache_key(cycle, env_a, grid, "reward") != dp_mod.cache_key(cycle, env_b, grid, "reward")
    keys = [suite.set_key("t", cycle, e, "reward", grid, ["dp"]) for e in (env_a, env_b)]
    assert keys[0] != keys[1]
    # one file's maps scaled: the hash sees the maps too
    scaled = tmp_path / "scaled.toml"
    scaled.write_text(same.read_text().replace("mg2_torque_scale = 1.0", "mg2_torque_scale = 1.1"))
    assert vehicle_hash(scaled) != vehicle_hash(same)


# --- every committed vehicle -----------------------------------------------------------------------------


@pytest.mark.parametrize("name", list_vehicles())
def test_dp_on_every_committed_vehicle_balances_its_energy(name: str) -> None:
    """Fuel minus engine losses plus battery energy = wheel energy + losses + friction, within 0.1 %."""
    pt = check_vehicle(name)
    cycle = _short_cycle(90)
    env = EnvConfig(vehicle=name)
    result = run_dp(cycle, env, DpGrid(soc_step=0.002, torque_step_nm=5.0), "reward", pt)
    df = result.trajectory
    src = (df["fuel_power_kw"] - df["engine_loss_kw"] + df["battery_chemical_power_kw"]).sum()
    sink = (
        df["wheel_power_kw"]
        - df["unmet_power_kw"]
        + df["mg1_loss_kw"]
        + df["mg2_loss_kw"]
        + df["battery_loss_kw"]
        + df["friction_brake_power_kw"]
    ).sum()
    assert float(src) == pytest.approx(float(sink), rel=1e-3)
    b = pt.params.battery
    assert b.soc_min <= float(df["soc_next"].min()) and float(df["soc_next"].max()) <= b.soc_max
