"""The study runner's machinery on real Optuna journal storages and real SQLite MLflow stores.

The trial function here is a parameter of the runner (``RunSpec.trial_fn``): a fast, deterministic
stand-in for training that still uses the expert cache and real MLflow runs, so that the grid, resume,
dedup, worker, failure and summary logic is tested in seconds. The end-to-end tests with the real PPO
agents are in ``test_studies_e2e.py``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import mlflow
import optuna
import polars as pl
import pytest
from mlflow.entities import Run
from optuna.trial import TrialState

from workbench.baselines.suite import BaselineRun
from workbench.config import ConfigError, WorkbenchConfig
from workbench.cycles import Cycle
from workbench.studies import (
    STUDY_NAMES,
    RunSpec,
    TrialContext,
    TrialOutcome,
    cells,
    load_definition,
    parse_definition,
    run,
    runner,
    tuning,
)
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies.baselines import ensure_for_summary
from workbench.studies.context import REFERENCE
from workbench.studies.results import Summary, summarize_study
from workbench.tags import claimant_attr

FAKE = f"{__name__}:fake_trial"
TUNE_FAKE = f"{__name__}:fake_tune_trial"
BASELINE_FAKE = f"{__name__}:fake_baselines"
FAKE_BASELINE_GAPS = {"dp": 0.4, "ecms": 0.7, "aecms": 1.02, "rule": 4.8}  # gap_to_dp_pct, %
BARRIER_TIMEOUT_S = 300.0  # bounds a hang only: a second worker starts in seconds, in a minute under load


def both_workers_in_a_cell() -> None:
    """With ``WB_FAKE_BARRIER`` (a folder): a trial names its process there and waits until two processes
    have, so no worker finishes a cell before another worker has claimed one (the two-worker tests
    cannot pass with one worker running every cell)."""
    folder = os.environ.get("WB_FAKE_BARRIER")
    if not folder:
        return
    (Path(folder) / str(os.getpid())).touch()
    deadline = time.monotonic() + BARRIER_TIMEOUT_S
    while len(list(Path(folder).iterdir())) < 2:
        if time.monotonic() > deadline:
            raise RuntimeError(f"no second worker entered a cell within {BARRIER_TIMEOUT_S} s")
        time.sleep(0.05)


def fake_trial(ctx: TrialContext) -> TrialOutcome:
    """Deterministic "reward" per cell; shares one fake expert per (n_source, seed) through the cache."""
    assert ctx.cell is not None
    lv = ctx.cell.params
    if os.environ.get("WB_FAKE_FAIL") == ctx.cell.key:
        raise RuntimeError("diverged: NaN in the value loss (fake)")
    if os.environ.get("WB_FAKE_HANG") == ctx.cell.key:
        Path(os.environ["WB_FAKE_HANG_FLAG"]).write_text("started")
        time.sleep(600)
    both_workers_in_a_cell()
    client = mlflow.MlflowClient(mlflow.get_tracking_uri())

    def train_expert(claim_tid: int) -> str:
        number = ctx.experts._storage.get_trial(claim_tid).number
        tags = {**ctx.tags, "workbench.role": "expert", "workbench.claim": f"{ex.REGISTRY_STUDY}#{number}"}
        tags["mlflow.parentRunId"] = ctx.run_id
        exp_id = client.get_run(ctx.run_id).info.experiment_id
        run = client.create_run(exp_id, run_name="fake-expert", tags=tags)
        client.set_terminated(run.info.run_id)
        return str(run.info.run_id)

    key = f"fake-{lv['n_source']}-{lv['include_targets']}-{ctx.cell.seed}"
    if lv["init"] != "scratch":
        run_id, _ = ex.get_or_train(ctx.experts, key, train_expert)
        ctx.info["expert_run_id"] = run_id
    reward = -100.0 + float(lv["n_source"]) + 0.5 * ctx.cell.seed + (5.0 if lv["init"] == "expert" else 0.0)
    metrics = {
        "total_reward": reward,
        "fuel_l_per_100km": 5.0 - reward / 100.0,
        "soc_corrected_fuel_l_per_100km": 5.1 - reward / 100.0,
        "final_soc": 0.6,
        "gap_to_dp_pct": 2.0 - 0.05 * float(lv["n_source"]) + 0.1 * ctx.cell.seed,  # 20 SDC: 1.0, 1.1
        "expert_gap_to_dp_pct": math.nan,
        "jumpstart_reward": reward - 10.0,
    }
    return TrialOutcome(reward, metrics)


def fake_baselines(cycle: Cycle, cfg: WorkbenchConfig) -> list[BaselineRun]:
    """The four study baselines with fixed metrics (:data:`FAKE_BASELINE_GAPS`) and a 3 s trajectory."""
    trajectory = pl.DataFrame({"t_s": [0, 1, 2], "soc": [cfg.env.initial_soc] * 3})
    return [
        BaselineRun(
            name,
            cycle.cycle_id,
            "reward",
            trajectory,
            {
                "gap_to_dp_pct": gap,
                "reward_gap_to_dp_pct": 2.0 * gap,
                "total_reward": -100.0 - gap,
                "final_soc": cfg.env.initial_soc,
                "soc_corrected_fuel_l_per_100km": 3.0 + gap / 100.0,
            },
            {},
        )
        for name, gap in FAKE_BASELINE_GAPS.items()
    ]


def fake_tune_trial(ctx: TrialContext) -> TrialOutcome:
    """A smooth objective of the sampled learning rate, reported over three "seeds" for the pruner."""
    from workbench.studies.tuning import suggest

    params = suggest(ctx.trial, ctx.spec.definition.tune.space)
    score = -abs(math.log10(params["learning_rate"]) + 3.0)
    poor = os.environ.get("WB_FAKE_POOR_TRIAL")  # a file: the first trial started after three completed
    if poor and len(ctx.trial.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))) >= 3:
        with contextlib.suppress(FileExistsError), Path(poor).open("x") as fh:  # reports far below the median
            fh.write(str(ctx.trial.number))
            score = -1e6
    for step in range(3):
        ctx.report(score, step)
    return TrialOutcome(score, {"validation_total_reward": score})


GRID = {
    "name": "fake_grid",
    "kind": "transfer",
    "design": {
        "n_source": [5, 20],
        "include_targets": [True],
        "init": ["expert"],
        "target": ["TDC1", "TDC2"],
    },
    "claims": [
        {"statement": "20 SDC > 5 SDC", "metric": "total_reward", "factor": "n_source", "levels": ["20", "5"]}
    ],
    "profiles": {
        "quick": {"seeds": 2, "expert_steps": 10, "student_episodes": 1},
        "paper": {"seeds": 3, "expert_steps": 10, "student_episodes": 1},
    },
}


def _spec(tmp_path: Path, data: dict[str, object] | None = None, **kw: object) -> RunSpec:
    defn = parse_definition(dict(data or GRID), "test")
    fields = {
        "definition": defn,
        "profile": "quick",
        "storage_url": str(tmp_path / "journal.log"),
        "overrides": (f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}", "tracking.experiment=t"),
        "trial_fn": FAKE,
        "baseline_fn": BASELINE_FAKE,
        "results_dir": str(tmp_path / "results"),
    }
    fields.update(kw)
    return RunSpec(**fields)  # type: ignore[arg-type]


def _client(spec: RunSpec) -> tuple[mlflow.MlflowClient, str]:
    cfg = spec.config()
    client = mlflow.MlflowClient(cfg.tracking.mlflow_uri)
    exp = client.get_experiment_by_name(cfg.tracking.experiment)
    assert exp is not None
    return client, exp.experiment_id


def _cell_counts(spec: RunSpec) -> Counter[str]:
    study = runner.load_study(spec)
    return Counter(t.user_attrs[st.SLOT] for t in study.get_trials(states=(TrialState.COMPLETE,)))


def _assert_grid_exactly_once(spec: RunSpec) -> None:
    keys = [c.key for c in cells(spec.definition, spec.budget)]
    counts = _cell_counts(spec)
    assert sorted(counts) == sorted(keys)
    assert set(counts.values()) == {1}
    client, exp_id = _client(spec)
    runs = client.search_runs([exp_id], max_results=5000)
    assert not [r for r in runs if r.info.status == "RUNNING"], "a run was left RUNNING"
    finished_trials = Counter(
        r.data.tags["workbench.cell"]
        for r in runs
        if r.data.tags.get("workbench.role") == "trial" and r.info.status == "FINISHED"
    )
    assert finished_trials == Counter(keys)


def test_committed_definitions_load_with_both_profiles() -> None:
    for name in STUDY_NAMES:
        defn = load_definition(name)
        for profile in ("quick", "paper"):
            prof = defn.profile(profile)
            assert prof.seeds >= 1
        if defn.kind == "transfer":
            assert defn.profile("paper").student_episodes == 100  # the paper's 100 episodes
            assert defn.profile("paper").seeds == 10 and defn.profile("quick").seeds == 1
            if name in ("clone_transfer", "cross_vehicle_clone"):  # the DP clone: SB3's trainer only
                assert "agent.algo=dp-clone" in defn.profile("paper").overrides
            else:
                assert defn.profile("paper").overrides == ("ppo.trainer=vectorised",)
            assert defn.claims
    assert load_definition("source_count").factors() == ("n_source", "target")
    assert len(cells(load_definition("source_count"), load_definition("source_count").profile("paper"))) == 60


def test_unknown_keys_and_bad_claims_are_errors() -> None:
    with pytest.raises(ConfigError, match=r"unknown key 'n_seeds'.*valid keys are"):
        parse_definition({**GRID, "profiles": {"quick": {"n_seeds": 2}}}, "t")
    with pytest.raises(ConfigError, match=r"claims\[0\]\.levels"):
        bad = {
            **GRID,
            "claims": [{"statement": "x", "metric": "m", "factor": "n_source", "levels": ["7", "5"]}],
        }
        parse_definition(bad, "t")
    with pytest.raises(ConfigError, match="exactly one of expert_steps or expert_episodes"):
        parse_definition({**GRID, "profiles": {"quick": {"seeds": 1}}}, "t")


def test_a_tune_space_with_an_unknown_action_map_or_a_bad_charge_range_is_an_error() -> None:
    with pytest.raises(
        ConfigError, match=r"t: tune.space.action_map \['onoff'\] must name some of: linear, on-off, power$"
    ):
        parse_definition({**TUNE, "tune": {"space": {"action_map": ["onoff"]}}}, "t")
    with pytest.raises(ConfigError, match=r"tune.space.charge_value_g_per_soc \[-1.0, 10.0\]"):
        parse_definition({**TUNE, "tune": {"space": {"charge_value_g_per_soc": [-1.0, 10.0]}}}, "t")
    space = parse_definition({**TUNE, "tune": {"space": {"action_map": ["on-off"]}}}, "t").tune.space
    assert space.action_map == ("on-off",) and space.charge_value_g_per_soc == (0.0, 300.0)
    # the power map is a searchable env option like the others
    space = parse_definition({**TUNE, "tune": {"space": {"action_map": ["linear", "power"]}}}, "t").tune.space
    assert space.action_map == ("linear", "power")
    params = {**tuning.search_params(WorkbenchConfig()), "action_map": "power"}
    assert tuning.apply(WorkbenchConfig(), params).env.action_map == "power"


def test_paper_studies_default_to_the_tuned_ppo_config_and_config_overrides_it(tmp_path: Path) -> None:
    """The profiles' ``config`` key names studies/configs/ppo_tuned.toml; --config replaces it."""
    tuned = {
        "learning_rate": 1e-3,
        "gamma": 0.98,
        "log_std_init": -1.0,
        "reward_scale": 0.01,
        "ent_coef": 0.0,
        "charge_value_g_per_soc": 150.0,
    }
    for name in ("source_count", "target_inclusion", "transfer_vs_scratch"):
        for profile in ("quick", "paper"):
            spec = RunSpec(load_definition(name), profile)
            assert spec.config_file() is not None and spec.config_file().endswith("configs/ppo_tuned.toml")
            ppo = spec.config().ppo
            assert {k: getattr(ppo, k) for k in tuned} == tuned
            assert spec.config().env.action_map == "on-off"
    tune = RunSpec(load_definition("tune_ppo"), "paper")
    assert tune.config_file() is None and tune.config().ppo.learning_rate == 0.01  # the paper's defaults
    paper = RunSpec(load_definition("source_count"), "paper", config_path="studies/configs/paper.toml")
    assert paper.config().ppo.learning_rate == 0.01 and paper.config().ppo.gamma == 0.9
    # the expert keys of the studies agree, so they share experts
    keys = {
        ex.expert_key(RunSpec(load_definition(n), "paper").config(), "s", 0, 1, None, "h", "u")
        for n in ("source_count", "target_inclusion", "transfer_vs_scratch")
    }
    assert len(keys) == 1
    with pytest.raises(ConfigError, match=r"profiles\.quick\.config 'nope\.toml' is not a file"):
        parse_definition(
            {**GRID, "profiles": {"quick": {**GRID["profiles"]["quick"], "config": "nope.toml"}}}
        )  # type: ignore[dict-item]
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo]\nlearning_rat = 0.1\n")
    spec = dataclasses.replace(paper, config_path=str(bad))
    with pytest.raises(ConfigError, match="learning_rat"):
        spec.config()


