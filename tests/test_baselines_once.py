"""The baselines of a cycle and env config are computed once for a whole board, and once under a race.

A board here is several strategies' studies (fake trials, the real :func:`target_baselines`) on one
Optuna journal and one SQLite MLflow store; the baseline cache is a temp folder
(``WORKBENCH_BASELINE_CACHE``). The race runs two spawned processes that reach the cache together
(a barrier) and checks that one of them computed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import threading
from multiprocessing.synchronize import Barrier
from pathlib import Path
from typing import Any

import mlflow
import polars as pl
import pytest
from test_studies_runner import _spec

from workbench.baselines.suite import BaselineRun, cache_dir, cached_runs
from workbench.studies import runner
from workbench.studies.baselines import _log_once, ensure_baselines, stored
from workbench.tags import BASELINE_KEY, ROLE
from workbench.tracking import setup_mlflow

REAL_BASELINES = "workbench.studies.baselines:target_baselines"


def _strategy(name: str, target: str) -> dict[str, object]:
    return {
        "name": name,
        "kind": "transfer",
        "design": {"n_source": [20], "include_targets": [True], "init": ["expert"], "target": [target]},
        "claims": [],
        "profiles": {
            "quick": {"seeds": 1, "expert_steps": 10, "student_episodes": 1},
            "paper": {"seeds": 1, "expert_steps": 10, "student_episodes": 1},
        },
    }


def _entries() -> list[Path]:
    return [p for p in cache_dir().iterdir() if p.is_dir() and not p.name.endswith(".tmp")]


@pytest.mark.slow
@pytest.mark.realdata
def test_a_board_of_several_strategies_computes_and_logs_each_cycles_baselines_once(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WORKBENCH_BASELINE_CACHE", str(tmp_path / "baseline-cache"))
    held_out = "hwfet"  # evaluated zero-shot on a board: its baselines come through ``extra``
    strategies = [
        ("a", "ppo.learning_rate=0.001"),
        ("b", "ppo.learning_rate=0.002"),
        ("c", "ppo.n_steps=64"),
    ]
    records = []
    for name, override in strategies:
        spec = _spec(tmp_path, _strategy(f"board_{name}", "TDC2"), baseline_fn=REAL_BASELINES)
        spec = dataclasses.replace(spec, overrides=(*spec.overrides, override))
        report = runner.run(spec, workers=1, progress=False)
        assert report.complete and not report.errors, report.errors
        ensure_baselines(spec, runner.load_study(spec), report.parent_run_id, extra=[held_out])
        record = stored(runner.load_study(spec))
        assert record is not None and set(record["targets"]) == {"TDC2", held_out}
        records.append(record)

    assert len(_entries()) == 2  # one cache entry per cycle: TDC2 and HWFET, for three strategies
    client = mlflow.MlflowClient(spec.config().tracking.mlflow_uri)
    (exp,) = [e for e in client.search_experiments() if e.name == spec.config().tracking.experiment]
    baseline_runs = client.search_runs([exp.experiment_id], f"tags.`{ROLE}` = 'baseline'", max_results=500)
    assert len(baseline_runs) == 8  # DP, ECMS, A-ECMS and the rule on each of the two cycles
    assert len({r.data.tags[BASELINE_KEY] for r in baseline_runs}) == 8
    assert all(r.info.status == "FINISHED" for r in baseline_runs)

    def run_ids(record: dict[str, Any]) -> dict[tuple[str, str], str]:
        return {(t, b): r["run_id"] for t, e in record["targets"].items() for b, r in e["runs"].items()}

    assert run_ids(records[0]) == run_ids(records[1]) == run_ids(records[2])  # every study the same runs
    assert records[0]["targets"]["TDC2"]["runs"]["dp"]["metrics"]["reward_gap_to_dp_pct"] == pytest.approx(
        0.0, abs=1e-9
    )


# --- the race -----------------------------------------------------------------------------------------


def _fake_runs(cycle_id: str) -> list[BaselineRun]:
    trajectory = pl.DataFrame({"t_s": [0, 1, 2], "soc": [0.6, 0.59, 0.6]})
    return [
        BaselineRun(name, cycle_id, "reward", trajectory, {"total_reward": -10.0 - i}, {"wall_s": 0.1})
        for i, name in enumerate(("dp", "rule"))
    ]


def _racer(cache: str, uri: str, log_file: str, start: Barrier, inside: Barrier, out: str, lock: Any) -> None:
    """One of two processes asking for one key at once (the barrier ``start``); ``compute`` appends a line
    to ``log_file`` and waits for the other process at ``inside``: only a second computation passes it."""
    import json
    import os
    import threading as th

    os.environ["WORKBENCH_BASELINE_CACHE"] = cache
    from workbench.config import load_config

    cfg = load_config(None, [f"tracking.mlflow_uri={uri}", "tracking.experiment=race"])
    exp_id = setup_mlflow(uri, "race")
    client = mlflow.MlflowClient(uri)

    def compute() -> list[BaselineRun]:
        with lock, Path(log_file).open("a") as fh:
            fh.write(f"{os.getpid()}\n")
        with contextlib.suppress(th.BrokenBarrierError):
            inside.wait(timeout=5.0)  # passes only if the other process computes at the same time
        return _fake_runs("race-cycle")

    start.wait(timeout=60.0)
    runs = cached_runs("race-key", compute)
    ids = [_log_once(client, exp_id, run, cfg, {}) for run in runs]
    Path(out).write_text(
        json.dumps(
            {
                "ids": ids,
                "rewards": [r.metrics["total_reward"] for r in runs],
                "keys": [r.cache_key for r in runs],
            }
        )
    )


def test_two_processes_racing_for_one_key_compute_and_log_it_once(tmp_path: Path) -> None:
    import json

    ctx = multiprocessing.get_context("spawn")
    start, inside, lock = ctx.Barrier(2), ctx.Barrier(2), ctx.Lock()
    cache, log_file = str(tmp_path / "cache"), str(tmp_path / "computed.log")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    setup_mlflow(uri, "race")  # the experiment exists before the racers look it up
    outs = [str(tmp_path / f"out{i}.json") for i in range(2)]
    procs = [
        ctx.Process(target=_racer, args=(cache, uri, log_file, start, inside, out, lock)) for out in outs
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=120)
    assert [p.exitcode for p in procs] == [0, 0]
    assert len(Path(log_file).read_text().split()) == 1  # one process computed, the other read its entry
    results = [json.loads(Path(o).read_text()) for o in outs]
    assert results[0] == results[1]
    assert results[0]["keys"] == ["race-key-dp", "race-key-rule"]
    assert results[0]["rewards"] == [-10.0, -11.0]
    entries = sorted(p.name for p in Path(cache).iterdir())
    assert [e for e in entries if not e.endswith(".lock")] == ["race-key"]  # no temp folder left
    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([client.get_experiment_by_name("race").experiment_id], max_results=50)
    assert sorted(r.info.run_id for r in runs) == sorted(results[0]["ids"])  # two runs, not four


def test_a_hit_reads_the_entry_and_an_incomplete_one_is_computed_again(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("WORKBENCH_BASELINE_CACHE", str(tmp_path))
    calls: list[int] = []

    def compute() -> list[BaselineRun]:
        calls.append(threading.get_ident())
        return _fake_runs("c1")

    first = cached_runs("k1", compute)
    second = cached_runs("k1", compute)
    assert len(calls) == 1
    assert [r.trajectory.equals(s.trajectory) for r, s in zip(first, second, strict=True)] == [True, True]
    assert [(r.baseline, r.metrics, r.details, r.cache_key) for r in second] == [
        ("dp", {"total_reward": -10.0}, {"wall_s": 0.1}, "k1-dp"),
        ("rule", {"total_reward": -11.0}, {"wall_s": 0.1}, "k1-rule"),
    ]
    (tmp_path / "k1" / "runs.json").unlink()  # an entry without its index: computed and written again
    assert [r.baseline for r in cached_runs("k1", compute)] == ["dp", "rule"] and len(calls) == 2
