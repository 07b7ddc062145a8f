"""The dashboards read a study back from a real (temporary) MLflow store and draw every figure.

The stores here are written the way the agents, the baseline suite and the study runner write them
(their tags, ``cfg.*`` params, trajectory artifacts, and the runner's own summary writer); the slow test
at the end runs a real quick study instead.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import mlflow
import numpy as np
import plotly.io
import polars as pl
import pytest
from mlflow.entities import Metric, Param

from workbench.baselines import DpGrid
from workbench.config import EnvConfig, flatten
from workbench.figures.build import FIGURES, build_study
from workbench.figures.study_page import mlflow_run_url
from workbench.figures.tracked import LAYOUTS, NoStudyRunsError, load_results, load_study, studies_in_store
from workbench.studies import load_definition
from workbench.studies.definition import VEHICLE_SOURCE, VEHICLE_SOURCE_LEVELS
from workbench.studies.mlruns import log_results
from workbench.studies.results import Summary, condition_table, verdict, write_results
from workbench.tracking import setup_mlflow

TDC = {"TDC1": "cyc_a", "TDC2": "cyc_b"}
ENV = EnvConfig()


def _trajectory(n: int, shift: float) -> pl.DataFrame:
    t = np.arange(n, dtype=np.float64)
    return pl.DataFrame(
        {
            "t_s": t,
            "speed_m_per_s": 8 + 2 * np.sin(t / 7),
            "soc": 0.65 - 1e-4 * t + shift,
            "engine_power_kw": 12 + 5 * np.cos(t / 5) + 100 * shift,
            "battery_power_kw": 3 * np.sin(t / 5) - 100 * shift,
            "engine_torque_nm": 50 + 100 * shift + 0 * t,
            "reward": -0.25 - shift + 0 * t,
        }
    )


def _env_params(env: EnvConfig) -> list[Param]:
    """The ``cfg.env.*`` and ``cfg.data.dataset`` params every run's provenance logs."""
    flat = {f"cfg.env.{k}": str(v) for k, v in flatten(env).items()}
    return [Param(k, v) for k, v in {**flat, "cfg.data.dataset": "cmap"}.items()]


def _log_run(
    client: mlflow.MlflowClient,
    exp: str,
    tags: dict[str, str],
    cycle: str,
    shift: float,
    tmp: Path,
    env: EnvConfig | None = ENV,
    baseline: bool = False,
) -> str:
    run = client.create_run(exp, tags=tags)
    rid: str = run.info.run_id
    reward = -120.0 + 100 * shift
    if baseline:  # workbench.baselines.suite.log_run: plain metric names and the DP grid as params
        metrics = [Metric("total_reward", reward, 0, 0)]
        params = [Param(f"grid.{k}", str(v)) for k, v in dataclasses.asdict(DpGrid()).items()]
    else:
        metrics = [Metric("episode/total_reward", -300 + 10 * i + 100 * shift, 0, i) for i in range(10)]
        metrics += [Metric("train/loss", 5.0 - 0.3 * i, 0, 512 * (i + 1)) for i in range(8)]
        metrics.append(Metric(f"eval/{cycle}/total_reward", reward, 0, 0))
        metrics.append(Metric(f"eval/{cycle}/dp_total_reward", -115.0, 0, 0))
        params = []
    params += _env_params(env) if env is not None else []
    client.log_batch(rid, metrics=metrics, params=params)
    path = tmp / f"{rid}" / f"{cycle}.parquet"
    path.parent.mkdir(parents=True)
    _trajectory(40, shift).write_parquet(path)
    client.log_artifact(rid, str(path), "trajectories")
    client.set_terminated(rid, "FINISHED")
    return rid


def _decode(value: object) -> np.ndarray:
    """plotly.js typed-array JSON ({dtype, bdata, shape}) as a numpy array (short arrays stay lists)."""
    if isinstance(value, (list, tuple)):
        return np.asarray(value, dtype=np.float64)
    assert isinstance(value, dict), value
    flat = np.frombuffer(base64.b64decode(value["bdata"]), dtype=value["dtype"])
    if "shape" not in value:  # 1-D
        return flat
    return flat.reshape(tuple(int(n) for n in str(value["shape"]).split(",")))


