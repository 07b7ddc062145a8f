"""``workbench report``: render the committed result snapshots into the docs and the README, and write
snapshots from the stored runs (``report snapshot leaderboard|study``)."""

from __future__ import annotations

import shlex
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from workbench.cli._common import (
    BoardFileOption,
    ConfigOption,
    OnlyOption,
    SetOption,
    console,
    fail,
    strategy_keys,
)
from workbench.config import ConfigError
from workbench.data.errors import DataError
from workbench.paths import project_root

if TYPE_CHECKING:
    from workbench.studies import RunSpec

app = typer.Typer(
    help="Published results: snapshots of the stored runs, rendered into docs/results/ and the README.",
    invoke_without_command=True,
)
snapshot_app = typer.Typer(
    help="Write a snapshot (studies/published/*.json) from the stores, read-only.", no_args_is_help=True
)
app.add_typer(snapshot_app, name="snapshot")

CheckOption = Annotated[
    bool,
    typer.Option("--check", help="Write nothing; exit 1 naming each file that differs from the rendering."),
]
ProfileOption = Annotated[str, typer.Option("--profile", "-p", help="Budget profile: quick or paper.")]
StorageOption = Annotated[
    str | None,
    typer.Option("--storage", help="Optuna storage of the runs (default studies/storage/studies.journal)."),
]
OutOption = Annotated[
    Path | None, typer.Option("--out", help="Snapshot file (default studies/published/<kind>-...json).")
]


def _render(check: bool) -> None:
    from workbench.studies.published import SnapshotError
    from workbench.studies.report import ReadmeError, differing, write_report

    root = project_root()
    try:
        if check:
            bad = differing(root)
            for path in bad:
                console.print(f"differs: {path.relative_to(root)}", highlight=False)
            if bad:
                console.print("run `workbench report` (or `make report`) and commit the result")
                raise typer.Exit(1)
            console.print("the README and docs/results/ match the published snapshots")
            return
        changed = write_report(root)
    except (SnapshotError, ReadmeError) as exc:
        fail(str(exc), code=2)
        return
    for path in changed:
        console.print(f"wrote {path.relative_to(root)}", highlight=False)
    if not changed:
        console.print("up to date: the README and docs/results/ match the published snapshots")


@app.callback()
def report_cmd(ctx: typer.Context, check: CheckOption = False) -> None:
    """Render every studies/published/*.json into docs/results/ and the README's headline table."""
    if ctx.invoked_subcommand is None:
        _render(check)


@app.command("render")
def render_cmd(check: CheckOption = False) -> None:
    """Render every studies/published/*.json into docs/results/ and the README's headline table."""
    _render(check)


def _command(*parts: str | None) -> str:
    """The snapshot's own command line as given (options left out when not given)."""
    return shlex.join(["workbench", "report", "snapshot", *(p for p in parts if p is not None)])


def _opt(name: str, value: object) -> list[str]:
    return [] if value is None else [name, str(value)]


def _written(path: Path) -> None:
    root = project_root()
    shown = path.relative_to(root) if path.is_relative_to(root) else path
    console.print(f"wrote {shown}", highlight=False)


@snapshot_app.command("leaderboard")
def snapshot_leaderboard_cmd(
    profile: ProfileOption = "paper",
    definition: BoardFileOption = None,
    only: OnlyOption = None,
    storage: StorageOption = None,
    set_: SetOption = None,
    trainer: Annotated[
        str | None,
        typer.Option(
            "--trainer",
            help="The board's --trainer if it ran with one (part of the keys; default: the profile's).",
        ),
    ] = None,
    vehicle: Annotated[
        str | None,
        typer.Option("--vehicle", help="The board's --vehicle if it ran on one (part of the keys)."),
    ] = None,
    out: OutOption = None,
) -> None:
    """Snapshot the stored leaderboard of PROFILE: rows, ranks, verdicts and provenance (nothing trains)."""
    from workbench.studies.board_spec import load_leaderboard
    from workbench.studies.snapshot import leaderboard_file, leaderboard_snapshot, write

    sets = [x for s in set_ or () for x in ("--set", s)]
    command = _command(
        "leaderboard",
        "--profile",
        profile,
        *_opt("--file", definition),
        *_opt("--only", only),
        *_opt("--storage", storage),
        *sets,
        *_opt("--trainer", trainer),
        *_opt("--vehicle", vehicle),
        *_opt("--out", out),
    )
    try:
        board = load_leaderboard(definition).for_profile(profile).only(strategy_keys(only))
        board.profile(profile)
        snap = leaderboard_snapshot(board, profile, command, storage, tuple(set_ or ()), trainer, vehicle)
    except (ConfigError, DataError) as exc:
        fail(str(exc), code=2)
        return
    _written(write(snap, out or leaderboard_file(profile)))
    if not snap["complete"]:
        console.print("note: the board is incomplete (its notes say which cells are missing)")


