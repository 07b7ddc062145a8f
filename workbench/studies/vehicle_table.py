"""The vehicle table: DP, ECMS, A-ECMS and the rule on every vehicle file, as a committed snapshot.

:func:`vehicles_snapshot` runs the baselines (:func:`workbench.baselines.suite.run_all_on_cycle`, no
MLflow) of each vehicle on UDDS, HWFET and the pool's two targets and records the charge-sustaining
(SOC-corrected) fuel in L/100 km beside the label figure of the vehicle file, with provenance (command,
date, git sha, data hash, vehicle hashes). ``workbench report snapshot vehicles`` writes it to
``studies/published/vehicles.json``; :func:`render_vehicles` turns it into ``docs/results/vehicles.md``.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Mapping, Sequence
from typing import Any

from workbench.baselines.dp import DpGrid
from workbench.baselines.suite import BASELINES, run_all_on_cycle
from workbench.config import EnvConfig
from workbench.data import dataset_hash, load_cycle, load_pool
from workbench.data.vehicles import list_vehicles, load_powertrain, read_vehicle, vehicle_hash
from workbench.paths import git_sha

KIND = "vehicles"
FILE_NAME = "vehicles.json"
PAGE_NAME = "vehicles.md"
CERT_CYCLES = ("udds", "hwfet")
LABEL_OF_CYCLE = {"udds": "udds", "hwfet": "hwy"}  # the label figure a cycle compares with
METRICS = ("soc_corrected_fuel_l_per_100km", "fuel_l_per_100km", "final_soc", "gap_to_dp_pct")


def default_cycles() -> list[tuple[str, str]]:
    """(name, cycle id): UDDS, HWFET and the pool's targets TDC1, TDC2."""
    tdc1, tdc2 = load_pool().targets
    return [("UDDS", "udds"), ("HWFET", "hwfet"), ("TDC1", tdc1), ("TDC2", tdc2)]


def vehicles_snapshot(
    command: str,
    vehicles: Sequence[str] | None = None,
    cycles: Sequence[tuple[str, str]] | None = None,
    grid: DpGrid | None = None,
) -> dict[str, Any]:
    """Run every baseline of every vehicle on every cycle and return the snapshot (a JSON object)."""
    grid = grid or DpGrid()
    names = list(vehicles) if vehicles is not None else list_vehicles()
    chosen = list(cycles) if cycles is not None else default_cycles()
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    info: list[dict[str, Any]] = []
    for name in names:
        vf = read_vehicle(name)
        pt = load_powertrain(name)
        env = EnvConfig(vehicle=name)
        label = vf.label
        info.append(
            {
                "vehicle": vf.params.name,
                "description": vf.description,
                "mass_kg": vf.params.vehicle.mass_kg,
                "engine_peak_power_kw": float(pt.ool.power_kw[-1]),
                "battery_kwh": vf.params.battery.capacity_ah * vf.params.battery.open_circuit_voltage_v / 1e3,
                "hash": vehicle_hash(pt),
                "label_l_per_100km": {
                    k: (None if label is None else label.l_per_100km(k)) for k in ("udds", "hwy", "comb")
                },
            }
        )
        for cycle_name, cycle_id in chosen:
            cycle = load_cycle(cycle_id)
            for run in run_all_on_cycle(cycle, env, "reward", grid, BASELINES, pt):
                rows.append(
                    {
                        "vehicle": vf.params.name,
                        "cycle": cycle_name,
                        "cycle_id": cycle_id,
                        "baseline": run.baseline,
                        **{m: float(run.metrics[m]) for m in METRICS if m in run.metrics},
                    }
                )
    datasets = sorted({"cert", load_pool().dataset})
    return {
        "kind": KIND,
        "format": 1,
        "profile": "paper",
        "title": "Vehicles: the baselines on every vehicle file",
        "cycles": [{"name": n, "cycle_id": c} for n, c in chosen],
        "baselines": list(BASELINES),
        "grid": {"soc_step": grid.soc_step, "torque_step_nm": grid.torque_step_nm},
        "vehicles": info,
        "rows": rows,
        "provenance": {
            "snapshot_command": command,
            "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
            "git_sha": git_sha() or "unknown",
            "data_hash": [f"{ds}:{dataset_hash(ds)}" for ds in datasets],
            "vehicle_hashes": {v["vehicle"]: v["hash"] for v in info},
            "wall_clock_s": time.perf_counter() - started,
        },
    }