METRICS = {  # per (level index k, seed): a clear order over k for the reward, none for the fuel
    "total_reward": lambda k, seed: -120.0 + 100 * (0.01 * k + 0.001 * seed),
    "soc_corrected_fuel_l_per_100km": lambda k, seed: 4.0 + 0.01 * seed,
    "final_soc": lambda k, seed: 0.64 + 0.001 * k,
    "jumpstart_reward": lambda k, seed: -200.0 + 5 * k + seed,
    "normalized_auc": lambda k, seed: 0.5 + 0.1 * seed,
    "final_reward": lambda k, seed: -119.0 + 3 * k + seed,
}


def write_summary(
    client: mlflow.MlflowClient, parent: str, study: str, seeds: Sequence[int], tmp: Path
) -> None:
    """The study's summary from its cells, by the study runner's own writer (condition table, verdicts,
    ``studies/results`` files, the parent run's ``results/`` artifacts)."""
    defn = load_definition(study)
    layout = LAYOUTS[study]
    rows = []
    for k, level in enumerate(layout.labels):
        for target in TDC:
            for seed in seeds:
                metrics = {m: f(k, seed) for m, f in METRICS.items()}
                row = {
                    "trial": len(rows),
                    "status": "done",
                    layout.factor: level,
                    "target": target,
                    "seed": seed,
                    **metrics,
                }
                if VEHICLE_SOURCE in defn.claim_factors():  # cross_vehicle's claims: a level each
                    row[VEHICLE_SOURCE] = VEHICLE_SOURCE_LEVELS[k % len(VEHICLE_SOURCE_LEVELS)]
                rows.append(row)
    trials = pl.DataFrame(rows)
    done = trials.filter(pl.col("status") == "done")
    verdicts = tuple(verdict(c, done, t) for c in defn.claims for t in TDC)
    summary = Summary(
        study=study,
        name=f"{study}-quick",
        trials=trials,
        table=condition_table(trials, [layout.factor, "target"]),
        verdicts=verdicts,
        failed=(),
    )
    files = write_results(summary, tmp / "results" / summary.name)
    log_results(client, parent, files, summary.claims_json())


def make_store(
    tmp_path: Path,
    study: str = "source_count",
    seeds: Sequence[int] = (0, 1),
    summary: bool = True,
    targets: Mapping[str, str] = TDC,
) -> mlflow.MlflowClient:
    """A finished quick-profile study: its students (one per level, target and seed), a DP run on cyc_a
    for the study's env and one on cyc_b for another env, a killed duplicate, the parent and its summary."""
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp = setup_mlflow(uri, "fixture")
    client = mlflow.MlflowClient(uri)
    parent = client.create_run(
        exp, tags={"workbench.role": "study", "workbench.study": study, "workbench.profile": "quick"}
    )
    layout = LAYOUTS[study]
    for k, level in enumerate(layout.labels):
        for target, cycle in targets.items():
            for seed in seeds:
                tags = {
                    "workbench.role": "student" if level != "scratch" else "scratch",
                    "workbench.study": study,
                    "workbench.profile": "quick",
                    "workbench.seed": str(seed),
                    "workbench.cycle": cycle,
                    "workbench.cell": f"{layout.factor}={level},target={target},seed={seed}",
                    f"factor.{layout.factor}": level,
                    "factor.target": target,
                }
                _log_run(client, exp, tags, cycle, 0.01 * k + 0.001 * seed, tmp_path)
    # a killed duplicate of one cell must not count
    first = next(iter(layout.labels))
    dup = client.create_run(
        exp,
        tags={
            "workbench.role": "student",
            "workbench.study": study,
            "workbench.profile": "quick",
            "workbench.cell": f"{layout.factor}={first},target=TDC1,seed=0",
        },
    )
    client.set_terminated(dup.info.run_id, "KILLED")
    for cycle, env in (("cyc_a", ENV), ("cyc_b", dataclasses.replace(ENV, soc_penalty_weight=1.0))):
        dp_tags = {
            "workbench.role": "baseline",
            "workbench.baseline": "dp",
            "workbench.cycle": cycle,
            "workbench.objective": "reward",
        }
        _log_run(client, exp, dp_tags, cycle, -0.03, tmp_path, env=env, baseline=True)
    if summary:
        write_summary(client, parent.info.run_id, study, seeds, tmp_path)
    client.set_terminated(parent.info.run_id, "FINISHED")
    return client


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> mlflow.MlflowClient:
    return make_store(tmp_path_factory.mktemp("store"))


