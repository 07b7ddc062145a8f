"""One builder per paper figure: pure functions from tracked study data to a plotly Figure.

The builders never touch MLflow or training state: :mod:`workbench.figures.tracked` loads a
:class:`StudyData` from the tracking store and the builders only draw it, so any finished study can be
drawn again at any time and the builders are tested on small in-memory fixtures.

Beyond the paper, seeds are shown as a mean line with a 95 % Student-t band, and the DP optimum (and
ECMS where tracked) is overlaid on trajectory and reward figures.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt
import plotly.graph_objects as go
import polars as pl
from plotly.subplots import make_subplots
from scipy import stats as _st

from workbench.stats import mean_ci95

FloatArray = npt.NDArray[np.float64]

LEVEL_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
BASELINE_STYLE = {"dp": ("#000000", "dash", "DP optimum"), "ecms": ("#7f7f7f", "dot", "ECMS")}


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


@dataclasses.dataclass(frozen=True)
class StudyData:
    """Everything the figures of one study need, loaded from the tracking store."""

    study: str
    levels: tuple[str, ...]  # factor levels in display order
    targets: tuple[str, ...]  # TDC ids in display order (TDC1, TDC2)
    runs: tuple[StudentRun, ...]
    baselines: Mapping[tuple[str, str], pl.DataFrame]  # (baseline name, cycle id) -> trajectory
    target_labels: Mapping[str, str] = dataclasses.field(default_factory=dict)  # cycle id -> "TDC1"

    def label(self, target: str) -> str:
        """Display name of a target cycle, e.g. ``TDC1 (4108468_1_022)``."""
        name = self.target_labels.get(target)
        return f"{name} ({target})" if name else f"TDC {target}"

    def select(self, level: str, target: str) -> list[StudentRun]:
        return [r for r in self.runs if r.level == level and r.target == target]

    def seeds(self) -> list[int]:
        return sorted({r.seed for r in self.runs})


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
    fig.add_trace(
        go.Scatter(
            x=x,
            y=mean,
            mode="lines",
            name=label,
            legendgroup=name,
            line={"color": color, "width": 1.5},
            showlegend=showlegend,
        ),
        row=row,
        col=col,
    )


def _add_baselines(
    fig: go.Figure, data: StudyData, target: str, column: str, row: int, col: int, showlegend: bool
) -> None:
    for name, (color, dash, label) in BASELINE_STYLE.items():
        traj = data.baselines.get((name, target))
        if traj is None or column not in traj.columns:
            continue
        fig.add_trace(
            go.Scatter(
                x=traj["t_s"].to_numpy(),
                y=traj[column].to_numpy(),
                mode="lines",
                name=label,
                legendgroup=label,
                line={"color": color, "dash": dash, "width": 1.2},
                showlegend=showlegend,
            ),
            row=row,
            col=col,
        )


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
    """Engine vs battery power per level, one row per TDC and one column per level (Fig. 6)."""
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
            fig.update_xaxes(title_text="time (s)", row=i, col=j)
        fig.update_yaxes(title_text="power (kW)", row=i, col=1)
    return _layout(fig, title, 330 * len(data.targets) + 120)


def power_boxplot_figure(data: StudyData, title: str) -> go.Figure:
    """Distribution of engine and battery power per level and TDC, all seeds pooled (Fig. 10)."""
    fig = make_subplots(rows=1, cols=len(data.targets), subplot_titles=[data.label(t) for t in data.targets])
    for j, target in enumerate(data.targets, start=1):
        for k, level in enumerate(data.levels):
            runs = data.select(level, target)
            for column, short in (("engine_power_kw", "ICE"), ("battery_power_kw", "Bat")):
                series = _trajectory_series(runs, column)
                if not series:
                    continue
                values = np.concatenate(series)
                fig.add_trace(
                    go.Box(
                        y=values,
                        x=[short] * values.size,
                        name=level,
                        legendgroup=level,
                        boxpoints=False,
                        marker_color=LEVEL_COLORS[k % len(LEVEL_COLORS)],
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


def normalized_learning_curves(data: StudyData, title: str) -> go.Figure:
    """Normalised cumulative (episode total) reward over training episodes per level and TDC (Fig. 13).

    Normalisation per TDC: 0 = the worst and 1 = the best episode reward of any run on that TDC, so
    curves of both levels share one scale.
    """
    fig = make_subplots(rows=1, cols=len(data.targets), subplot_titles=[data.label(t) for t in data.targets])
    for j, target in enumerate(data.targets, start=1):
        runs = [r for r in data.runs if r.target == target and r.episode_rewards.size]
        if not runs:
            continue
        lo = min(float(r.episode_rewards.min()) for r in runs)
        hi = max(float(r.episode_rewards.max()) for r in runs)
        scale = hi - lo if hi > lo else 1.0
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
