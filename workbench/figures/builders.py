"""One builder per paper figure: pure functions from tracked study data to a plotly Figure.

The builders never touch MLflow or training state: :mod:`workbench.figures.tracked` loads a
:class:`StudyData` from the tracking store and the builders only draw it, so any finished study can be
drawn again at any time and the builders are tested on small in-memory fixtures.

Beyond the paper, seeds are shown as a mean line with a 95 % Student-t band, the DP optimum and the
baselines (A-ECMS, rule-based, and ECMS, which is tuned knowing the whole cycle) are overlaid on every
trajectory and reward figure, and :func:`fuel_map_figure` adds the classic EMS view the paper lacks: the
engine's operating points over its fuel map.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt
import plotly.graph_objects as go
import polars as pl
from plotly.subplots import make_subplots
from scipy import stats as _st

from workbench.config import EnvConfig
from workbench.metrics import reward_gap_to_dp_pct
from workbench.powertrain import DT_S
from workbench.powertrain.maps import RPM_TO_RAD_PER_S, EngineMap, OperatingLine
from workbench.stats import MeanCI, mean_ci95

FloatArray = npt.NDArray[np.float64]

LEVEL_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
# Baseline name (workbench.baselines.BASELINES) -> (colour, line dash, label), in legend order: the
# optimum, the causal baselines, then ECMS, whose equivalence factor is tuned on the whole cycle.
BASELINE_STYLE = {
    "dp": ("#000000", "dash", "DP optimum"),
    "aecms": ("#17becf", "dashdot", "A-ECMS"),
    "rule": ("#bcbd22", "longdash", "rule-based"),
    "ecms": ("#7f7f7f", "dot", "ECMS (knows the cycle)"),
}


@dataclasses.dataclass(frozen=True)
class BaselineTrace:
    """One baseline on one target cycle: its env trajectory and metrics, tracked or computed.

    ``run_id``/``experiment_id``: the MLflow baseline run it was read from; None when it was computed
    for the figures (:mod:`workbench.figures.overlays`) and is tracked nowhere.
    """

    name: str  # dp | ecms | aecms | rule
    target: str
    trajectory: pl.DataFrame
    metrics: Mapping[str, float]  # total_reward (eq. 7), reward_gap_to_dp_pct, fuel, final SOC, ...
    run_id: str | None = None
    experiment_id: str | None = None


@dataclasses.dataclass(frozen=True)
class StudentRun:
    """One trained agent of a study evaluated on its target cycle, as tracked in MLflow."""

    run_id: str
    level: str  # factor-level label, e.g. "5 SDC", "SDC include TDC", "PPO with TL"
    target: str  # target cycle id
    seed: int
    trajectory: pl.DataFrame | None  # deterministic evaluation on the target, one row per second
    episode_rewards: FloatArray  # learning curve: total reward of each training episode
    losses: Mapping[str, FloatArray]  # per-update loss series, e.g. {"loss": ..., "value_loss": ...}
    metrics: Mapping[str, float]
    experiment_id: str = ""  # the MLflow experiment of the run (for its UI link)


@dataclasses.dataclass(frozen=True)
class StudyData:
    """Everything the figures of one study need, loaded from the tracking store."""

    study: str
    levels: tuple[str, ...]  # factor levels in display order
    targets: tuple[str, ...]  # TDC ids in display order (TDC1, TDC2)
    runs: tuple[StudentRun, ...]
    baselines: Mapping[tuple[str, str], BaselineTrace]  # (baseline name, cycle id) -> its trace
    target_labels: Mapping[str, str] = dataclasses.field(default_factory=dict)  # cycle id -> "TDC1"
    env: EnvConfig | None = None  # the env config the runs were trained and evaluated with (None: unknown)
    dataset: str = "cmap"  # the dataset the target cycle ids resolve in
    parent_run_id: str | None = None  # the study's parent run in MLflow
    parent_experiment_id: str | None = None
    notes: tuple[str, ...] = ()  # what the figures lack and why (e.g. a baseline that could not be run)

    def label(self, target: str) -> str:
        """Display name of a target cycle, e.g. ``TDC1 (4108468_1_022)``."""
        name = self.target_labels.get(target)
        return f"{name} ({target})" if name else f"TDC {target}"

    def select(self, level: str, target: str) -> list[StudentRun]:
        return [r for r in self.runs if r.level == level and r.target == target]

    def seeds(self) -> list[int]:
        return sorted({r.seed for r in self.runs})

    def dp_total_reward(self, target: str) -> float | None:
        """The eq. (7) DP optimum's total reward on ``target``: the DP baseline's, else the reference the
        runs' evaluation logged (``dp_total_reward``, same env config), else None."""
        dp = self.baselines.get(("dp", target))
        if dp is not None and "total_reward" in dp.metrics:
            return float(dp.metrics["total_reward"])
        logged = [
            r.metrics["dp_total_reward"]
            for r in self.runs
            if r.target == target and "dp_total_reward" in r.metrics
        ]
        return float(logged[0]) if logged else None

    def reward_gap(self, target: str, metrics: Mapping[str, float]) -> float | None:
        """``reward_gap_to_dp_pct`` of a run or baseline on ``target``: logged, else from its total reward
        and :meth:`dp_total_reward`; None when neither is known."""
        if "reward_gap_to_dp_pct" in metrics:
            return float(metrics["reward_gap_to_dp_pct"])
        dp = self.dp_total_reward(target)
        if dp is None or "total_reward" not in metrics:
            return None
        return reward_gap_to_dp_pct(metrics["total_reward"], dp)

    def reward_gaps(self, level: str, target: str) -> list[float]:
        """:meth:`reward_gap` of each run of a condition that has one."""
        gaps = (self.reward_gap(target, r.metrics) for r in self.select(level, target))
        return [g for g in gaps if g is not None]

    def baselines_on(self, target: str) -> list[BaselineTrace]:
        """The baselines available on ``target``, in :data:`BASELINE_STYLE` order."""
        return [self.baselines[(n, target)] for n in BASELINE_STYLE if (n, target) in self.baselines]