def test_load_study_reads_levels_targets_curves_and_baselines(store: mlflow.MlflowClient) -> None:
    assert studies_in_store(store) == [("source_count", "quick")]
    data = load_study(store, "source_count", "quick")
    assert data.levels == ("5 SDC", "10 SDC", "20 SDC")
    assert data.targets == ("cyc_a", "cyc_b")
    assert data.label("cyc_a") == "TDC1 (cyc_a)"
    assert len(data.runs) == 12 and data.seeds() == [0, 1]
    run = data.select("20 SDC", "cyc_b")[0]
    assert run.trajectory is not None and run.trajectory.height == 40
    assert run.episode_rewards.size == 10 and run.losses["loss"].size == 8
    assert run.metrics["total_reward"] == pytest.approx(-120.0 + 2.0 + 100 * 0.001 * run.seed)
    assert ("dp", "cyc_a") in data.baselines and ("dp", "cyc_b") not in data.baselines
    # cyc_b's DP run was made with another env config (soc_penalty_weight 1): another optimum, not read
    assert data.env == ENV and data.dataset == "cmap"
    dp = data.baselines[("dp", "cyc_a")]
    assert dp.metrics["total_reward"] == pytest.approx(-123.0) and dp.run_id is not None
    assert dp.trajectory.height == 40
    assert data.dp_total_reward("cyc_b") == pytest.approx(-115.0)  # the runs' evaluation reference
    assert all(r.experiment_id for r in data.runs) and data.parent_run_id is not None


def test_study_env_disagreeing_runs_is_an_error(tmp_path: Path) -> None:
    client = make_store(tmp_path, seeds=(0,), summary=False)
    exp = client.get_experiment_by_name("fixture")
    assert exp is not None
    other = dataclasses.replace(ENV, initial_soc=0.6)
    tags = {
        "workbench.role": "student",
        "workbench.study": "source_count",
        "workbench.profile": "quick",
        "workbench.seed": "7",
        "workbench.cycle": "cyc_a",
        "workbench.cell": "n_source=5,target=TDC1,seed=7",
    }
    _log_run(client, exp.experiment_id, tags, "cyc_a", 0.0, tmp_path, env=other)
    with pytest.raises(
        ValueError, match=r"env configs: run \w+ has cfg\.env\.initial_soc=0\.6(5)?, run \w+ has 0\.6(5)?;"
    ):
        load_study(client, "source_count", "quick")


def test_missing_study_is_a_clear_error(store: mlflow.MlflowClient) -> None:
    with pytest.raises(NoStudyRunsError, match="no finished runs of study 'target_inclusion'"):
        load_study(store, "target_inclusion", "quick")
    with pytest.raises(KeyError, match="no figures are defined for study 'tune_ppo'"):
        load_study(store, "tune_ppo", "quick")


