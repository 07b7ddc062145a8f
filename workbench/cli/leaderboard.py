"""``workbench leaderboard``: train what is missing through the study runner and rank every strategy."""

from __future__ import annotations

import math
import os
import signal
import types
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from workbench.cli._common import (
    BoardFileOption,
    JsonOption,
    OnlyOption,
    ProgressOption,
    SetOption,
    console,
    emit_json,
    emit_table,
    err_console,
    fail,
    strategy_keys,
)
from workbench.config import ConfigError
from workbench.data.errors import DataError
from workbench.data.vehicles import VehicleError
from workbench.paths import dashboards_dir

if TYPE_CHECKING:
    from workbench.studies.board_verdicts import Row, Standings


def _sigterm(signum: int, frame: types.FrameType | None) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def _ci(row: Row, metric: str) -> str:
    ci = row.stats[metric]
    if not math.isfinite(ci.mean):
        return "-"
    if row.n < 2 or not math.isfinite(ci.low):
        return f"{ci.mean:.3g}"
    return f"{ci.mean:.3g} [{ci.low:.3g}, {ci.high:.3g}]"


def _print(standings: Standings) -> None:
    from workbench.figures.leaderboard_page import SET_TITLES
    from workbench.studies.board_verdicts import ranked_by_set

    for cycle_set, ranked in ranked_by_set(standings.rows):
        table = []
        for rank, r in ranked:
            table.append(
                {
                    "cycle": r.cycle,
                    "rank": rank,
                    "strategy": r.strategy,
                    "causal": "yes" if r.causal else "no",
                    "n": r.n,
                    "gap to DP % (own final SOC)": _ci(r, "gap_to_dp_pct"),
                    "reward gap to DP %": _ci(r, "reward_gap_to_dp_pct"),
                    "final SOC": _ci(r, "final_soc"),
                }
            )
        emit_table(table, title=f"{SET_TITLES[cycle_set]}: mean [95 % CI] over seeds, ranked per cycle")
    for v in standings.verdicts:
        console.print(f"- {v.text}", highlight=False)
    for note in standings.notes:
        console.print(f"note: {note}", highlight=False)


def leaderboard_cmd(
    profile: Annotated[
        str, typer.Option("--profile", "-p", help="Budget profile: quick or paper.")
    ] = "paper",
    workers: Annotated[int, typer.Option("--workers", "-w", help="Worker processes (one per core).")] = 1,
    storage: Annotated[
        str | None,
        typer.Option(
            "--storage",
            help="Optuna storage shared with the studies (default studies/storage/studies.journal), so "
            "experts and students are reused.",
        ),
    ] = None,
    set_: SetOption = None,
    trainer: Annotated[
        str | None,
        typer.Option(
            "--trainer",
            help="ppo.trainer of the PPO, TD3 and SAC strategies (sb3 or vectorised; default: the profile's "
            "trainer, else their configs'). The DP clone keeps its own learner. Part of the keys: give "
            "it again to resume.",
        ),
    ] = None,
    definition: BoardFileOption = None,
    only: OnlyOption = None,
    page: Annotated[
        Path | None,
        typer.Option(
            "--page",
            help="Folder of the dashboard page (default dashboards/leaderboard, "
            "dashboards/leaderboard-quick for the quick profile).",
        ),
    ] = None,
    no_page: Annotated[bool, typer.Option("--no-page", help="Do not write the page.")] = False,
    png: Annotated[bool, typer.Option("--png/--no-png", help="PNG of each figure (needs Chromium).")] = True,
    results_dir: Annotated[
        Path | None,
        typer.Option("--results-dir", help="Studies' results under DIR/<study> (default studies/results/)."),
    ] = None,
    select_held_out: Annotated[
        bool,
        typer.Option(
            "--select-held-out",
            help="Write data/leaderboard_held_out.json by its rule (workbench.data.held_out) and exit.",
        ),
    ] = False,
    no_train: Annotated[
        bool,
        typer.Option(
            "--no-train",
            help="Rank what the stores hold now, read-only: train, evaluate and log nothing (strategies "
            "not run yet show as empty rows).",
        ),
    ] = False,
    vehicle: Annotated[
        str | None,
        typer.Option(
            "--vehicle",
            help="The vehicle to rank the strategies on: a name in data/vehicles/ or a path to a vehicle "
            "file (default: the strategies' own, the paper vehicle). Experts, students, baselines, the DP "
            "yardstick and the held-out rollouts all use it; its studies are its own.",
        ),
    ] = None,
    progress: ProgressOption = True,
    as_json: JsonOption = False,
) -> None:
    """Rank DP, ECMS, A-ECMS, the rule and the learned strategies on the targets, held-out and
    certification cycles (training what is missing through the study runner; the same command resumes)."""
    from workbench.progress import on_terminal
    from workbench.studies.board_spec import checked_specs, load_leaderboard
    from workbench.studies.leaderboard import rank_stored, run_leaderboard
    from workbench.studies.results import missing_board_message

    if select_held_out:
        from workbench.data.held_out import default_held_out_path, held_out_manifest, held_out_text

        path = default_held_out_path()
        path.write_text(held_out_text(held_out_manifest()))
        console.print(f"wrote {path}")
        return
    try:
        board = load_leaderboard(definition).for_profile(profile).only(strategy_keys(only))
        board.profile(profile)
    except (ConfigError, DataError) as exc:
        fail(str(exc), code=2)
        return
    signal.signal(signal.SIGTERM, _sigterm)
    cores = os.cpu_count() or 1
    if workers > cores:
        err_console.print(f"warning: {workers} workers on {cores} cores; one worker per core is fastest")
    try:
        if no_train:
            standings = rank_stored(
                board,
                profile,
                storage_url=storage,
                overrides=tuple(set_ or ()),
                results_root=results_dir,
                trainer=trainer,
                vehicle=vehicle,
            )
            hint = missing_board_message(
                checked_specs(board, profile, storage, tuple(set_ or ()), results_dir, trainer, vehicle)
            )
            if hint:
                err_console.print(hint)
        else:
            standings = run_leaderboard(
                board,
                profile,
                storage_url=storage,
                overrides=tuple(set_ or ()),
                workers=max(1, workers),
                # off a terminal the progress is plain lines on stderr, which --json's stdout keeps clear of
                progress=progress and (not as_json or not on_terminal()),
                results_root=results_dir,
                trainer=trainer,
                vehicle=vehicle,
            )
    except (ConfigError, DataError, VehicleError) as exc:
        fail(str(exc), code=2)
        return
    except KeyboardInterrupt:
        err_console.print("interrupted: run the same command again to resume")
        raise typer.Exit(130) from None
    if not no_page:
        from workbench.figures.leaderboard_page import write_leaderboard_page

        folder = page or dashboards_dir() / (
            "leaderboard" if profile == "paper" else f"leaderboard-{profile}"
        )
        index = write_leaderboard_page(standings, folder, png=png and not as_json)
        if not as_json:
            console.print(f"page: {index}")
    if as_json:
        emit_json(standings.to_json())
    else:
        _print(standings)
        if no_train:
            console.print(f"{standings.wall_s:.1f} s; ranked the stored runs (nothing trained or logged)")
        else:
            console.print(f"{standings.wall_s:.1f} s; MLflow leaderboard run {standings.run_id}")
    if no_train:  # a read-only look: incomplete is what the notes say, not an error
        return
    if not standings.complete:
        if not as_json:
            console.print("incomplete: run the same command again to resume the missing cells")
        raise typer.Exit(1)


def register(root: typer.Typer) -> None:
    root.command("leaderboard")(leaderboard_cmd)