def mean_band(series: Sequence[FloatArray]) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Mean and 95 % t-band across equal-length series (truncated to the shortest)."""
    n = min(len(s) for s in series)
    stack = np.vstack([np.asarray(s[:n], dtype=np.float64) for s in series])
    mean = stack.mean(axis=0)
    if stack.shape[0] < 2:
        return mean, mean.copy(), mean.copy()
    half = _st.t.ppf(0.975, stack.shape[0] - 1) * stack.std(axis=0, ddof=1) / np.sqrt(stack.shape[0])
    return mean, mean - half, mean + half


def _rgba(hex_color: str, alpha: float) -> str:
    r, g, b = (int(hex_color[i : i + 2], 16) for i in (1, 3, 5))
    return f"rgba({r},{g},{b},{alpha})"


def _add_line(
    fig: go.Figure,
    x: npt.ArrayLike,
    y: npt.ArrayLike,
    name: str,
    line: Mapping[str, object],
    row: int,
    col: int,
    showlegend: bool,
    group: str | None = None,
) -> None:
    """One line trace in panel (row, col), in legend group ``group`` (default: its name)."""
    fig.add_trace(
        go.Scatter(
            x=x,
            y=y,
            mode="lines",
            name=name,
            legendgroup=group or name,
            line=dict(line),
            showlegend=showlegend,
        ),
        row=row,
        col=col,
    )


def _add_mean_band(
    fig: go.Figure,
    x: FloatArray,
    series: Sequence[FloatArray],
    name: str,
    color: str,
    row: int,
    col: int,
    showlegend: bool,
) -> None:
    mean, low, high = mean_band(series)
    x = x[: mean.size]
    label = f"{name} (mean of {len(series)} seeds)" if len(series) > 1 else name
    if len(series) > 1:
        fig.add_trace(
            go.Scatter(
                x=np.concatenate([x, x[::-1]]),
                y=np.concatenate([high, low[::-1]]),
                fill="toself",
                fillcolor=_rgba(color, 0.18),
                line={"width": 0},
                hoverinfo="skip",
                name=f"{name} 95 % band",
                legendgroup=name,
                showlegend=False,
            ),
            row=row,
            col=col,
        )
    _add_line(fig, x, mean, label, {"color": color, "width": 1.5}, row, col, showlegend, group=name)


def _add_baselines(
    fig: go.Figure,
    data: StudyData,
    target: str,
    column: str,
    row: int,
    col: int,
    showlegend: bool,
    names: Sequence[str] = tuple(BASELINE_STYLE),
    suffix: str = "",
) -> None:
    """Overlay the baselines' ``column`` on ``target`` (each in its :data:`BASELINE_STYLE`)."""
    for trace in data.baselines_on(target):
        if trace.name not in names or column not in trace.trajectory.columns:
            continue
        color, dash, label = BASELINE_STYLE[trace.name]
        line = {"color": color, "dash": dash, "width": 1.2}
        t_s, y = trace.trajectory["t_s"].to_numpy(), trace.trajectory[column].to_numpy()
        _add_line(fig, t_s, y, label + suffix, line, row, col, showlegend)