def test_build_study_writes_pages_and_logs_to_parent(store: mlflow.MlflowClient, tmp_path: Path) -> None:
    pages = build_study(store, "source_count", "quick", tmp_path / "dash", png=False)
    assert [p.name for p in pages] == [s.name for s in FIGURES["source_count"]]
    folder = tmp_path / "dash" / "source_count-quick"
    index = (folder / "index.html").read_text()
    for page in pages:
        assert page.html_path.exists() and page.html_path.name in index
        assert "seeds [0, 1]" in page.caption
    parent = next(r for r in store.search_runs(["1"]) if r.data.tags.get("workbench.role") == "study")
    logged = {a.path for a in store.list_artifacts(parent.info.run_id, "figures")}
    assert "figures/fig05_soc.json" in logged
    fig = plotly.io.from_json(
        Path(
            store.download_artifacts(
                parent.info.run_id, "figures/fig08b_total_reward_heatmap.json", str(tmp_path)
            )
        ).read_text()
    )
    z = _decode(fig.data[0].z)
    np.testing.assert_allclose(z[0], [-119.95, -118.95, -117.95])
    bars = plotly.io.from_json(
        Path(
            store.download_artifacts(parent.info.run_id, "figures/fig08_total_reward.json", str(tmp_path))
        ).read_text()
    )
    tdc1 = {t.name: t for t in bars.data if t.type == "bar" and t.xaxis == "x"}
    assert _decode(tdc1["5 SDC"].y)[0] == pytest.approx(-119.95)
    assert _decode(tdc1["DP optimum"].y)[0] == pytest.approx(-123.0)  # the tracked DP run of cyc_a
    # cyc_a, cyc_b are no cycles of the data layer: nothing else can be computed, and the page says so
    assert {t.name for t in bars.data if t.type == "bar" and t.xaxis == "x2"} == {"5 SDC", "10 SDC", "20 SDC"}
    assert "no baselines computed on cyc_a: unknown cycle id 'cyc_a'" in html.unescape(index)
    soc = plotly.io.from_json(
        Path(
            store.download_artifacts(parent.info.run_id, "figures/fig05_soc.json", str(tmp_path))
        ).read_text()
    )
    assert [t.name for t in soc.data].count("DP optimum") == 1  # on TDC1 only
    assert (folder / "ems_fuel_map.html").exists()


def test_study_page_opens_with_results_verdicts_and_run_links(
    store: mlflow.MlflowClient, tmp_path: Path
) -> None:
    build_study(store, "source_count", "quick", tmp_path / "dash", png=False, mlflow_ui_url="http://ui:9/")
    page = (tmp_path / "dash" / "source_count-quick" / "index.html").read_text()
    body = page.split("<body>", 1)[1]
    assert (
        body.index("Results: mean [95 % CI]") < body.index("Claims of the paper") < body.index("<h2>Figures")
    )
    # 5 SDC on TDC1: seeds 0, 1 give -120 and -119.9; mean -119.95, t(0.975, 1) * 0.0707 = 0.635
    assert '<td>5</td><td>TDC1</td><td>2</td><td class="num">-119.95 [-120.59, -119.31]</td>' in body
    # the reward claim holds on both targets (20 > 10 > 5 by 1 with a seed spread of 0.07), the fuel
    # claim on neither (equal fuel): both verdicts are shown per target with their p-values
    assert body.count('<td class="yes">yes</td>') == 2 and body.count('<td class="no">no</td>') == 2
    assert "n_source=20 &gt; n_source=10: p = " in body
    data = load_study(store, "source_count", "quick")
    run = data.runs[0]
    assert f'href="{mlflow_run_url("http://ui:9/", run.experiment_id, run.run_id)}"' in body
    assert f"http://ui:9/#/experiments/{run.experiment_id}/runs/{run.run_id}" in body


def test_results_read_from_the_runner_file_without_a_parent_artifact(tmp_path: Path) -> None:
    client = make_store(tmp_path, seeds=(0, 1), summary=False)
    parent = next(r for r in client.search_runs(["1"]) if r.data.tags.get("workbench.role") == "study")
    assert load_results(client, parent.info.run_id, "source_count", "quick", tmp_path / "none") is None
    write_summary(client, parent.info.run_id, "source_count", (0, 1), tmp_path / "files")
    from_parent = load_results(client, parent.info.run_id, "source_count", "quick", tmp_path / "none")
    from_file = load_results(client, None, "source_count", "quick", tmp_path / "files" / "results")
    assert from_parent is not None and from_file is not None
    assert from_file.source.endswith("source_count-quick/claims.json")
    assert len(from_file.claims) == len(from_parent.claims) == 4  # two claims on two targets
    assert len(from_file.conditions) == len(from_parent.conditions)
    bad = tmp_path / "bad" / "source_count-quick" / "claims.json"
    bad.parent.mkdir(parents=True)
    bad.write_text(json.dumps({"claims": [{"target": "TDC1"}]}))
    with pytest.raises(ValueError, match=r"claims.json: claims\[0\] lacks statement"):
        load_results(client, None, "source_count", "quick", tmp_path / "bad")


