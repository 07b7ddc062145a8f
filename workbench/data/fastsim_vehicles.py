"""``workbench vehicle import-fastsim``: a vehicle file from a hybrid of the pinned fastsim wheel.

The ``fastsim==2.1.5`` wheel (the one the cycle data come from, sha256 pinned in
:mod:`workbench.data.fetch`) ships standalone vehicle files (``fastsim/resources/vehdb/*.csv``, with a
source comment per parameter) and a vehicle database (``fastsim/resources/FASTSim_py_veh_db.csv``, one
row per vehicle, with label fuel economy). Both are read from the wheel itself; the standalone file wins
where a vehicle is in both.

Taken from FASTSim, with its comment: mass (``veh_override_kg``, else FASTSim's own mass rule from the
glider and components), drag coefficient, frontal area, wheel radius, rolling resistance, engine and
motor peak power, battery energy, power and SOC window, label figures. Built by a documented rule,
recorded in the file: the engine map is the reference map (``data/maps``, 57 kW) with torque scaled by
``fc_max_kw / 57`` at equal speed range and fuel by the ratio of peak efficiencies; MG2 by
``mc_max_kw / 50``; MG1 (FASTSim has no generator) with the engine, since it reacts the engine's torque.
The battery keeps the reference rules (:func:`battery_rule`). See ``docs/guides/vehicles.md``.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import os
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path

from workbench.data import fetch
from workbench.data.errors import DataError
from workbench.paths import maps_dir

VEHDB_PREFIX = "fastsim/resources/vehdb/"
DB_MEMBER = "fastsim/resources/FASTSim_py_veh_db.csv"

REFERENCE_ENGINE_KW = 57.0  # peak power of the reference engine map (data/maps, 1NZ-FXE)
REFERENCE_ENGINE_PEAK_EFFICIENCY = 3600.0 / (225.0 * 42.6)  # its minimum BSFC, 225 g/kWh at LHV 42.6 MJ/kg
REFERENCE_MG2_KW = 50.0  # peak power of the reference MG2 map (NHW20)
REFERENCE_TORQUE_NM = 115.0  # the reference engine's action range, eq. (8)
REFERENCE_WHEEL_RADIUS_M = 0.287  # NHW20
REFERENCE_FINAL_DRIVE = 4.113  # NHW20
PLACEHOLDER_ESS_KW = 1000.0  # FASTSim's "sufficiently high value so as to not impact calculation"
ASSUMED_ESS_KW = 25.0  # used instead of the placeholder: the 2022 Yaris Hybrid file's pack power
# Pack voltages FASTSim does not give (its files give energy only), by scenario name; a file's own
# "V * Ah" comment wins.
PACK_VOLTAGE_V = {
    "2016 toyota prius two fwd": (201.6, "Prius Gen4 NiMH pack, 28 modules x 7.2 V (Toyota)"),
    "2016 toyota highlander hybrid": (288.0, "Highlander Hybrid NiMH pack, 240 cells x 1.2 V (Toyota)"),
}
DEFAULT_PACK_VOLTAGE = (201.6, "assumed: the NHW20 pack, 28 modules x 7.2 V")


@dataclasses.dataclass(frozen=True)
class FastsimVehicle:
    """One FASTSim vehicle: its parameters (strings as in the file) and their source comments."""

    scenario: str
    member: str  # the wheel member it was read from
    values: Mapping[str, str]
    comments: Mapping[str, str]

    @property
    def slug(self) -> str:
        return "fastsim-" + re.sub(r"[^a-z0-9]+", "-", self.scenario.lower()).strip("-")

    def number(self, key: str) -> float | None:
        text = self.values.get(key, "").strip()
        return float(text) if text else None

    def need(self, key: str) -> float:
        value = self.number(key)
        if value is None:
            raise DataError(f"{self.member}: {self.scenario}: parameter {key} is empty")
        return value

    def source(self, key: str) -> str:
        comment = self.comments.get(key, "").strip()
        where = f"FASTSim {self.member.rsplit('/', 1)[-1]} {key} = {self.values.get(key, '')}"
        return f"{where}; {comment}" if comment else where


def _verified(wheel: Path) -> None:
    digest = fetch.sha256_file(wheel)
    if digest != fetch.WHEEL_SHA256:
        raise DataError(
            f"{wheel}: sha256 {digest} does not match the pinned {fetch.WHEEL_SHA256} of"
            f" fastsim=={fetch.FASTSIM_VERSION}"
        )


def read_hybrids(wheel: Path) -> dict[str, FastsimVehicle]:
    """The HEVs of the wheel by slug (``fastsim-2016-toyota-prius-two-fwd``, ...); sha256 checked."""
    _verified(wheel)
    found: dict[str, FastsimVehicle] = {}
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
        if DB_MEMBER in names:
            for row in csv.DictReader(io.StringIO(zf.read(DB_MEMBER).decode("utf-8-sig"))):
                if row.get("veh_pt_type") == "HEV" and "fuel cell" not in row["Scenario name"].lower():
                    veh = FastsimVehicle(row["Scenario name"].strip(), DB_MEMBER, dict(row), {})
                    found[veh.slug] = veh
        for name in sorted(n for n in names if n.startswith(VEHDB_PREFIX) and n.endswith(".csv")):
            values: dict[str, str] = {}
            comments: dict[str, str] = {}
            for cells in csv.reader(io.StringIO(zf.read(name).decode("utf-8-sig"))):
                if len(cells) >= 3 and cells[1].strip():
                    values[cells[1].strip()] = cells[2].strip()
                    comments[cells[1].strip()] = cells[3].strip() if len(cells) > 3 else ""
            if values.get("veh_pt_type") == "HEV":
                veh = FastsimVehicle(values["Scenario name"], name, values, comments)
                found[veh.slug] = veh  # the standalone file, with its comments, wins
    if not found:
        raise DataError(f"{wheel}: no HEV found in {DB_MEMBER} or {VEHDB_PREFIX}*.csv")
    return found


def find_hybrid(hybrids: Mapping[str, FastsimVehicle], name: str) -> FastsimVehicle:
    """The hybrid named ``name``: its slug, its scenario name or a unique part of either (any case)."""
    key = name.lower().strip()
    exact = [v for s, v in hybrids.items() if key in (s, v.scenario.lower())]
    matches = exact or [v for s, v in hybrids.items() if key in s or key in v.scenario.lower()]
    if len(matches) != 1:
        known = "; ".join(f"{s} ({v.scenario})" for s, v in sorted(hybrids.items()))
        what = "matches several" if matches else "matches none"
        raise DataError(f"import-fastsim: {name!r} {what} of the wheel's hybrids: {known}")
    return matches[0]


def fastsim_mass_kg(v: FastsimVehicle) -> tuple[float, str]:
    """Test mass: ``veh_override_kg`` when given, else FASTSim's ``Vehicle.set_veh_mass`` rule."""
    override = v.number("veh_override_kg")
    if override is not None and override > 0:
        return override, v.source("veh_override_kg")
    mult = v.need("comp_mass_multiplier")
    ess = (v.need("ess_max_kwh") * v.need("ess_kg_per_kwh") + v.need("ess_base_kg")) * mult
    mc = (v.need("mc_pe_base_kg") + v.need("mc_pe_kg_per_kw") * v.need("mc_max_kw")) * mult
    fc = (v.need("fc_max_kw") / v.need("fc_kw_per_kg") + v.need("fc_base_kg")) * mult
    fs = v.need("fs_kwh") / v.need("fs_kwh_per_kg") * mult
    mass = v.need("cargo_kg") + v.need("glider_kg") + v.need("trans_kg") * mult + ess + mc + fc + fs
    note = (
        f"FASTSim set_veh_mass rule: cargo {v.need('cargo_kg')} + glider {v.need('glider_kg')} kg"
        f" + {mult} x (transmission, battery, motor, engine, fuel store) of {v.member.rsplit('/', 1)[-1]}"
    )
    return mass, note


