"""Write every figure of the finished studies into ``dashboards/`` and log them to the parent runs.

Layout: ``dashboards/index.html`` links one section per study (``<study>/`` for the paper profile,
``<study>-<profile>/`` for others) and a ``dataset/`` section (Fig. 3 from the pool manifest). Each
section has its own ``index.html``, one HTML page per figure and, where Chromium is available, a PNG.
A study's ``index.html`` starts with its results table, claim verdicts and runs
(:mod:`workbench.figures.study_page`); its figures overlay DP and the baselines, computed where the store
has no run of them (:mod:`workbench.figures.overlays`), and end with the engine's operating points on
its fuel map (a figure the paper lacks).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path

import mlflow
import plotly.graph_objects as go

from workbench.data.vehicles import load_powertrain
from workbench.figures import builders as b
from workbench.figures.overlays import complete_baselines
from workbench.figures.pages import FigurePage, browser_path, write_figure_page, write_index, write_top_index
from workbench.figures.study_page import DEFAULT_MLFLOW_UI_URL, claims_html, results_html, runs_html
from workbench.figures.tracked import (
    LAYOUTS,
    NoStudyRunsError,
    load_results,
    load_study,
    studies_in_store,
    target_vehicles,
)

Builder = Callable[[b.StudyData], go.Figure]


@dataclasses.dataclass(frozen=True)
class FigureSpec:
    """One figure of a study: file name, paper figure it reproduces, builder."""

    name: str
    title: str
    builder: Builder


def _traj(column: str, y_title: str, title: str, zoom: tuple[float, float] | None = None) -> Builder:
    return lambda data: b.trajectory_figure(data, column, y_title, title, zoom)


def _fuel_map(data: b.StudyData) -> go.Figure:
    pt = load_powertrain(data.env.vehicle if data.env is not None else "paper")
    title = "Engine operating points on the fuel map (BSFC), per condition and TDC"
    return b.fuel_map_figure(data, pt.engine_map, pt.ool, title)


FUEL_MAP = FigureSpec("ems_fuel_map", "EMS: engine operating points on the fuel map", _fuel_map)


FIGURES: dict[str, tuple[FigureSpec, ...]] = {
    "source_count": (
        FigureSpec(
            "fig04_targets", "Fig. 4: the two target driving cycles", lambda d: b.target_speed_figure(d)
        ),
        FigureSpec(
            "fig05_soc", "Fig. 5: SOC for 5/10/20 SDC", _traj("soc", "SOC (-)", "Fig. 5: SOC trajectories")
        ),
        FigureSpec(
            "fig06_power_split",
            "Fig. 6: engine vs battery power",
            lambda d: b.power_split_figure(d, "Fig. 6: power split between engine and battery"),
        ),
        FigureSpec(
            "fig07_engine_torque",
            "Fig. 7: engine torque, zoom [0, 300] s",
            _traj("engine_torque_nm", "engine torque (Nm)", "Fig. 7: engine torque", (0.0, 300.0)),
        ),
        FigureSpec(
            "fig08_total_reward",
            "Fig. 8: total reward by SDC count and TDC, with DP and the baselines",
            lambda d: b.total_reward_bars(d, "Fig. 8: total reward (eq. 7), mean and 95 % CI over seeds"),
        ),
        FigureSpec(
            "fig08b_total_reward_heatmap",
            "Fig. 8 (heat map view): total reward by SDC count and TDC",
            lambda d: b.total_reward_heatmap(d, "Fig. 8: total reward (eq. 7), mean and 95 % CI over seeds"),
        ),
        FUEL_MAP,
    ),
    "target_inclusion": (
        FigureSpec(
            "fig09_soc",
            "Fig. 9: SOC, SDC including vs excluding the TDC",
            _traj("soc", "SOC (-)", "Fig. 9: SOC"),
        ),
        FigureSpec(
            "fig10_power_boxplot",
            "Fig. 10: engine and battery power distributions",
            lambda d: b.power_boxplot_figure(d, "Fig. 10: engine (ICE) and battery (Bat) power"),
        ),
        FigureSpec(
            "fig11_engine_torque",
            "Fig. 11: engine torque, including vs excluding",
            _traj("engine_torque_nm", "engine torque (Nm)", "Fig. 11: engine torque", (0.0, 300.0)),
        ),
        FigureSpec(
            "fig12_reward",
            "Fig. 12: reward trajectories",
            _traj("reward", "reward (-)", "Fig. 12: reward per second"),
        ),
        FUEL_MAP,
    ),
    "transfer_vs_scratch": (
        FigureSpec(
            "fig13_learning_curves",
            "Fig. 13: normalised cumulative reward, with vs without transfer",
            lambda d: b.normalized_learning_curves(d, "Fig. 13: normalised cumulative reward per episode"),
        ),
        FigureSpec(
            "fig14_loss",
            "Fig. 14: PPO loss, with vs without transfer",
            lambda d: b.loss_figure(d, "Fig. 14: PPO loss per update (points, lines, smoothed, linear fit)"),
        ),
        FUEL_MAP,
    ),
    # one page per target vehicle (build_study); its levels are the source vehicles and scratch
    "cross_vehicle": (
        FigureSpec(
            "learning_curves",
            "Normalised cumulative reward on the target vehicle, by source vehicle",
            lambda d: b.normalized_learning_curves(
                d, "Normalised cumulative reward per episode, by source vehicle"
            ),
        ),
        FigureSpec(
            "total_reward",
            "Total reward by source vehicle and TDC, with DP and the baselines of the target vehicle",
            lambda d: b.total_reward_bars(d, "Total reward (eq. 7), mean and 95 % CI over seeds"),
        ),
        FigureSpec(
            "soc",
            "SOC on the target vehicle, by source vehicle",
            _traj("soc", "SOC (-)", "SOC trajectories"),
        ),
        FUEL_MAP,
    ),
}


def section_folder(study: str, profile: str, target_vehicle: str | None = None) -> str:
    """The dashboard folder of a study and profile (and target vehicle: a page each)."""
    name = study if target_vehicle is None else f"{study}-{target_vehicle}"
    return name if profile == "paper" else f"{name}-{profile}"


def study_sections(client: mlflow.MlflowClient, study: str, profile: str) -> list[tuple[str, str | None]]:
    """The pages of a study: ``(folder, target vehicle)``, one per target vehicle of its runs
    (:func:`~workbench.figures.tracked.target_vehicles`), else one with None."""
    vehicles = target_vehicles(client, study, profile)
    if not vehicles:
        return [(section_folder(study, profile), None)]
    return [(section_folder(study, profile, v), v) for v in vehicles]


def _caption(spec: FigureSpec, data: b.StudyData) -> str:
    seeds = data.seeds()
    ids = ", ".join(r.run_id[:8] for r in data.runs)
    what = spec.title.split(":")[0]
    lead = f"Reproduces the paper's {what}." if what.startswith("Fig.") else "Not in the paper."
    return f"{lead} {len(data.runs)} runs, seeds {seeds}, levels {', '.join(data.levels)}; runs {ids}."


def build_study(
    client: mlflow.MlflowClient,
    study: str,
    profile: str,
    out_root: Path,
    png: bool = True,
    mlflow_ui_url: str = DEFAULT_MLFLOW_UI_URL,
) -> list[FigurePage]:
    """Write the figures and page of one study and log the figures (PNG + plotly JSON) to its parent run.

    The baselines the store lacks for the study's env config are computed first (DP from its disk cache),
    so every trajectory and reward figure shows them; the page opens with the study's results, verdicts
    and runs (links into the MLflow UI at ``mlflow_ui_url``).
    """
    out: list[FigurePage] = []
    for name, vehicle in study_sections(client, study, profile):
        data = complete_baselines(load_study(client, study, profile, vehicle))
        folder = out_root / name
        figures = [spec.builder(data) for spec in FIGURES[study]]
        pages = [
            write_figure_page(fig, folder, spec.name, spec.title, _caption(spec, data), png=png)
            for spec, fig in zip(FIGURES[study], figures, strict=True)
        ]
        on = "" if vehicle is None else f", target vehicle {vehicle}"
        title = f"{study} ({profile} profile{on})"
        results = load_results(client, data.parent_run_id, study, profile)
        blocks = (results_html(results), claims_html(results), runs_html(data, mlflow_ui_url))
        intro = f"{len(data.runs)} tracked runs; seeds {data.seeds()}."
        write_index(folder, title, pages, intro=intro, blocks=blocks)
        parent = data.parent_run_id
        if parent is not None:
            prefix = "figures" if vehicle is None else f"figures/{vehicle}"
            for page, fig in zip(pages, figures, strict=True):
                client.log_text(parent, fig.to_json(), f"{prefix}/{page.name}.json")
                if page.png_path is not None:
                    client.log_artifact(parent, str(page.png_path), prefix)
        out += pages
    return out


def build_dataset(out_root: Path, png: bool = True) -> list[FigurePage]:
    """Fig. 3 (speed and acceleration of the cycle pool) from the committed pool manifest."""
    from workbench.data import load_cycles, load_pool
    from workbench.data.figures import pool_profiles_figure

    pool = load_pool()
    fig = pool_profiles_figure(load_cycles(pool.cycle_ids), targets=pool.targets)
    targets = ", ".join(pool.targets)
    caption = f"Reproduces the paper's Fig. 3: the {len(pool.cycle_ids)} pool cycles; targets {targets}."
    page = write_figure_page(
        fig, out_root / "dataset", "fig03_pool", "Fig. 3: the cycle pool", caption, png=png
    )
    write_index(out_root / "dataset", "dataset", [page])
    return [page]


@dataclasses.dataclass(frozen=True)
class BuildReport:
    sections: list[tuple[str, str, str]]  # (folder, title, caption) for the top index
    skipped: list[str]
    png: bool


def build_all(
    client: mlflow.MlflowClient,
    out_root: Path,
    studies: Sequence[str] | None = None,
    dataset: bool = True,
    mlflow_ui_url: str = DEFAULT_MLFLOW_UI_URL,
) -> BuildReport:
    """Figures of every finished study in the store (or of ``studies``), the dataset, and the top index."""
    png = browser_path() is not None
    sections: list[tuple[str, str, str]] = []
    skipped: list[str] = []
    if dataset:
        try:
            pages = build_dataset(out_root, png=png)
            sections.append(("dataset", "Dataset: the cycle pool", f"{len(pages)} figure (paper Fig. 3)"))
        except (FileNotFoundError, ValueError) as exc:
            skipped.append(f"dataset: {exc}")
    for study, profile in studies_in_store(client):
        if study not in LAYOUTS or (studies and study not in studies):
            continue
        try:
            pages = build_study(client, study, profile, out_root, png=png, mlflow_ui_url=mlflow_ui_url)
        except NoStudyRunsError as exc:
            skipped.append(str(exc))
            continue
        for folder, vehicle in study_sections(client, study, profile):
            figs = ", ".join(p.title.split(":")[0] for p in pages if p.html_path.parent.name == folder)
            on = "" if vehicle is None else f", target vehicle {vehicle}"
            sections.append((folder, f"{study} ({profile} profile{on})", figs))
    for folder, profile in (("leaderboard", "paper"), ("leaderboard-quick", "quick")):
        if (out_root / folder / "index.html").exists():  # written by `workbench leaderboard`
            caption = (
                "strategies ranked on targets, held-out and certification cycles (`workbench leaderboard`)"
            )
            sections.append((folder, f"Leaderboard ({profile} profile)", caption))
    write_top_index(out_root, sections)
    (out_root / "manifest.json").write_text(json.dumps({"sections": sections, "skipped": skipped}, indent=2))
    return BuildReport(sections, skipped, png)
