"""Figure builders on a small in-memory study: the expected traces, axes and units."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from workbench.figures.builders import (
    StudentRun,
    StudyData,
    loss_figure,
    mean_band,
    normalized_learning_curves,
    power_boxplot_figure,
    power_split_figure,
    target_speed_figure,
    total_reward_heatmap,
    trajectory_figure,
)

LEVELS = ("5 SDC", "10 SDC", "20 SDC")
TARGETS = ("tdc1", "tdc2")


def _traj(n: int, offset: float) -> pl.DataFrame:
    t = np.arange(n, dtype=np.float64)
    return pl.DataFrame(
        {
            "t_s": t,
            "speed_m_per_s": 10 + np.sin(t / 10),
            "soc": 0.65 - 0.0001 * t + offset,
            "engine_power_kw": 10 + offset * 100 + np.cos(t),
            "battery_power_kw": 2 - offset * 100 + np.sin(t),
            "engine_torque_nm": 60 + offset * 100 + 0 * t,
            "reward": -0.3 - offset + 0 * t,
        }
    )


@pytest.fixture()
def study() -> StudyData:
    runs = []
    for k, level in enumerate(LEVELS):
        for target in TARGETS:
            for seed in (0, 1, 2):
                off = 0.01 * k + 0.001 * seed
                runs.append(
                    StudentRun(
                        run_id=f"{level}-{target}-{seed}",
                        level=level,
                        target=target,
                        seed=seed,
                        trajectory=_traj(50, off),
                        episode_rewards=np.linspace(-200, -100 + k, 20) + seed,
                        losses={"loss": np.linspace(5, 1, 12) + k},
                        metrics={"total_reward": -100.0 + 5 * k + seed},
                    )
                )
    return StudyData("source_count", LEVELS, TARGETS, tuple(runs), {("dp", "tdc1"): _traj(50, -0.02)})


def _names(fig: object) -> list[str]:
    return [tr.name for tr in fig.data]  # type: ignore[attr-defined]


def test_mean_band_is_a_t_interval() -> None:
    mean, low, high = mean_band([np.array([1.0, 2.0]), np.array([3.0, 4.0])])
    np.testing.assert_allclose(mean, [2.0, 3.0])
    # t(0.975, 1) = 12.706, sd = sqrt(2), half = 12.706 * sqrt(2) / sqrt(2)
    np.testing.assert_allclose(high - mean, [12.706, 12.706], atol=1e-3)
    assert np.all(low < mean)


def test_soc_figure_has_levels_bands_and_dp(study: StudyData) -> None:
    fig = trajectory_figure(study, "soc", "SOC (-)", "Fig. 5")
    names = _names(fig)
    for level in LEVELS:
        assert f"{level} (mean of 3 seeds)" in names
        assert f"{level} 95 % band" in names
    assert "DP optimum" in names  # tdc1 has a DP baseline
    assert names.count("DP optimum") == 1
    assert fig.layout.yaxis.title.text == "SOC (-)"
    assert fig.layout.xaxis.title.text == "time (s)"
    mean_trace = next(t for t in fig.data if t.name == "5 SDC (mean of 3 seeds)")
    np.testing.assert_allclose(mean_trace.y[0], 0.65 + 0.001, rtol=1e-9)


def test_torque_figure_zoom_column(study: StudyData) -> None:
    fig = trajectory_figure(study, "engine_torque_nm", "engine torque (Nm)", "Fig. 7", zoom_s=(0.0, 300.0))
    assert list(fig.layout.xaxis2.range) == [0.0, 300.0]
    assert fig.layout.yaxis.title.text == "engine torque (Nm)"


def test_power_split_and_boxplot(study: StudyData) -> None:
    fig = power_split_figure(study, "Fig. 6")
    assert {"engine power (mean of 3 seeds)", "battery power (mean of 3 seeds)"} <= set(_names(fig))
    assert fig.layout.yaxis.title.text == "power (kW)"
    box = power_boxplot_figure(study, "Fig. 10")
    assert {t.type for t in box.data} == {"box"}
    assert len(box.data) == len(LEVELS) * len(TARGETS) * 2


def test_heatmap_values_are_means(study: StudyData) -> None:
    fig = total_reward_heatmap(study, "Fig. 8")
    z = np.asarray(fig.data[0].z)
    assert z.shape == (2, 3)
    np.testing.assert_allclose(z[0], [-99.0, -94.0, -89.0])
    assert "n=3" in fig.data[0].text[0][0]


def test_learning_curves_are_normalised(study: StudyData) -> None:
    fig = normalized_learning_curves(study, "Fig. 13")
    means = [t for t in fig.data if t.name and t.name.endswith("seeds)")]
    assert means
    for trace in means:
        assert np.min(trace.y) >= -1e-9 and np.max(trace.y) <= 1 + 1e-9
    assert fig.layout.xaxis.title.text == "episode"


def test_loss_figure_four_panels(study: StudyData) -> None:
    fig = loss_figure(study, "Fig. 14")
    assert [a.text for a in fig.layout.annotations] == [
        "original points",
        "lines",
        "smooth approximation",
        "linear approximation",
    ]
    fit = [t for t in fig.data if t.xaxis == "x4"]
    assert len(fit) == len(LEVELS)
    np.testing.assert_allclose(np.diff(fit[0].y), np.diff(fit[0].y)[0])  # a straight line


def test_target_speed_in_kmh(study: StudyData) -> None:
    fig = target_speed_figure(study)
    np.testing.assert_allclose(fig.data[0].y[0], 36.0)
    assert fig.layout.yaxis.title.text == "speed (km/h)"