@pytest.mark.slow
@pytest.mark.realdata
def test_a_real_quick_study_draws_dp_and_the_baselines_without_a_baseline_command(tmp_path: Path) -> None:
    """A real (tiny) quick study, then its figures: DP, A-ECMS, the rule and ECMS are on the trajectory
    figures with nothing else run (read if the runner tracked them, else computed with the study's env
    config), and its page opens with the runner's summary."""
    from _prereq import require_chromium
    from test_studies_e2e import _tiny

    from workbench.figures.browser import load_page
    from workbench.studies import run

    spec = _tiny("source_count", tmp_path, n_source=(5,))
    assert run(spec, workers=1, progress=False).complete
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    build_study(client, "source_count", "quick", tmp_path / "dash", png=False)
    data = load_study(client, "source_count", "quick")
    assert data.env == spec.config().env  # as logged on the study's runs
    parent = data.parent_run_id
    assert parent is not None
    (student,) = data.runs
    assert student.trajectory is not None
    for name in ("fig05_soc", "fig07_engine_torque"):
        path = client.download_artifacts(parent, f"figures/{name}.json", str(tmp_path))
        traces = {t.name: t for t in plotly.io.from_json(Path(path).read_text()).data}
        for label in ("DP optimum", "A-ECMS", "rule-based", "ECMS (knows the cycle)"):
            assert label in traces, (name, label)
            assert len(_decode(traces[label].x)) == student.trajectory.height  # the study's target cycle
    path = client.download_artifacts(parent, "figures/fig08_total_reward.json", str(tmp_path))
    bars = {t.name: t for t in plotly.io.from_json(Path(path).read_text()).data if t.type == "bar"}
    # the DP drawn is the optimum the study's own evaluation measured its gap against
    dp_reward = _decode(bars["DP optimum"].y)[0]
    assert dp_reward == pytest.approx(student.metrics["dp_total_reward"], rel=1e-9)
    index = tmp_path / "dash" / "source_count-quick" / "index.html"
    page = index.read_text()
    assert "Results: mean [95 % CI]" in page and "Claims of the paper" in page
    assert "20 SDC &gt; 10 SDC &gt; 5 SDC (total reward on the TDC)" in page
    assert f"/#/experiments/{student.experiment_id}/runs/{student.run_id}" in page
    require_chromium()  # the page in a real browser: skips here without Chromium, fails under CI=true
    check = load_page(index.as_uri(), tmp_path / "page.png")
    assert check.console_messages == ()


@pytest.mark.realdata
def test_baseline_runs_the_suite_logged_are_read_and_the_rest_computed(tmp_path: Path) -> None:
    """What ``make baselines`` logs (workbench.baselines.run_suite) is read for a study of the same env
    config; the baselines it did not run are computed with that config."""
    from workbench.baselines import dp_reference, run_suite
    from workbench.config import TrackingConfig, WorkbenchConfig
    from workbench.data import load_pool
    from workbench.figures.overlays import complete_baselines

    tdc2 = load_pool().targets[1]
    cfg = WorkbenchConfig(tracking=TrackingConfig(f"sqlite:///{tmp_path / 'mlflow.db'}", "fixture"), env=ENV)
    run_suite([tdc2], cfg, baselines=("dp", "rule"))
    client = make_store(tmp_path, seeds=(0,), summary=False, targets={"TDC2": tdc2})
    data = load_study(client, "source_count", "quick")
    assert {k for k in data.baselines if k[1] == tdc2} == {("dp", tdc2), ("rule", tdc2)}
    assert all(data.baselines[(n, tdc2)].run_id for n in ("dp", "rule"))
    full = complete_baselines(data)
    assert {n for n, t in full.baselines if t == tdc2} == {"dp", "rule", "aecms", "ecms"}
    assert full.baselines[("aecms", tdc2)].run_id is None  # computed for the figures
    assert full.baselines[("dp", tdc2)].run_id == data.baselines[("dp", tdc2)].run_id  # not recomputed
    dp = dp_reference(tdc2, ENV)["total_reward"]
    assert full.dp_total_reward(tdc2) == pytest.approx(dp, rel=1e-9)
    aecms = full.baselines[("aecms", tdc2)]
    assert aecms.metrics["reward_gap_to_dp_pct"] == pytest.approx(
        (aecms.metrics["total_reward"] - dp) / dp * 100, rel=1e-9
    )
    assert aecms.trajectory.height == full.baselines[("dp", tdc2)].trajectory.height
