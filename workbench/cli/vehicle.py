"""``workbench vehicle``: list, show and check vehicle files; import a hybrid from the fastsim wheel."""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from workbench.cli._common import JsonOption, emit_json, emit_table, fail

app = typer.Typer(
    help="Vehicle files (data/vehicles/*.toml): list, show, check, import from FASTSim.",
    no_args_is_help=True,
)

VehicleArgument = Annotated[str, typer.Argument(help="A vehicle name in data/vehicles/ or a path to a file.")]


def _summary(name: str) -> dict[str, Any]:
    from workbench.data.vehicles import check_vehicle, read_vehicle, vehicle_hash

    vf = read_vehicle(name)
    pt = check_vehicle(name)
    return {
        "name": vf.params.name,
        "mass_kg": vf.params.vehicle.mass_kg,
        "engine_max_torque_nm": pt.engine_max_torque_nm,
        "engine_peak_power_kw": float(pt.ool.power_kw[-1]),
        "battery_kwh": vf.params.battery.capacity_ah * vf.params.battery.open_circuit_voltage_v / 1e3,
        "battery_power_kw": vf.params.battery.power_max_kw,
        "hash": vehicle_hash(pt),
        "file": str(vf.path),
    }


@app.command("list")
def list_cmd(json_out: JsonOption = False) -> None:
    """The vehicle files of data/vehicles/ with mass, engine, battery and content hash."""
    from workbench.data.vehicles import VehicleError, list_vehicles

    rows = []
    for name in list_vehicles():
        try:
            rows.append(_summary(name))
        except VehicleError as exc:
            rows.append({"name": name, "file": f"INVALID: {exc}"})
    emit_json(rows) if json_out else emit_table(rows, title="vehicles (data/vehicles)")


@app.command("show")
def show_cmd(vehicle: VehicleArgument, json_out: JsonOption = False) -> None:
    """Every parameter of a vehicle file, its maps, label figures and content hash."""
    from workbench.data.vehicles import VehicleError, read_vehicle, vehicle_hash

    try:
        vf = read_vehicle(vehicle)
        digest = vehicle_hash(vf.path)
    except VehicleError as exc:
        fail(str(exc))
        raise  # unreachable
    record: dict[str, Any] = {
        "name": vf.params.name,
        "file": str(vf.path),
        "description": vf.description,
        "hash": digest,
        **{k: v for k, v in dataclasses.asdict(vf.params).items() if k != "name"},
        "maps": {**dataclasses.asdict(vf.maps), "folder": str(vf.maps_folder)},
        "label": None if vf.label is None else dataclasses.asdict(vf.label),
        "provenance": dict(vf.provenance),
    }
    if json_out:
        emit_json(record)
        return
    rows = []
    for section in ("vehicle", "gear", "engine", "mg1", "mg2", "battery", "maps", "label", "provenance"):
        for key, value in (record.get(section) or {}).items():
            rows.append({"field": f"{section}.{key}", "value": value})
    emit_table(rows, title=f"{vf.params.name} ({vf.path}), hash {digest}")


@app.command("check")
def check_cmd(
    vehicles: Annotated[list[str] | None, typer.Argument(help="Names or paths (default: all).")] = None,
) -> None:
    """Validate vehicle files (scalars, maps, the maps against the declared ranges); exit 1 on any error."""
    from workbench.data.vehicles import VehicleError, check_vehicle, list_vehicles, vehicle_hash

    bad = 0
    for name in vehicles or list_vehicles():
        try:
            pt = check_vehicle(name)
            typer.echo(f"ok  {name}  hash {vehicle_hash(pt)}")
        except VehicleError as exc:
            bad += 1
            typer.echo(f"BAD {exc}")
    if bad:
        fail(f"{bad} vehicle file(s) failed the check")


@app.command("import-fastsim")
def import_cmd(
    name: Annotated[str, typer.Argument(help="A hybrid of the wheel: slug, scenario name or a unique part.")],
    wheel: Annotated[
        Path | None, typer.Option("--wheel", help="The already downloaded fastsim-2.1.5 wheel (offline).")
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Output folder (default data/vehicles).")] = None,
) -> None:
    """Write data/vehicles/fastsim-<name>.toml from a hybrid of the pinned fastsim wheel (sha256 checked)."""
    from workbench.data.errors import DataError
    from workbench.data.fastsim_vehicles import import_hybrid
    from workbench.data.fetch import download_wheel
    from workbench.data.vehicles import VehicleError, check_vehicle, vehicle_hash, vehicles_dir

    folder = out or vehicles_dir()
    try:
        if wheel is not None:
            path = import_hybrid(name, wheel, folder)
        else:
            with tempfile.TemporaryDirectory(prefix="workbench-fastsim-") as tmp:
                path = import_hybrid(name, download_wheel(Path(tmp)), folder)
        pt = check_vehicle(path)
    except (DataError, VehicleError) as exc:
        fail(str(exc))
        raise  # unreachable
    typer.echo(f"wrote {path} (checked, hash {vehicle_hash(pt)})")


def register(root: typer.Typer) -> None:
    """Add the ``vehicle`` group to the root CLI."""
    root.add_typer(app, name="vehicle")
