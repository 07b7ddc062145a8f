"""The vehicle table: DP, ECMS, A-ECMS and the rule on every vehicle file, as a committed snapshot.

:func:`vehicles_snapshot` runs the baselines (:func:`workbench.baselines.suite.run_all_on_cycle`, no
MLflow) of each vehicle on UDDS, HWFET and the pool's two targets and records the charge-sustaining
(SOC-corrected) fuel in L/100 km beside the label figure of the vehicle file, with provenance (command,
date, git sha, data hash, vehicle hashes). ``workbench report snapshot vehicles`` writes it to
``studies/published/vehicles.json``; :mod:`workbench.studies.vehicle_page` checks it and renders
``docs/results/vehicles.md``.
"""

from __future__ import annotations

import datetime
import time
from collections.abc import Sequence
from typing import Any

from workbench.baselines.dp import DpGrid
from workbench.baselines.suite import BASELINES, run_all_on_cycle
from workbench.config import EnvConfig
from workbench.data import dataset_hash, load_cycle, load_pool
from workbench.data.vehicles import list_vehicles, load_powertrain, read_vehicle, vehicle_hash
from workbench.paths import git_sha
from workbench.studies.vehicle_page import KIND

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
            "git_shas": [git_sha() or "unknown"],
            "data_hash": [f"{ds}:{dataset_hash(ds)}" for ds in datasets],
            "vehicle_hashes": {v["vehicle"]: v["hash"] for v in info},
            "wall_clock_s": time.perf_counter() - started,
        },
    }