@snapshot_app.command("vehicles")
def snapshot_vehicles_cmd(
    vehicles: Annotated[
        str | None, typer.Option("--vehicles", help="Comma-separated vehicle names (default: all files).")
    ] = None,
    out: OutOption = None,
) -> None:
    """Run DP, ECMS, A-ECMS and the rule of every vehicle on UDDS, HWFET, TDC1, TDC2 (CPU: minutes)."""
    from workbench.data.vehicles import VehicleError
    from workbench.studies.published import published_dir
    from workbench.studies.snapshot import write
    from workbench.studies.vehicle_page import FILE_NAME
    from workbench.studies.vehicle_table import vehicles_snapshot

    command = _command("vehicles", *_opt("--vehicles", vehicles), *_opt("--out", out))
    names = None if vehicles is None else [v.strip() for v in vehicles.split(",") if v.strip()]
    try:
        snap = vehicles_snapshot(command, names)
    except (VehicleError, DataError) as exc:
        fail(str(exc), code=2)
        return
    _written(write(snap, out or published_dir() / FILE_NAME))


@snapshot_app.command("study")
def snapshot_study_cmd(
    name: Annotated[str, typer.Argument(help="Study name (or its .toml file).")],
    profile: ProfileOption = "paper",
    storage: StorageOption = None,
    config: ConfigOption = None,
    set_: SetOption = None,
    study_name: Annotated[
        str | None, typer.Option("--study-name", help="Optuna study name (default NAME-PROFILE).")
    ] = None,
    out: OutOption = None,
) -> None:
    """Snapshot a study's summary (conditions, claims, baselines) and provenance from the stores."""
    from workbench.studies import RunSpec, load_definition
    from workbench.studies.snapshot import study_file, study_snapshot, write

    sets = [x for s in set_ or () for x in ("--set", s)]
    command = _command(
        "study",
        name,
        "--profile",
        profile,
        *_opt("--storage", storage),
        *_opt("--config", config),
        *sets,
        *_opt("--study-name", study_name),
        *_opt("--out", out),
    )
    try:
        defn = load_definition(name)
        defn.profile(profile)
        spec = RunSpec(
            definition=defn,
            profile=profile,
            storage_url=storage,
            config_path=None if config is None else str(config),
            overrides=tuple(set_ or ()),
            study_name=study_name,
        )
        snap = study_snapshot(spec, command)
    except (ConfigError, DataError) as exc:
        fail(str(exc), code=2)
        return
    except KeyError:
        where = f"under profile {profile!r} in this storage{_profiles(spec)}"
        fail(f"study {name!r} has no stored runs {where}", code=2)
        return
    _written(write(snap, out or study_file(defn.name, profile)))


def _profiles(spec: RunSpec) -> str:
    """``; it is stored under --profile quick`` when the storage holds the study under other profiles."""
    import optuna

    from workbench.studies.storage import open_storage

    stem = f"{spec.definition.name}-"
    names = optuna.get_all_study_names(open_storage(spec.storage_url))
    have = sorted(n[len(stem) :] for n in names if n.startswith(stem))
    return f"; it is stored under --profile {', '.join(have)}" if have else ""


def register(root: typer.Typer) -> None:
    root.add_typer(app, name="report")