def _trajectory_series(runs: Sequence[StudentRun], column: str) -> list[FloatArray]:
    return [r.trajectory[column].to_numpy() for r in runs if r.trajectory is not None]


def _time_axis(runs: Sequence[StudentRun]) -> FloatArray:
    for r in runs:
        if r.trajectory is not None:
            return np.asarray(r.trajectory["t_s"].to_numpy(), dtype=np.float64)
    return np.zeros(0)


def _layout(fig: go.Figure, title: str, height: int) -> go.Figure:
    fig.update_layout(
        title=title,
        template="plotly_white",
        height=height,
        legend={"orientation": "h", "y": -0.12},
        margin={"l": 70, "r": 30, "t": 70, "b": 80},
    )
    return fig


def trajectory_figure(
    data: StudyData, column: str, y_title: str, title: str, zoom_s: tuple[float, float] | None = None
) -> go.Figure:
    """A per-second trajectory column per level, one row per TDC (Figs. 5, 7, 9, 11, 12).

    With ``zoom_s`` a second column repeats the traces on that time window (the paper's zoom-ins).
    """
    ncols = 2 if zoom_s else 1
    titles = []
    for target in data.targets:
        titles.append(data.label(target))
        if zoom_s:
            titles.append(f"{data.label(target)}, zoom [{zoom_s[0]:g}, {zoom_s[1]:g}] s")
    fig = make_subplots(rows=len(data.targets), cols=ncols, subplot_titles=titles, shared_yaxes=True)
    for i, target in enumerate(data.targets, start=1):
        for col in range(1, ncols + 1):
            first = i == 1 and col == 1
            for k, level in enumerate(data.levels):
                runs = data.select(level, target)
                series = _trajectory_series(runs, column)
                if not series:
                    continue
                color = LEVEL_COLORS[k % len(LEVEL_COLORS)]
                _add_mean_band(fig, _time_axis(runs), series, level, color, i, col, first)
            _add_baselines(fig, data, target, column, i, col, first)
            fig.update_xaxes(title_text="time (s)", row=i, col=col)
            if col == 2 and zoom_s:
                fig.update_xaxes(range=list(zoom_s), row=i, col=col)
        fig.update_yaxes(title_text=y_title, row=i, col=1)
    return _layout(fig, title, 330 * len(data.targets) + 120)


