"""The vehicles snapshot (``studies/published/vehicles.json``, written by
:mod:`workbench.studies.vehicle_table`): its checker and its page ``docs/results/vehicles.md``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

KIND = "vehicles"
FILE_NAME = "vehicles.json"
PAGE_NAME = "vehicles.md"
LABEL_OF_CYCLE = {"udds": "udds", "hwfet": "hwy"}  # the label figure a cycle compares with


def check_vehicles_snapshot(path: str, snap: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` naming the file and the field when ``snap`` is not a vehicles snapshot."""
    for key, kind in (("vehicles", list), ("rows", list), ("cycles", list), ("provenance", dict)):
        if not isinstance(snap.get(key), kind):
            raise ValueError(f"{path}: field {key!r} must be a {kind.__name__}")
    prov = snap["provenance"]
    for key in ("snapshot_command", "date"):
        if not isinstance(prov.get(key), str):
            raise ValueError(f"{path}: field 'provenance.{key}' must be a string")
    if not isinstance(prov.get("git_shas"), list):
        raise ValueError(f"{path}: field 'provenance.git_shas' must be a list")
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
        "so their figures are the model's, not the real car's: the model has no auxiliary load, no",
        "transmission loss and no cold start, and the EPA label figures are adjusted for real-world",
        "driving, so a model figure well below its label is expected.",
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
        f"- git sha: {', '.join(f'`{s}`' for s in prov['git_shas'])}",
        f"- data hash: {', '.join(f'`{d}`' for d in prov['data_hash'])}",
        "- vehicle hashes: " + ", ".join(f"{k} `{h}`" for k, h in prov["vehicle_hashes"].items()),
        f"- DP grid: SOC step {snap['grid']['soc_step']}, torque step {snap['grid']['torque_step_nm']} Nm",
        "",
    ]
    return "\n".join(lines)
