"""Figure builders on a small in-memory study: the expected traces, axes and units."""

from __future__ import annotations

import dataclasses

import numpy as np
import polars as pl
import pytest

from workbench.data.vehicles import load_powertrain
from workbench.figures.builders import (
    BaselineTrace,
    StudentRun,
    StudyData,
    fuel_map_figure,
    loss_figure,
    mean_band,
    normalized_learning_curves,
    power_boxplot_figure,
    power_split_figure,
    target_speed_figure,
    total_reward_bars,
    total_reward_heatmap,
    trajectory_figure,
)
from workbench.powertrain.maps import ENGINE_ANCHORS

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
            "engine_on": t % 2 == 0,  # every other second
            "engine_speed_rpm": 1500 + 0 * t,
            "fuel_rate_g_per_s": 2.0 + 0 * t,
        }
    )


def _baseline(name: str, target: str, total_reward: float, offset: float) -> BaselineTrace:
    return BaselineTrace(name, target, _traj(50, offset), {"total_reward": total_reward})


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
    baselines = {("dp", "tdc1"): _baseline("dp", "tdc1", -80.0, -0.02)}
    return StudyData("source_count", LEVELS, TARGETS, tuple(runs), baselines)


@pytest.fixture()
def with_baselines(study: StudyData) -> StudyData:
    """``study`` with DP and the three other baselines on both targets (DP: -80 and -200)."""
    dp = {"tdc1": -80.0, "tdc2": -200.0}
    traces = {}
    for target in TARGETS:
        for name, factor in (("dp", 1.0), ("aecms", 1.1), ("rule", 1.2), ("ecms", 1.05)):
            traces[(name, target)] = _baseline(name, target, dp[target] * factor, -0.02)
    return dataclasses.replace(study, baselines=traces)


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
    assert len([t for t in box.data if t.name in LEVELS]) == len(LEVELS) * len(TARGETS) * 2
    assert [t.name for t in box.data if t.name not in LEVELS] == ["DP optimum"] * 2  # ICE, Bat on tdc1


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


def test_trajectory_figures_overlay_dp_and_every_baseline(with_baselines: StudyData) -> None:
    fig = trajectory_figure(with_baselines, "soc", "SOC (-)", "Fig. 5")
    names = _names(fig)
    for label in ("DP optimum", "A-ECMS", "rule-based", "ECMS (knows the cycle)"):
        assert names.count(label) == len(TARGETS), label  # once per target row, in the legend once
    legend = [t.name for t in fig.data if t.showlegend is not False]
    assert legend.count("DP optimum") == 1
    split = power_split_figure(with_baselines, "Fig. 6")
    dp_engine = [t for t in split.data if t.name == "DP optimum: engine power"]
    assert len(dp_engine) == len(TARGETS) * len(LEVELS)  # in every condition's panel
    box = power_boxplot_figure(with_baselines, "Fig. 10")
    assert {"DP optimum", "A-ECMS", "rule-based", "ECMS (knows the cycle)"} <= set(_names(box))


def test_total_reward_bars_show_ci_dp_and_gap(with_baselines: StudyData) -> None:
    fig = total_reward_bars(with_baselines, "Fig. 8")
    bars = [t for t in fig.data if t.type == "bar"]
    tdc1 = {t.name: t for t in bars if t.xaxis == "x"}
    # seeds 0, 1, 2 of 5 SDC on tdc1: -100, -99, -98; mean -99, t(0.975, 2) * 1 / sqrt(3) = 2.484
    assert tdc1["5 SDC"].y[0] == pytest.approx(-99.0)
    assert tdc1["5 SDC"].error_y.array[0] == pytest.approx(2.484, abs=1e-3)
    assert tdc1["DP optimum"].y[0] == pytest.approx(-80.0)
    assert tdc1["A-ECMS"].y[0] == pytest.approx(-88.0)
    # one panel per target: each has its own y axis, and DP as a dashed line at its value
    hlines = [s.y0 for s in fig.layout.shapes]
    assert hlines.count(-80.0) == 1 and hlines.count(-200.0) == 1
    # second row: reward_gap_to_dp_pct = (-reward - 80) / 80 * 100 on tdc1
    gap = next(t for t in bars if t.xaxis == "x3" and t.name == "5 SDC")
    assert gap.y[0] == pytest.approx(np.mean([(v - 80.0) / 80.0 * 100 for v in (100.0, 99.0, 98.0)]))
    aecms_gap = next(t for t in bars if t.xaxis == "x3" and t.name == "A-ECMS")
    assert aecms_gap.y[0] == pytest.approx(10.0)
    assert "reward_gap_to_dp_pct" in fig.layout.yaxis3.title.text
    assert fig.layout.yaxis.title.text == "total reward (eq. 7)"


def test_learning_curves_scale_one_is_the_dp_optimum(with_baselines: StudyData) -> None:
    fig = normalized_learning_curves(with_baselines, "Fig. 13")
    dp = next(t for t in fig.data if t.name == "DP optimum" and t.xaxis == "x")
    np.testing.assert_allclose(dp.y, [1.0, 1.0])
    for trace in fig.data:
        if trace.name and trace.name.endswith("seeds)"):
            assert np.max(trace.y) <= 1 + 1e-9


def test_fuel_map_bsfc_contours_ool_and_engine_on_points(with_baselines: StudyData) -> None:
    # 2 g/s at 30 kW whenever the engine is on: 2 * 3600 / 30 = 240 g/kWh
    runs = tuple(
        dataclasses.replace(r, trajectory=r.trajectory.with_columns(engine_power_kw=pl.lit(30.0)))
        for r in with_baselines.runs
        if r.trajectory is not None
    )
    data = dataclasses.replace(with_baselines, runs=runs)
    pt = load_powertrain("paper")
    fig = fuel_map_figure(data, pt.engine_map, pt.ool, "fuel map")
    contour = next(t for t in fig.data if t.type == "contour")
    # the map's best BSFC is the calibration anchor (about 225 g/kWh, workbench.powertrain.maps)
    assert np.nanmin(np.asarray(contour.z)) == pytest.approx(ENGINE_ANCHORS["min_bsfc_g_per_kwh"], rel=0.03)
    assert "optimal operating line" in _names(fig)
    points = [t for t in fig.data if t.name == "5 SDC: engine-on seconds"]
    assert len(points) == len(TARGETS)
    assert len(points[0].x) == 3 * 25  # three seeds, the engine on every other of 50 s
    # columns: the three levels and DP; titles state the share on and the mean BSFC over those seconds
    titles = [a.text for a in fig.layout.annotations]
    assert len(titles) == len(TARGETS) * (len(LEVELS) + 1)
    assert titles[1].endswith("engine on 50 % of the time, mean BSFC 240 g/kWh"), titles[1]
    assert titles[3].startswith("tdc1: DP optimum")