def power_split_figure(data: StudyData, title: str) -> go.Figure:
    """Engine vs battery power per level, one row per TDC and one column per level (Fig. 6).

    Each panel also draws the DP optimum's engine and battery power on the same TDC (dashed), the
    reference split the level's agent is to be compared with.
    """
    fig = make_subplots(
        rows=len(data.targets),
        cols=len(data.levels),
        shared_yaxes=True,
        subplot_titles=[f"{data.label(t)}: {lv}" for t in data.targets for lv in data.levels],
    )
    for i, target in enumerate(data.targets, start=1):
        for j, level in enumerate(data.levels, start=1):
            runs = data.select(level, target)
            t = _time_axis(runs)
            for column, name, color in (
                ("engine_power_kw", "engine power", "#d62728"),
                ("battery_power_kw", "battery power", "#1f77b4"),
            ):
                series = _trajectory_series(runs, column)
                if series:
                    _add_mean_band(fig, t, series, name, color, i, j, i == 1 and j == 1)
                dp = data.baselines.get(("dp", target))
                if dp is not None and column in dp.trajectory.columns:
                    line = {"color": _darker(color), "dash": "dash", "width": 1.0}
                    t_s, y = dp.trajectory["t_s"].to_numpy(), dp.trajectory[column].to_numpy()
                    _add_line(fig, t_s, y, f"DP optimum: {name}", line, i, j, i == 1 and j == 1)
            fig.update_xaxes(title_text="time (s)", row=i, col=j)
        fig.update_yaxes(title_text="power (kW)", row=i, col=1)
    return _layout(fig, title, 330 * len(data.targets) + 120)


def _darker(hex_color: str, factor: float = 0.55) -> str:
    r, g, b = (int(int(hex_color[i : i + 2], 16) * factor) for i in (1, 3, 5))
    return f"#{r:02x}{g:02x}{b:02x}"


def power_boxplot_figure(data: StudyData, title: str) -> go.Figure:
    """Distribution of engine and battery power per level and TDC, all seeds pooled (Fig. 10), next to
    the baselines' on the same TDC."""
    fig = make_subplots(rows=1, cols=len(data.targets), subplot_titles=[data.label(t) for t in data.targets])
    for j, target in enumerate(data.targets, start=1):
        groups = [  # (legend name, colour, trajectories pooled in its boxes)
            (level, LEVEL_COLORS[k % len(LEVEL_COLORS)], [r.trajectory for r in data.select(level, target)])
            for k, level in enumerate(data.levels)
        ]
        for trace in data.baselines_on(target):
            color, _, label = BASELINE_STYLE[trace.name]
            groups.append((label, color, [trace.trajectory]))
        for name, color, frames in groups:
            for column, short in (("engine_power_kw", "ICE"), ("battery_power_kw", "Bat")):
                series = [f[column].to_numpy() for f in frames if f is not None and column in f.columns]
                if not series:
                    continue
                values = np.concatenate(series)
                fig.add_trace(
                    go.Box(
                        y=values,
                        x=[short] * values.size,
                        name=name,
                        legendgroup=name,
                        boxpoints=False,
                        marker_color=color,
                        showlegend=(j == 1 and short == "ICE"),
                    ),
                    row=1,
                    col=j,
                )
        fig.update_yaxes(title_text="power (kW)", row=1, col=j)
    fig.update_layout(boxmode="group")
    return _layout(fig, title, 520)


def total_reward_heatmap(data: StudyData, title: str) -> go.Figure:
    """Mean total reward (eq. 7) per level (x) and TDC (y), annotated with the 95 % CI (Fig. 8)."""
    z = np.full((len(data.targets), len(data.levels)), np.nan)
    text: list[list[str]] = []
    for i, target in enumerate(data.targets):
        row_text = []
        for j, level in enumerate(data.levels):
            values = [
                r.metrics["total_reward"] for r in data.select(level, target) if "total_reward" in r.metrics
            ]
            if values:
                ci = mean_ci95(values)
                z[i, j] = ci.mean
                bounds = f"<br>[{ci.low:.1f}, {ci.high:.1f}]" if ci.n > 1 else ""
                row_text.append(f"{ci.mean:.1f}{bounds}<br>n={ci.n}")
            else:
                row_text.append("no runs")
        text.append(row_text)
    fig = go.Figure(
        go.Heatmap(
            z=z,
            x=list(data.levels),
            y=[data.label(t) for t in data.targets],
            text=text,
            texttemplate="%{text}",
            colorscale="Viridis",
            colorbar={"title": "total reward"},
        )
    )
    fig.update_xaxes(title_text="source driving cycles")
    return _layout(fig, title, 420)