def battery_rule(energy_kwh: float, power_kw: float, voltage_v: float) -> dict[str, float]:
    """The battery of a FASTSim pack of ``energy_kwh`` and ``power_kw`` at ``voltage_v``.

    Capacity = energy / V_oc; R0 = V_oc^2 / (8 P_max), so the rated power is half the matched-load
    maximum V_oc^2 / (4 R0) (0.24 ohm for the NHW20 pack, where 0.25 ohm is assumed); currents
    +-2 P_max / V_oc (power binds first: 1.5 P_max at that current); charging power as discharging.
    """
    r0 = voltage_v**2 / (8.0 * power_kw * 1e3)
    current = 2.0 * power_kw * 1e3 / voltage_v
    return {
        "open_circuit_voltage_v": voltage_v,
        "capacity_ah": energy_kwh * 1e3 / voltage_v,
        "internal_resistance_ohm": r0,
        "current_min_a": -current,
        "current_max_a": current,
        "power_min_kw": -power_kw,
        "power_max_kw": power_kw,
    }


def _peak_efficiency(v: FastsimVehicle) -> float | None:
    text = v.values.get("fc_eff_map", "").strip().strip("[]")
    values = [float(x) for x in text.split(",") if x.strip()]
    return max(values) if values else None


def _q(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _num(x: float) -> str:
    return repr(float(round(x, 10)))


def vehicle_toml(v: FastsimVehicle, wheel_name: str, glider_label: str = "", maps_folder: str = "../maps") -> str:
    """The vehicle file of FASTSim vehicle ``v`` (TOML text with a source comment on every value);
    ``maps_folder``: the reference maps, relative to where the file is written."""
    mass_kg, mass_note = fastsim_mass_kg(v)
    fc_kw, mc_kw = v.need("fc_max_kw"), v.need("mc_max_kw")
    k_engine, k_mg2 = fc_kw / REFERENCE_ENGINE_KW, mc_kw / REFERENCE_MG2_KW
    eta = _peak_efficiency(v)
    fuel_scale = REFERENCE_ENGINE_PEAK_EFFICIENCY / eta if eta else 1.0
    radius = v.need("wheel_radius_m")
    final_drive = REFERENCE_FINAL_DRIVE * radius / REFERENCE_WHEEL_RADIUS_M
    ess_kw = v.need("ess_max_kw")
    ess_note = v.source("ess_max_kw")
    if ess_kw >= PLACEHOLDER_ESS_KW:
        ess_kw = ASSUMED_ESS_KW
        ess_note = f"assumed {ASSUMED_ESS_KW} kW (the Yaris Hybrid file's); {ess_note} is a placeholder"
    energy_kwh = v.need("ess_max_kwh")
    comment = v.comments.get("ess_max_kwh", "")
    match = re.search(r"([0-9.]+)\s*V\s*\*\s*([0-9.]+)\s*Ah", comment)
    if match:
        voltage, v_note = float(match.group(1)), f"{v.source('ess_max_kwh')} (the pack's V x Ah)"
    else:
        voltage, v_note = PACK_VOLTAGE_V.get(v.scenario.lower(), DEFAULT_PACK_VOLTAGE)
    battery = battery_rule(energy_kwh, ess_kw, voltage)
    rule_b = "battery_rule of workbench.data.fastsim_vehicles (R0 = V^2 / (8 P), currents 2 P / V)"
    soc_min, soc_max = v.need("min_soc"), v.need("max_soc")
    label = {k: v.number(f"val_{k}_mpgge") for k in ("udds", "hwy", "comb")}
    lines = [
        f"# {v.scenario}, imported from the fastsim=={fetch.FASTSIM_VERSION} wheel by"
        f" `workbench vehicle import-fastsim {v.slug}`.",
        "# Modelled as a power-split HEV on the reference gear and maps (data/maps), scaled as [maps] records.",
    ]
    if glider_label:
        lines.append(f"# {glider_label}")
    lines += [
        "format = 1",
        f"name = {_q(v.slug)}",
        f"description = {_q(v.scenario + ' (FASTSim ' + fetch.FASTSIM_VERSION + '; scaled reference maps)')}",
        "",
        "[vehicle]",
        f"mass_kg = {_num(mass_kg)}  # {mass_note}",
        "gravity_m_per_s2 = 9.81  # FASTSim's a_grav_mps2",
        f"rolling_coeff = {_num(v.need('wheel_rr_coef'))}  # {v.source('wheel_rr_coef')}",
        "air_density_kg_per_m3 = 1.2  # FASTSim's air_density_kg_per_m3",
        f"frontal_area_m2 = {_num(v.need('frontal_area_m2'))}  # {v.source('frontal_area_m2')}",
        f"drag_coeff = {_num(v.need('drag_coef'))}  # {v.source('drag_coef')}",
        f"wheel_radius_m = {_num(radius)}  # {v.source('wheel_radius_m')}",
        f"final_drive_ratio = {_num(final_drive)}  # assumed: NHW20 4.113 x wheel radius / 0.287 m (the NHW20's"
        " MG2 speed per vehicle speed)",
        "",
        "[gear]",
        "sun_teeth = 30  # assumed: the NHW20 power-split device (FASTSim gives none)",
        "ring_teeth = 78  # assumed: the NHW20 power-split device (FASTSim gives none)",
        "",
        "[engine]",
        "speed_min_rpm = 1000.0  # the reference engine map's range (equal speed range rule)",
        "speed_max_rpm = 5000.0  # the reference engine map's range (equal speed range rule)",
        f"action_max_torque_nm = {_num(REFERENCE_TORQUE_NM * k_engine)}  # 115 Nm x engine_torque_scale;"
        f" {v.source('fc_max_kw')}",
        "",
        "[mg1]",
        "max_speed_rpm = 10000.0  # the reference MG1 (NHW20); FASTSim has no generator",
        "",
        "[mg2]",
        "max_speed_rpm = 6000.0  # the reference MG2 (NHW20), equal speed range rule",
        "",
        "[battery]",
        f"open_circuit_voltage_v = {_num(battery['open_circuit_voltage_v'])}  # {v_note}",
        f"capacity_ah = {_num(battery['capacity_ah'])}  # energy / V_oc; {v.source('ess_max_kwh')}",
        f"internal_resistance_ohm = {_num(battery['internal_resistance_ohm'])}  # {rule_b}",
        f"current_min_a = {_num(battery['current_min_a'])}  # {rule_b}",
        f"current_max_a = {_num(battery['current_max_a'])}  # {rule_b}",
        f"power_min_kw = {_num(battery['power_min_kw'])}  # charging as discharging (assumed); {ess_note}",
        f"power_max_kw = {_num(battery['power_max_kw'])}  # {ess_note}",
        f"soc_min = {_num(soc_min)}  # {v.source('min_soc')}",
        f"soc_max = {_num(soc_max)}  # {v.source('max_soc')}",
        "",
        "[maps]",
        f"folder = {_q(maps_folder)}  # the reference maps of data/maps, scaled by the factors below",
        f"engine_torque_scale = {_num(k_engine)}  # fc_max_kw / 57 kW = {fc_kw} / {REFERENCE_ENGINE_KW}",
        f"engine_fuel_scale = {_num(fuel_scale)}  # reference peak efficiency"
        f" {REFERENCE_ENGINE_PEAK_EFFICIENCY:.4f} / FASTSim fc_eff_map peak {eta}",
        f"mg1_torque_scale = {_num(k_engine)}  # with the engine: MG1 reacts the engine's torque",
        f"mg2_torque_scale = {_num(k_mg2)}  # mc_max_kw / 50 kW = {mc_kw} / {REFERENCE_MG2_KW}",
        'rule = "torque scaled with peak power at equal speed range; fuel by the peak-efficiency ratio"  # see'
        " docs/guides/vehicles.md",
        "",
        "[provenance]",
        f"source = {_q(f'fastsim=={fetch.FASTSIM_VERSION} wheel {wheel_name}, member {v.member}')}",
        f"wheel_sha256 = {_q(fetch.WHEEL_SHA256)}",
        f"scenario = {_q(v.scenario)}",
    ]
    if glider_label:
        lines.append(f"label = {_q(glider_label)}")
    if any(x is not None for x in label.values()):
        lines += ["", "[label]"]
        lines += [f"{k}_mpgge = {_num(x)}" for k, x in label.items() if x is not None]
        db_file = DB_MEMBER.rsplit("/", 1)[-1]
        lines.append(f"source = {_q(f'FASTSim {db_file} val_*_mpgge (EPA label)')}")
    return "\n".join(lines) + "\n"


GLIDER_LABELS = {
    "fastsim-2016-toyota-highlander-hybrid": (
        "A hybrid SUV built from a FASTSim glider (the 2016 Highlander Hybrid's glider, body and component"
        " ratings) on scaled reference maps: not a model of Toyota's drive unit."
    ),
}


def import_hybrid(name: str, wheel: Path, out_dir: Path) -> Path:
    """Write the vehicle file of the wheel's hybrid ``name`` into ``out_dir``; return its path."""
    hybrids = read_hybrids(wheel)
    veh = find_hybrid(hybrids, name)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{veh.slug}.toml"
    folder = os.path.relpath(maps_dir(), out_dir.resolve())
    path.write_text(vehicle_toml(veh, wheel.name, GLIDER_LABELS.get(veh.slug, ""), folder))
    return path
