"""Figures of the dataset layer: the pool's speed and acceleration profiles (the paper's Fig. 3)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import plotly.graph_objects as go
from plotly.colors import qualitative
from plotly.subplots import make_subplots

from workbench.cycles import Cycle

_PALETTE: tuple[str, ...] = tuple(qualitative.Dark24)


def pool_profiles_figure(
    cycles: Sequence[Cycle],
    targets: Sequence[str] = (),
    title: str = "Driving-cycle pool: speed and acceleration profiles",
) -> go.Figure:
    """Two stacked panels, speed (m/s) and acceleration (m/s2) over time, one trace per cycle.

    Each cycle keeps one colour in both panels; targets are drawn thicker and opaque and named
    ``TDC1``/``TDC2`` in the legend; clicking a legend entry toggles a cycle in both panels (shared legend
    group). Pure function: no files, no global state.
    """
    fig = make_subplots(
        rows=2,
        cols=1,
        shared_xaxes=True,
        vertical_spacing=0.06,
        subplot_titles=("Speed", "Acceleration"),
    )
    for k, cycle in enumerate(cycles):
        t_s = np.arange(cycle.duration_s, dtype=np.float64)
        is_target = cycle.cycle_id in targets
        label = (
            f"TDC{list(targets).index(cycle.cycle_id) + 1} {cycle.cycle_id}"
            if is_target
            else f"Cycle {k + 1} {cycle.cycle_id}"
        )
        style = {"width": 2.5 if is_target else 1.0, "color": _PALETTE[k % len(_PALETTE)]}
        for row, y in ((1, cycle.speed_m_per_s), (2, cycle.accel_m_per_s2)):
            fig.add_trace(
                go.Scatter(
                    x=t_s,
                    y=y,
                    mode="lines",
                    name=label,
                    legendgroup=cycle.cycle_id,
                    showlegend=row == 1,
                    line=style,
                    opacity=1.0 if is_target else 0.55,
                    hovertemplate=f"{cycle.cycle_id}<br>t=%{{x}} s<br>%{{y:.2f}}<extra></extra>",
                ),
                row=row,
                col=1,
            )
    fig.update_yaxes(title_text="speed [m/s]", row=1, col=1)
    fig.update_yaxes(title_text="acceleration [m/s²]", row=2, col=1)
    fig.update_xaxes(title_text="time [s]", row=2, col=1)
    fig.update_layout(title=title, height=700, template="plotly_white", legend={"font": {"size": 10}})
    return fig