def _ci_bar(
    fig: go.Figure,
    x: str,
    ci: MeanCI,
    color: str,
    name: str,
    row: int,
    col: int,
    showlegend: bool,
    values: Sequence[float] = (),
) -> None:
    """One bar at the mean with its 95 % CI as whiskers, and the values it averages as dots.

    The category label carries the mean, legible also where another bar sets a much larger scale.
    """
    has_ci = ci.n > 1 and math.isfinite(ci.low)
    x = f"{x}<br>{ci.mean:.4g}"
    fig.add_trace(
        go.Bar(
            x=[x],
            y=[ci.mean],
            name=name,
            legendgroup=name,
            marker_color=color,
            opacity=0.8,
            error_y={
                "type": "data",
                "symmetric": False,
                "array": [ci.high - ci.mean if has_ci else 0.0],
                "arrayminus": [ci.mean - ci.low if has_ci else 0.0],
                "visible": has_ci,
                "color": "#222",
                "thickness": 1.5,
                "width": 6,
            },
            hovertemplate=(
                f"{name}<br>mean %{{y:.4g}}"
                + (f"<br>95 % CI [{ci.low:.4g}, {ci.high:.4g}]" if has_ci else "")
                + f"<br>n = {ci.n}<extra></extra>"
            ),
            showlegend=showlegend,
        ),
        row=row,
        col=col,
    )
    if len(values) > 1:
        fig.add_trace(
            go.Scatter(
                x=[x] * len(values),
                y=list(values),
                mode="markers",
                marker={"color": "#222", "size": 5, "symbol": "circle-open"},
                name=f"{name}: seeds",
                legendgroup=name,
                showlegend=False,
                hoverinfo="y",
            ),
            row=row,
            col=col,
        )


def total_reward_bars(data: StudyData, title: str) -> go.Figure:
    """Total reward (eq. 7) per level as bars with 95 % CI whiskers, one column per TDC (Fig. 8).

    The TDC differ in scale (TDC2's reward is about 2.5 times TDC1's), so each TDC has its own panel and
    y axis; the DP optimum is the dashed line of each panel and the baselines are bars next to the
    levels. The second row shows the same as ``reward_gap_to_dp_pct`` (percent below DP's total reward),
    which puts both TDC on one scale.
    """
    fig = make_subplots(
        rows=2,
        cols=len(data.targets),
        subplot_titles=[f"{data.label(t)}: total reward, higher is better" for t in data.targets]
        + [f"{data.label(t)}: gap to DP, lower is better" for t in data.targets],
        vertical_spacing=0.16,
    )
    for j, target in enumerate(data.targets, start=1):
        for k, level in enumerate(data.levels):
            color = LEVEL_COLORS[k % len(LEVEL_COLORS)]
            rewards = [
                r.metrics["total_reward"] for r in data.select(level, target) if "total_reward" in r.metrics
            ]
            if rewards:
                _ci_bar(fig, level, mean_ci95(rewards), color, level, 1, j, j == 1, rewards)
            gaps = data.reward_gaps(level, target)
            if gaps:
                _ci_bar(fig, level, mean_ci95(gaps), color, level, 2, j, False, gaps)
        for trace in data.baselines_on(target):
            color, _, label = BASELINE_STYLE[trace.name]
            if "total_reward" in trace.metrics:
                one = mean_ci95([float(trace.metrics["total_reward"])])
                _ci_bar(fig, label, one, color, label, 1, j, j == 1)
            gap = data.reward_gap(target, trace.metrics)
            if gap is not None and trace.name != "dp":
                _ci_bar(fig, label, mean_ci95([gap]), color, label, 2, j, False)
        dp = data.dp_total_reward(target)
        if dp is not None:
            fig.add_hline(
                y=dp,
                line={"color": "#000", "dash": "dash", "width": 1.2},
                annotation_text=f"DP optimum {dp:.4g}",
                annotation_position="bottom right",
                row=1,
                col=j,
            )
            fig.add_hline(y=0.0, line={"color": "#000", "dash": "dash", "width": 1.2}, row=2, col=j)
        fig.update_yaxes(title_text="total reward (eq. 7)", row=1, col=j)
        fig.update_yaxes(title_text="reward_gap_to_dp_pct (%)", row=2, col=j)
    fig = _layout(fig, title, 820)
    fig.update_layout(barmode="overlay", bargap=0.3)  # one bar per category: no empty group slots
    return fig