def test_grid_runs_every_cell_once_and_resume_adds_nothing(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.progress.done == 8
    _assert_grid_exactly_once(spec)
    client, exp_id = _client(spec)
    parent = client.get_run(report.parent_run_id)
    assert parent.info.status == "FINISHED" and parent.data.tags["workbench.role"] == "study"
    nested = client.search_runs([exp_id], f"tags.`mlflow.parentRunId` = '{report.parent_run_id}'")
    assert Counter(r.data.tags["workbench.role"] for r in nested) == {"trial": 8, "baseline": 8}
    # experts: one per (n_source, seed), shared by both targets
    reg = ex.registry(st.open_storage(spec.storage_url))
    assert len(reg.get_trials(states=(TrialState.COMPLETE,))) == 4
    n_runs = len(client.search_runs([exp_id], max_results=5000))
    again = run(spec, workers=1, progress=False)
    assert again.complete and again.parent_run_id == report.parent_run_id
    assert len(runner.load_study(spec).get_trials()) == 8
    assert len(client.search_runs([exp_id], max_results=5000)) == n_runs
    # results: CI table, verdict and files
    summary = report.summary
    assert summary is not None
    row = summary.table.filter(
        (summary.table["metric"] == "total_reward") & (summary.table["n_source"] == "20")
    )
    assert row["n"].to_list() == [2, 2] and row["mean"].to_list() == [-74.75, -74.75]
    assert [v.supported for v in summary.verdicts[:2]] == [True, True]
    assert "20 SDC > 5 SDC on TDC1: supported at 95 %" in summary.verdicts[0].text
    for f in ("trials.csv", "trials.parquet", "summary.csv", "summary.parquet", "claims.json"):
        assert (tmp_path / "results" / f).exists()
    arts = {a.path for a in client.list_artifacts(report.parent_run_id, "results")}
    assert "results/claims.json" in arts and "results/summary.parquet" in arts
    _assert_baselines(spec, report.parent_run_id, summary, nested)


def _assert_baselines(spec: RunSpec, parent_id: str, summary: Summary, nested: list[Run]) -> None:
    """The fake grid's baselines: logged once per target under the parent, in the summary and its files,
    and the two claims against them (20 SDC, gaps 1.0 and 1.1 %: above A-ECMS's 1.02, below the rule's)."""
    client, _ = _client(spec)
    runs = [r for r in nested if r.data.tags["workbench.role"] == "baseline"]
    found = {(r.data.tags["workbench.target"], r.data.tags["workbench.baseline"]): r for r in runs}
    assert sorted(found) == sorted((t, b) for t in ("TDC1", "TDC2") for b in FAKE_BASELINE_GAPS)
    for (_, name), r in found.items():
        assert r.data.tags["workbench.study"] == "fake_grid" and r.info.status == "FINISHED"
        assert r.data.tags["workbench.causal"] == ("true" if name in ("aecms", "rule") else "false")
        assert r.data.metrics["gap_to_dp_pct"] == FAKE_BASELINE_GAPS[name]
        assert [a.path for a in client.list_artifacts(r.info.run_id, "trajectories")] == [
            f"trajectories/{r.data.tags['workbench.cycle']}.parquet"
        ]
    parent = client.get_run(parent_id)
    ids = json.loads(parent.data.tags["workbench.baseline_runs"])
    assert {(t, b): i for t, by in ids.items() for b, i in by.items()} == {
        k: r.info.run_id for k, r in found.items()
    }
    assert parent.data.metrics["baseline/TDC2/aecms/reward_gap_to_dp_pct"] == 2.04
    assert parent.data.params["baselines.objective"] == "reward"
    rows = {(r["target"], r["baseline"]): r for r in summary.baselines}
    assert rows.keys() == found.keys() and rows["TDC1", "rule"]["total_reward"] == -104.8
    assert rows["TDC1", "ecms"]["label"] == "ECMS (tuned on the known cycle, not causal)"
    assert not rows["TDC1", "ecms"]["causal"] and rows["TDC1", "aecms"]["causal"]
    claims = summary.verdicts[2:]
    assert [(v.target, v.supported) for v in claims] == [
        ("TDC1", False),
        ("TDC2", False),
        ("TDC1", True),
        ("TDC2", True),
    ]
    assert claims[0].statement.startswith("the learned EMS uses less fuel than A-ECMS")
    assert claims[2].statement.startswith("the learned EMS uses less fuel than the rule-based EMS")
    assert all(v.condition == "n_source=20, include_targets=true, init=expert" for v in claims)
    assert (
        "best-mean condition n_source=20, include_targets=true, init=expert: 1.05 % over 2" in claims[2].text
    )
    assert claims[2].tests[0]["mean_b"] == 4.8 and claims[2].tests[0]["p_value"] < 0.05
    assert (Path(spec.results_dir or "") / "baselines.parquet").exists()
    written = json.loads((Path(spec.results_dir or "") / "claims.json").read_text())
    assert len(written["baselines"]) == 8 and len(written["claims"]) == 6
    assert "results/baselines.parquet" in {a.path for a in client.list_artifacts(parent_id, "results")}


def failing_baselines(cycle: Cycle, cfg: WorkbenchConfig) -> list[BaselineRun]:
    raise RuntimeError(f"no DP on {cycle.cycle_id} (fake)")


def test_failed_baselines_leave_a_summary_that_the_summary_command_completes(tmp_path: Path) -> None:
    """The trials are done when the baselines fail: the study finishes, its claims against the baselines
    are undecidable, and the summary command (:func:`ensure_for_summary`) computes them once later."""
    spec = _spec(tmp_path, baseline_fn=f"{__name__}:failing_baselines")
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.summary is not None
    assert report.errors == ("the baselines failed (RuntimeError: no DP on 4108468_1_022 (fake))",)
    assert report.summary.baselines == ()
    assert [v.text.rsplit(": ", 1)[1] for v in report.summary.verdicts[2:]] == [
        "undecidable (no baseline run on this target)"
    ] * 4
    client, _ = _client(spec)
    assert client.get_run(report.parent_run_id).info.status == "FINISHED"
    fixed = dataclasses.replace(spec, baseline_fn=BASELINE_FAKE)
    assert ensure_for_summary(fixed, runner.load_study(fixed))
    assert not ensure_for_summary(fixed, runner.load_study(fixed))  # once
    summary = summarize_study(fixed)
    assert len(summary.baselines) == 8 and [v.supported for v in summary.verdicts[2:]] == [
        False,
        False,
        True,
        True,
    ]


def test_failed_trial_is_recorded_and_the_study_goes_on(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = _spec(tmp_path)
    bad = cells(spec.definition, spec.budget)[1].key
    monkeypatch.setenv("WB_FAKE_FAIL", bad)
    report = run(spec, workers=1, progress=False)
    assert report.complete and report.progress.failed == 1
    failed = [t for t in runner.load_study(spec).get_trials() if st.status_of(t) == "failed"]
    assert [t.user_attrs[st.SLOT] for t in failed] == [bad]
    assert "diverged: NaN" in failed[0].user_attrs[st.REASON]
    client, _ = _client(spec)
    run_ = client.get_run(failed[0].user_attrs[runner.RUN_ID])
    assert run_.info.status == "FAILED" and "diverged" in run_.data.tags["failure_reason"]
    assert report.summary is not None and report.summary.failed[0]["slot"] == bad
    # a resume does not retry the recorded failure; --retry-failed does
    run(spec, workers=1, progress=False)
    assert len(runner.load_study(spec).get_trials()) == 8
    monkeypatch.delenv("WB_FAKE_FAIL")
    retried = run(dataclasses.replace(spec, retry_failed=True), workers=1, progress=False)
    assert retried.progress.failed == 0
    _assert_grid_exactly_once(spec)


def test_racing_enqueues_are_deduplicated_by_the_claim_protocol(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    study, _ = runner.prepare(spec)
    # a second preparer that raced the first one enqueues every cell again
    for cell in cells(spec.definition, spec.budget):
        study.enqueue_trial(
            {}, user_attrs={st.SLOT: cell.key, runner.CELL: {"levels": dict(cell.levels), "seed": cell.seed}}
        )
    assert len(study.get_trials(states=(TrialState.WAITING,))) == 16
    report = run(spec, workers=1, progress=False)
    assert report.complete
    _assert_grid_exactly_once(spec)
    statuses = Counter(st.status_of(t) for t in runner.load_study(spec).get_trials())
    assert statuses == Counter({"done": 8, "duplicate": 8})


FAKE_METRICS = {"total_reward", "fuel_l_per_100km", "soc_corrected_fuel_l_per_100km", "final_soc"}
FAKE_METRICS |= {"gap_to_dp_pct", "expert_gap_to_dp_pct", "jumpstart_reward"}  # fake_trial's metrics


def _assert_metrics_logged(spec: RunSpec, trials: list[optuna.trial.FrozenTrial]) -> None:
    """Every metric of :func:`fake_trial` reached the trial's record and its MLflow run with its value;
    the NaN one (``expert_gap_to_dp_pct``) is recorded as None and not logged."""
    client, _ = _client(spec)
    for t in trials:
        want = t.user_attrs[runner.METRICS]
        assert set(want) == FAKE_METRICS, t.user_attrs[st.SLOT]
        logged = client.get_run(t.user_attrs[runner.RUN_ID]).data.metrics
        finite = {name: value for name, value in want.items() if value is not None}
        assert set(finite) == FAKE_METRICS - {"expert_gap_to_dp_pct"}
        assert {name: logged.get(name) for name in finite} == finite, t.user_attrs[st.SLOT]
        assert "expert_gap_to_dp_pct" not in logged


def test_two_workers_take_different_cells_and_lose_no_metrics(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    monkeypatch.setenv("WB_FAKE_BARRIER", str(barrier))  # both workers hold a cell at once
    spec = _spec(tmp_path)
    report = run(spec, workers=2, progress=False)
    assert report.complete
    _assert_grid_exactly_once(spec)
    done = runner.load_study(spec).get_trials(states=(TrialState.COMPLETE,))
    pids = Counter(t.user_attrs[st.PID] for t in done)
    assert len(pids) == 2 and os.getpid() not in pids, pids
    assert {int(p.name) for p in barrier.iterdir()} == {int(p) for p in pids}
    _assert_metrics_logged(spec, done)  # every metric of every trial reached the one SQLite store
    # both targets of an (n_source, seed) used one expert (waiting for a held one: test_studies_experts_race)
    reg = ex.registry(st.open_storage(spec.storage_url))
    assert (
        Counter(t.user_attrs[st.SLOT] for t in reg.get_trials(states=(TrialState.COMPLETE,))).most_common(1)[
            0
        ][1]
        == 1
    )
    experts = {t.user_attrs[st.SLOT].split("/")[-1]: t.user_attrs[runner.INFO]["expert_run_id"] for t in done}
    assert len(set(experts.values())) <= 4


_KILLED_WORKER = """
import sys
from pathlib import Path
from workbench.studies import runner
sys.path.insert(0, {tests!r})
import test_studies_runner as t
spec = t._spec(Path({tmp!r}))
if __name__ == "__main__":
    runner.run(spec, workers={workers}, progress=False)
"""


@pytest.mark.parametrize("workers", [1, 2])
def test_kill_9_mid_trial_resumes_and_completes_the_grid_once(tmp_path: Path, workers: int) -> None:
    """kill -9 of ``run``: in-process (workers=1), or of the parent of two workers (they die with it)."""
    spec = _spec(tmp_path)
    runner.prepare(spec)
    hang = cells(spec.definition, spec.budget)[3].key
    flag = tmp_path / "hanging"
    env = {**os.environ, "WB_FAKE_HANG": hang, "WB_FAKE_HANG_FLAG": str(flag)}
    code = textwrap.dedent(_KILLED_WORKER).format(
        tests=str(Path(__file__).parent), tmp=str(tmp_path), workers=workers
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    try:
        deadline = time.time() + 300  # bounds a hang only: seconds idle, over a minute under load
        while not flag.exists():
            assert proc.poll() is None and time.time() < deadline, "the study did not reach the hanging cell"
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    study = runner.load_study(spec)
    client, exp_id = _client(spec)
    if workers == 1:
        assert len(study.get_trials(states=(TrialState.RUNNING,))) == 1
        assert [r for r in client.search_runs([exp_id]) if r.info.status == "RUNNING"]  # left by the kill
    else:  # the orphaned workers get SIGTERM from the kernel (PR_SET_PDEATHSIG) and stop
        trials = study.get_trials()
        pids = {int(t.user_attrs[st.PID]) for t in trials if st.PID in t.user_attrs}
        pids |= {pid for t in trials for _, pid in st.claimants(t)}  # a worker killed mid-claim
        deadline = time.time() + 120
        while alive := [p for p in pids if st._pid_alive(p)]:
            assert time.time() < deadline, f"workers {alive} outlived their killed parent"
            time.sleep(0.2)
    report = run(spec, workers=1, progress=False)
    assert report.complete
    _assert_grid_exactly_once(spec)
    statuses = Counter(st.status_of(t) for t in runner.load_study(spec).get_trials())
    assert statuses["done"] == 8 and 1 <= statuses["interrupted"] <= workers
    killed = [
        r for r in client.search_runs([exp_id]) if r.data.tags.get("workbench.trial_status") == "interrupted"
    ]
    assert killed and all(r.info.status == "KILLED" for r in killed), [
        (r.info.run_name, r.info.status) for r in killed
    ]


TUNE = {
    "name": "fake_tune",
    "kind": "tune",
    "profiles": {
        "quick": {"seeds": 3, "expert_steps": 10, "n_trials": 12},
        "paper": {"seeds": 3, "expert_steps": 10, "n_trials": 12},
    },
}


def test_tpe_study_respects_its_budget_prunes_and_exports_the_best(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from workbench.config import load_config
    from workbench.studies.export import write_best_config
    from workbench.studies.results import best_vs_defaults

    poor = tmp_path / "poor-trial"
    monkeypatch.setenv("WB_FAKE_POOR_TRIAL", str(poor))  # one trial reports far below the median
    spec = _spec(tmp_path, TUNE, trial_fn=TUNE_FAKE)
    report = run(spec, workers=2, progress=False)
    assert report.complete
    study = runner.load_study(spec)
    held = [t for t in study.get_trials() if st.counts(t)]
    assert len(held) == 12
    ref = held[0]
    assert ref.user_attrs[REFERENCE] == "paper-defaults"
    assert ref.params["learning_rate"] == 0.01 and ref.params["one_minus_gamma"] == pytest.approx(0.1)
    assert ref.params["action_map"] == "linear" and ref.params["charge_value_g_per_soc"] == 0.0
    assert {t.params["action_map"] for t in held} <= {"linear", "on-off"}
    assert all(0.0 <= t.params["charge_value_g_per_soc"] <= 300.0 for t in held)
    assert all(1e-5 <= t.params["learning_rate"] <= 3e-2 for t in held)
    assert {t.state for t in held} <= {TrialState.COMPLETE, TrialState.PRUNED}
    pruned = {t.number for t in held if t.state == TrialState.PRUNED}
    assert int(poor.read_text()) in pruned, (poor.read_text(), pruned)  # the median pruner pruned it
    best = best_vs_defaults(study)
    assert best is not None and best["defaults_trial"] == 0
    assert best["best_value"] >= best["defaults_value"]
    path = tmp_path / "best.toml"
    written = write_best_config(spec.config(), best, path)
    assert load_config(path) == written
    best_params = next(t.params for t in held if t.number == best["best_trial"])
    assert written.env.action_map == best["best_env"]["action_map"] == best_params["action_map"]
    assert written.ppo.charge_value_g_per_soc == best_params["charge_value_g_per_soc"]
    assert 0.8 <= written.ppo.gamma <= 0.999
    summary = summarize_study(spec)
    assert summary.best is not None and summary.best["n_complete"] >= 1


def test_stale_detection_uses_the_pid_on_this_host(tmp_path: Path) -> None:
    storage = st.open_storage(str(tmp_path / "j.log"))
    study = optuna.create_study(storage=storage, study_name="s")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    tid = st.create_running(study, "slot-a", {st.PID: dead.pid})
    alive = st.create_running(study, "slot-b")
    assert st.is_stale(storage.get_trial(tid)) and not st.is_stale(storage.get_trial(alive))
    old = st.create_running(
        study, "slot-c", {st.HOST: "elsewhere", st.HEARTBEAT: time.time() - st.GRACE_S - 1}
    )
    assert st.is_stale(storage.get_trial(old))
    assert {t.user_attrs[st.SLOT] for t in st.fail_stale(study)} == {"slot-a", "slot-c"}
    assert st.status_of(storage.get_trial(tid)) == "interrupted" and not st.counts(storage.get_trial(tid))


def test_a_worker_killed_mid_claim_leaves_a_stale_trial(tmp_path: Path) -> None:
    """Killed after taking a WAITING trial but before recording its pid: stale once its claimants are dead."""
    storage = st.open_storage(str(tmp_path / "j.log"))
    study = optuna.create_study(storage=storage, study_name="s")
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        for slot, who in [("dead", [dead.pid]), ("raced", [dead.pid, sleeper.pid]), ("mine", [os.getpid()])]:
            study.enqueue_trial({}, user_attrs={st.SLOT: slot})
            tid = study.get_trials(states=(TrialState.WAITING,))[-1]._trial_id
            for pid in who:  # what claim_waiting writes before it takes the trial, then the kill
                storage.set_trial_user_attr(tid, claimant_attr(st.host(), pid), time.time())
            assert storage.set_trial_state_values(tid, TrialState.RUNNING)
        study.enqueue_trial({}, user_attrs={st.SLOT: "elsewhere", claimant_attr("other-host", dead.pid): 0})
        tid = study.get_trials(states=(TrialState.WAITING,))[-1]._trial_id
        assert storage.set_trial_state_values(tid, TrialState.RUNNING)
        running = study.get_trials(states=(TrialState.RUNNING,))
        stale = {t.user_attrs[st.SLOT]: st.is_stale(t) for t in running}
        # a live racer may still be the winner; our own pid is this claim; another host: heartbeat grace
        assert stale == {"dead": True, "raced": False, "mine": False, "elsewhere": False}
        sleeper.kill()
        sleeper.wait()
        assert st.is_stale(next(t for t in study.get_trials() if t.user_attrs[st.SLOT] == "raced"))
    finally:
        sleeper.kill()
        sleeper.wait()
    assert st.claim_waiting(study) is None  # nothing WAITING is left
    study.enqueue_trial({}, user_attrs={st.SLOT: "real"})
    tid = st.claim_waiting(study)
    assert tid is not None
    real = storage.get_trial(tid)
    assert st.claimants(real) == [(st.host(), os.getpid())] and real.user_attrs[st.PID] == os.getpid()


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs Linux procfs to see zombies")
def test_an_exited_unreaped_worker_counts_as_dead() -> None:
    """A worker orphaned under an init that never reaps stays a zombie; it must not look alive."""
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    try:
        deadline = time.time() + 30
        while Path(f"/proc/{child.pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
            assert time.time() < deadline, "the child did not exit"
            time.sleep(0.02)
        os.kill(child.pid, 0)  # a zombie still answers signal 0 ...
        assert not st._pid_alive(child.pid)  # ... but is not alive
    finally:
        child.wait()
    assert not st._pid_alive(child.pid)
    assert st._pid_alive(os.getpid())


def test_a_changed_definition_does_not_resume_silently(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    runner.prepare(spec)
    other = dict(GRID, profiles={**GRID["profiles"], "quick": {"seeds": 3, "expert_steps": 10}})  # type: ignore[dict-item]
    with pytest.raises(ConfigError, match="another definition/profile"):
        runner.prepare(_spec(tmp_path, other))


def test_ctrl_c_mid_trial_closes_every_run_and_resumes(tmp_path: Path) -> None:
    spec = _spec(tmp_path)
    hang = cells(spec.definition, spec.budget)[2].key
    flag = tmp_path / "hanging"
    env = {**os.environ, "WB_FAKE_HANG": hang, "WB_FAKE_HANG_FLAG": str(flag)}
    code = textwrap.dedent(_KILLED_WORKER).format(
        tests=str(Path(__file__).parent), tmp=str(tmp_path), workers=1
    )
    proc = subprocess.Popen([sys.executable, "-c", code], env=env)
    deadline = time.time() + 300  # only bounds a hang (see above)
    while not flag.exists():
        assert proc.poll() is None and time.time() < deadline, "the study did not reach the hanging cell"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0  # run() returns a report marked interrupted
    client, exp_id = _client(spec)
    runs = client.search_runs([exp_id])
    assert not [r for r in runs if r.info.status == "RUNNING"], "Ctrl-C left a run RUNNING"
    parent = [r for r in runs if r.data.tags.get("workbench.role") == "study"]
    assert [r.info.status for r in parent] == ["KILLED"]
    interrupted = [t for t in runner.load_study(spec).get_trials() if st.status_of(t) == "interrupted"]
    assert [t.user_attrs[st.SLOT] for t in interrupted] == [hang]
    assert run(spec, workers=1, progress=False).complete
    _assert_grid_exactly_once(spec)


def test_eta_uses_this_sessions_pace() -> None:
    assert runner.eta(100.0, 2, 3) == "0:02:30"
    assert runner.eta(5.0, 0, 3) == "-" and runner.eta(5.0, 1, 0) == "0:00:00"


def test_the_paper_defaults_reference_trial_is_never_pruned(tmp_path: Path) -> None:
    """Under a pruner that prunes everything, only the reference trial reports without being pruned."""
    from workbench.studies.context import TrialContext

    class PruneAll(optuna.pruners.BasePruner):
        def prune(self, study: optuna.Study, trial: optuna.trial.FrozenTrial) -> bool:
            return True

    spec = _spec(tmp_path, TUNE, trial_fn=TUNE_FAKE)
    study = optuna.create_study(pruner=PruneAll(), direction="maximize")
    contexts = []
    for attrs in ({REFERENCE: "paper-defaults"}, {}):
        trial = study.ask()
        for key, value in attrs.items():
            trial.set_user_attr(key, value)
        contexts.append(TrialContext(spec, spec.config(), None, trial, "run", {}, study, "key"))
    reference, other = contexts
    for step in range(3):
        reference.report(-1.0, step)
    with pytest.raises(optuna.TrialPruned, match="pruned at step 0"):
        other.report(-1.0, 0)
