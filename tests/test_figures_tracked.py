"""The dashboards read a study back from a real (temporary) MLflow store and draw every figure."""

from __future__ import annotations

import base64
from pathlib import Path

import mlflow
import numpy as np
import plotly.io
import polars as pl
import pytest
from mlflow.entities import Metric

from workbench.figures.build import FIGURES, build_study
from workbench.figures.tracked import NoStudyRunsError, load_study, studies_in_store
from workbench.tracking import setup_mlflow

TDC = {"TDC1": "cyc_a", "TDC2": "cyc_b"}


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


def _log_run(
    client: mlflow.MlflowClient, exp: str, tags: dict[str, str], cycle: str, shift: float, tmp: Path
) -> str:
    run = client.create_run(exp, tags=tags)
    rid: str = run.info.run_id
    metrics = [Metric("episode/total_reward", -300 + 10 * i + 100 * shift, 0, i) for i in range(10)]
    metrics += [Metric("train/loss", 5.0 - 0.3 * i, 0, 512 * (i + 1)) for i in range(8)]
    metrics.append(Metric(f"eval/{cycle}/total_reward", -120.0 + 100 * shift, 0, 0))
    client.log_batch(rid, metrics=metrics)
    path = tmp / f"{rid}" / f"{cycle}.parquet"
    path.parent.mkdir(parents=True)
    _trajectory(40, shift).write_parquet(path)
    client.log_artifact(rid, str(path), "trajectories")
    client.set_terminated(rid, "FINISHED")
    return rid


def _decode(value: object) -> np.ndarray:
    """plotly.js typed-array JSON ({dtype, bdata, shape}) as a numpy array."""
    assert isinstance(value, dict), value
    shape = tuple(int(n) for n in str(value["shape"]).split(","))
    return np.frombuffer(base64.b64decode(value["bdata"]), dtype=value["dtype"]).reshape(shape)


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> mlflow.MlflowClient:
    tmp_path = tmp_path_factory.mktemp("store")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp = setup_mlflow(uri, "fixture")
    client = mlflow.MlflowClient(uri)
    parent = client.create_run(
        exp, tags={"workbench.role": "study", "workbench.study": "source_count", "workbench.profile": "quick"}
    )
    for k, n_source in enumerate(("5", "10", "20")):
        for target, cycle in TDC.items():
            for seed in (0, 1):
                tags = {
                    "workbench.role": "student",
                    "workbench.study": "source_count",
                    "workbench.profile": "quick",
                    "workbench.seed": str(seed),
                    "workbench.cycle": cycle,
                    "workbench.cell": f"n_source={n_source},target={target},seed={seed}",
                    "factor.n_source": n_source,
                    "factor.target": target,
                }
                _log_run(client, exp, tags, cycle, 0.01 * k + 0.001 * seed, tmp_path)
    # a killed duplicate of one cell must not count
    dup = client.create_run(
        exp,
        tags={
            "workbench.role": "student",
            "workbench.study": "source_count",
            "workbench.profile": "quick",
            "workbench.cell": "n_source=5,target=TDC1,seed=0",
        },
    )
    client.set_terminated(dup.info.run_id, "KILLED")
    dp_tags = {
        "workbench.role": "baseline",
        "workbench.baseline": "dp",
        "workbench.cycle": "cyc_a",
        "workbench.objective": "reward",
    }
    _log_run(client, exp, dp_tags, "cyc_a", -0.03, tmp_path)
    client.set_terminated(parent.info.run_id, "FINISHED")
    return client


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
            store.download_artifacts(parent.info.run_id, "figures/fig08_total_reward.json", str(tmp_path))
        ).read_text()
    )
    z = _decode(fig.data[0].z)
    np.testing.assert_allclose(z[0], [-119.95, -118.95, -117.95])