_OPERATING_COLUMNS = (
    "engine_on",
    "engine_speed_rpm",
    "engine_torque_nm",
    "engine_power_kw",
    "fuel_rate_g_per_s",
)
BSFC_MIN_TORQUE_NM = 5.0  # below it BSFC grows without bound and its contours would crowd the plot


def _bsfc_grid(engine: EngineMap) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Brake-specific fuel consumption (g/kWh) of the engine map, NaN above full load and near 0 Nm."""
    speed = engine.speed_rpm
    torque = engine.torque_nm
    power_kw = np.outer(speed * RPM_TO_RAD_PER_S, torque) * 1e-3  # (n_speed, n_torque)
    full_load = np.interp(speed, engine.full_load_speed_rpm, engine.full_load_torque_nm)
    valid = (torque[None, :] >= BSFC_MIN_TORQUE_NM) & (torque[None, :] <= full_load[:, None] + 1e-9)
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = np.where(valid, engine.fuel_rate_g_per_s * 3600.0 / power_kw, np.nan)
    return speed, torque, bsfc


def fuel_map_figure(data: StudyData, engine: EngineMap, ool: OperatingLine, title: str) -> go.Figure:
    """Engine-on operating points over the fuel map: one row per TDC, one column per level and one for DP.

    BSFC contours (g/kWh) of ``engine``, its full-load curve and optimal operating line ``ool``; the
    points are every second the engine runs in the level's evaluation trajectories (all seeds), so a
    column shows where on the map that EMS puts the engine. The model runs the engine on the OOL, so the
    points lie on it (up to the projection's exceptions) and the EMS decides only how far along it:
    how often the engine runs at the low loads where BSFC is high. Each panel's title gives the share of
    seconds with the engine on and the mean BSFC over them (engine-on fuel over engine-on work).
    """
    columns = [*data.levels]
    if any(("dp", t) in data.baselines for t in data.targets):
        columns.append(BASELINE_STYLE["dp"][2])
    titles = []
    points: dict[tuple[int, int], tuple[FloatArray, FloatArray]] = {}
    for i, target in enumerate(data.targets, start=1):
        for j, column in enumerate(columns, start=1):
            if column in data.levels:
                frames = [r.trajectory for r in data.select(column, target) if r.trajectory is not None]
            else:
                frames = (
                    [data.baselines[("dp", target)].trajectory] if ("dp", target) in data.baselines else []
                )
            frames = [f for f in frames if set(_OPERATING_COLUMNS) <= set(f.columns)]
            name = f"{data.target_labels.get(target, target)}: {column}"
            if not frames:
                titles.append(f"{name}<br>no trajectory")
                continue
            both = pl.concat([f.select(_OPERATING_COLUMNS) for f in frames])
            on = both.filter(pl.col("engine_on"))
            share = on.height / both.height if both.height else 0.0
            points[(i, j)] = (on["engine_speed_rpm"].to_numpy(), on["engine_torque_nm"].to_numpy())
            fuel_g = float(on["fuel_rate_g_per_s"].sum()) * DT_S
            work_kwh = float(on["engine_power_kw"].sum()) * DT_S / 3600.0
            mean_bsfc = fuel_g / work_kwh if work_kwh > 0 else math.nan
            bsfc_text = f", mean BSFC {mean_bsfc:.0f} g/kWh" if math.isfinite(mean_bsfc) else ""
            titles.append(f"{name}<br>engine on {100 * share:.0f} % of the time{bsfc_text}")
    fig = make_subplots(
        rows=len(data.targets),
        cols=len(columns),
        shared_xaxes=True,
        shared_yaxes=True,
        subplot_titles=titles,
        horizontal_spacing=0.03,
        vertical_spacing=0.1,
    )
    speed, torque, bsfc = _bsfc_grid(engine)
    full_speed = engine.full_load_speed_rpm
    ool_rpm = ool.speed_rad_per_s / RPM_TO_RAD_PER_S
    for i in range(1, len(data.targets) + 1):
        for j, column in enumerate(columns, start=1):
            first = i == 1 and j == 1
            fig.add_trace(
                go.Contour(
                    x=speed,
                    y=torque,
                    z=bsfc.T,
                    contours={"start": 220, "end": 500, "size": 20, "coloring": "lines", "showlabels": True},
                    colorscale=[[0.0, "#2c7fb8"], [1.0, "#bdbdbd"]],
                    line={"width": 0.8},
                    showscale=False,
                    name="BSFC (g/kWh)",
                    hovertemplate="%{x:.0f} rpm, %{y:.0f} Nm: BSFC %{z:.0f} g/kWh<extra></extra>",
                ),
                row=i,
                col=j,
            )
            for x, y, name, color, width in (
                (full_speed, engine.full_load_torque_nm, "full-load torque", "#444", 1.5),
                (ool_rpm, ool.torque_nm, "optimal operating line", "#ff7f0e", 2.5),
            ):
                _add_line(fig, x, y, name, {"color": color, "width": width}, i, j, first)
            if (i, j) in points:
                x, y = points[(i, j)]
                color = LEVEL_COLORS[(j - 1) % len(LEVEL_COLORS)] if column in data.levels else "#000000"
                fig.add_trace(
                    go.Scatter(
                        x=x,
                        y=y,
                        mode="markers",
                        name=f"{column}: engine-on seconds",
                        legendgroup=column,
                        marker={"color": color, "size": 5, "opacity": 0.35},
                        showlegend=i == 1,
                    ),
                    row=i,
                    col=j,
                )
            fig.update_xaxes(
                title_text="engine speed (rpm)" if i == len(data.targets) else None, row=i, col=j
            )
        fig.update_yaxes(title_text="engine torque (Nm)", row=i, col=1)
    fig = _layout(fig, title, 400 * len(data.targets) + 160)
    fig.update_layout(margin={"t": 110})  # two-line panel titles
    # the OOL starts on the map's lowest speed: keep it off the panel's edge
    margin_rpm = 0.03 * float(speed[-1] - speed[0])
    fig.update_xaxes(range=[float(speed[0]) - margin_rpm, float(speed[-1])])
    fig.update_yaxes(range=[0.0, float(np.max(engine.full_load_torque_nm)) * 1.05])
    return fig


def normalized_learning_curves(data: StudyData, title: str) -> go.Figure:
    """Normalised cumulative (episode total) reward over training episodes per level and TDC (Fig. 13).

    Normalisation per TDC: 0 = the worst episode reward of any run on that TDC and 1 = the DP optimum's
    total reward (else the best episode's, should an episode beat DP or DP be unknown), so curves of both
    levels share one scale. The baselines' total rewards on the TDC are drawn as horizontal lines on it.
    """
    fig = make_subplots(rows=1, cols=len(data.targets), subplot_titles=[data.label(t) for t in data.targets])
    for j, target in enumerate(data.targets, start=1):
        runs = [r for r in data.runs if r.target == target and r.episode_rewards.size]
        if not runs:
            continue
        lo = min(float(r.episode_rewards.min()) for r in runs)
        hi = max(float(r.episode_rewards.max()) for r in runs)
        dp = data.dp_total_reward(target)
        hi = max(hi, dp) if dp is not None else hi
        scale = hi - lo if hi > lo else 1.0
        n_episodes = max(r.episode_rewards.size for r in runs)
        for trace in data.baselines_on(target):
            if "total_reward" not in trace.metrics:
                continue
            color, dash, label = BASELINE_STYLE[trace.name]
            level_value = (float(trace.metrics["total_reward"]) - lo) / scale
            line = {"color": color, "dash": dash, "width": 1.2}
            _add_line(fig, [1.0, float(n_episodes)], [level_value] * 2, label, line, 1, j, j == 1)
        for k, level in enumerate(data.levels):
            series = [
                (r.episode_rewards - lo) / scale for r in data.select(level, target) if r.episode_rewards.size
            ]
            if series:
                x = np.arange(1, min(s.size for s in series) + 1, dtype=np.float64)
                _add_mean_band(fig, x, series, level, LEVEL_COLORS[k % len(LEVEL_COLORS)], 1, j, j == 1)
        fig.update_xaxes(title_text="episode", row=1, col=j)
        fig.update_yaxes(title_text="normalised cumulative reward", row=1, col=j)
    return _layout(fig, title, 480)


def _ema(values: FloatArray, alpha: float = 0.1) -> FloatArray:
    out = np.empty_like(values)
    acc = values[0]
    for i, v in enumerate(values):
        acc = alpha * v + (1 - alpha) * acc
        out[i] = acc
    return out


def loss_figure(data: StudyData, title: str, loss_key: str = "loss") -> go.Figure:
    """The PPO loss per update, as points, lines, smoothed (EMA) and a linear fit (Fig. 14)."""
    panels = ("original points", "lines", "smooth approximation", "linear approximation")
    fig = make_subplots(rows=2, cols=2, subplot_titles=panels)
    cells = ((1, 1), (1, 2), (2, 1), (2, 2))
    for k, level in enumerate(data.levels):
        series = [r.losses[loss_key] for r in data.runs if r.level == level and loss_key in r.losses]
        series = [s for s in series if s.size]
        if not series:
            continue
        mean, _, _ = mean_band(series)
        x = np.arange(1, mean.size + 1, dtype=np.float64)
        color = LEVEL_COLORS[k % len(LEVEL_COLORS)]
        common = {"name": level, "legendgroup": level, "marker": {"color": color}, "line": {"color": color}}
        fig.add_trace(go.Scatter(x=x, y=mean, mode="markers", showlegend=True, **common), row=1, col=1)
        fig.add_trace(go.Scatter(x=x, y=mean, mode="lines", showlegend=False, **common), row=1, col=2)
        fig.add_trace(go.Scatter(x=x, y=_ema(mean), mode="lines", showlegend=False, **common), row=2, col=1)
        if mean.size >= 2:
            slope, intercept = np.polyfit(x, mean, 1)
            fit = slope * x + intercept
            fig.add_trace(go.Scatter(x=x, y=fit, mode="lines", showlegend=False, **common), row=2, col=2)
    for row, col in cells:
        fig.update_xaxes(title_text="PPO update", row=row, col=col)
        fig.update_yaxes(title_text=f"{loss_key} (mean over seeds)", row=row, col=col)
    return _layout(fig, title, 700)


def target_speed_figure(data: StudyData, title: str = "Fig. 4: target driving cycles") -> go.Figure:
    """Speed traces of the TDC (Fig. 4), taken from the tracked evaluation trajectories."""
    fig = make_subplots(rows=len(data.targets), cols=1, subplot_titles=[data.label(t) for t in data.targets])
    for i, target in enumerate(data.targets, start=1):
        runs = [r for r in data.runs if r.target == target and r.trajectory is not None]
        if runs and runs[0].trajectory is not None:
            traj = runs[0].trajectory
            fig.add_trace(
                go.Scatter(
                    x=traj["t_s"].to_numpy(),
                    y=traj["speed_m_per_s"].to_numpy() * 3.6,
                    mode="lines",
                    name=data.label(target),
                    line={"color": "#444"},
                ),
                row=i,
                col=1,
            )
        fig.update_xaxes(title_text="time (s)", row=i, col=1)
        fig.update_yaxes(title_text="speed (km/h)", row=i, col=1)
    return _layout(fig, title, 300 * len(data.targets) + 100)