def check_vehicles_snapshot(path: str, snap: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` naming the file and the field when ``snap`` is not a vehicles snapshot."""
    for key, kind in (("vehicles", list), ("rows", list), ("cycles", list), ("provenance", dict)):
        if not isinstance(snap.get(key), kind):
            raise ValueError(f"{path}: field {key!r} must be a {kind.__name__}")
    prov = snap["provenance"]
    for key in ("snapshot_command", "date", "git_sha"):
        if not isinstance(prov.get(key), str):
            raise ValueError(f"{path}: field 'provenance.{key}' must be a string")
    if not isinstance(prov.get("vehicle_hashes"), dict) or not isinstance(prov.get("data_hash"), list):
        raise ValueError(f"{path}: provenance needs 'vehicle_hashes' (an object) and 'data_hash' (a list)")
    for i, row in enumerate(snap["rows"]):
        for key in ("vehicle", "cycle", "baseline"):
            if not isinstance(row.get(key), str):
                raise ValueError(f"{path}: field 'rows[{i}].{key}' must be a string")


def _fmt(x: Any, digits: int = 2) -> str:
    return "n/a" if x is None else f"{float(x):.{digits}f}"


def render_vehicles(snap: Mapping[str, Any], file: str) -> str:
    """The ``docs/results/vehicles.md`` page of a vehicles snapshot."""
    prov = snap["provenance"]
    lines = [
        f"# {snap['title']}",
        "",
        f"Rendered by `workbench report` from `studies/published/{file}`; do not edit by hand.",
        "",
        "Charge-sustaining (SOC-corrected) fuel in L/100 km of each baseline on each vehicle and cycle",
        "(eq. (7) objective; DP is the optimum), the final SOC of the DP, and the label figure where the",
        "vehicle file gives one (EPA city for UDDS, highway for HWFET). The vehicles are described in",
        "[the vehicles guide](../guides/vehicles.md); the FASTSim imports run on scaled reference maps,",
        "so their figures are the model's, not the real car's.",
        "",
        "## Vehicles",
        "",
        "| vehicle | mass (kg) | engine (kW) | battery (kWh) | hash |",
        "|---|---|---|---|---|",
    ]
    for v in snap["vehicles"]:
        lines.append(
            f"| {v['vehicle']} | {v['mass_kg']:.0f} | {v['engine_peak_power_kw']:.1f}"
            f" | {v['battery_kwh']:.3f} | `{v['hash']}` |"
        )
    by_key = {(r["vehicle"], r["cycle"], r["baseline"]): r for r in snap["rows"]}
    labels = {v["vehicle"]: v["label_l_per_100km"] for v in snap["vehicles"]}
    for cycle in snap["cycles"]:
        name = cycle["name"]
        head = " | ".join(snap["baselines"])
        lines += [
            "",
            f"## {name} (`{cycle['cycle_id']}`)",
            "",
            f"| vehicle | {head} | DP final SOC | label |",
            "|---|" + "---|" * (len(snap["baselines"]) + 2),
        ]
        for v in snap["vehicles"]:
            cells = [
                _fmt(by_key.get((v["vehicle"], name, b), {}).get("soc_corrected_fuel_l_per_100km"))
                for b in snap["baselines"]
            ]
            dp_soc = by_key.get((v["vehicle"], name, "dp"), {}).get("final_soc")
            which = LABEL_OF_CYCLE.get(cycle["cycle_id"])
            label = labels[v["vehicle"]].get(which) if which else None
            lines.append(
                f"| {v['vehicle']} | " + " | ".join(cells) + f" | {_fmt(dp_soc, 3)} | {_fmt(label)} |"
            )
    lines += [
        "",
        "## Provenance",
        "",
        f"- command: `{prov['snapshot_command']}`",
        f"- date: {prov['date']}",
        f"- git sha: `{prov['git_sha']}`",
        f"- data hash: {', '.join(f'`{d}`' for d in prov['data_hash'])}",
        "- vehicle hashes: " + ", ".join(f"{k} `{h}`" for k, h in prov["vehicle_hashes"].items()),
        f"- DP grid: SOC step {snap['grid']['soc_step']}, torque step {snap['grid']['torque_step_nm']} Nm",
        "",
    ]
    return "\n".join(lines)
