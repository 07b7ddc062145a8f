"""``workbench study status|summary|best`` on studies prepared in temp stores (real Optuna and MLflow)."""

from __future__ import annotations

import json
from pathlib import Path

from test_studies_runner import BASELINE_FAKE, FAKE, TUNE_FAKE
from typer.testing import CliRunner

from workbench.cli import app
from workbench.config import load_config
from workbench.studies import RunSpec, load_definition, run

runner = CliRunner()


def _opts(tmp_path: Path) -> list[str]:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    return ["--profile", "quick", "--storage", str(tmp_path / "j.log"), "--set", f"tracking.mlflow_uri={uri}"]


def _spec(tmp_path: Path, name: str, fn: str) -> RunSpec:
    return RunSpec(
        definition=load_definition(name),
        profile="quick",
        storage_url=str(tmp_path / "j.log"),
        overrides=(f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",),
        trial_fn=fn,
        baseline_fn=BASELINE_FAKE,
        results_dir=str(tmp_path / "results"),
    )


def test_status_and_summary_of_a_finished_study(tmp_path: Path) -> None:
    assert run(_spec(tmp_path, "source_count", FAKE), workers=1, progress=False).complete
    res = runner.invoke(app, ["study", "status", "source_count", *_opts(tmp_path), "--json"])
    assert res.exit_code == 0, res.output
    status = json.loads(res.output)
    assert status["total"] == 6 and status["done"] == 6 and status["missing_cells"] == []
    out = ["--results-dir", str(tmp_path / "out")]
    res = runner.invoke(app, ["study", "summary", "source_count", *_opts(tmp_path), *out, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert {c["n_source"] for c in summary["conditions"]} == {"5", "10", "20"}
    assert (tmp_path / "out" / "summary.csv").exists() and (tmp_path / "out" / "trials.parquet").exists()
    assert [c["text"].split(":")[0] for c in summary["claims"]][:2] == [
        "20 SDC > 10 SDC > 5 SDC (total reward on the TDC) on TDC1",
        "20 SDC > 10 SDC > 5 SDC (total reward on the TDC) on TDC2",
    ]
    assert {(b["target"], b["baseline"]) for b in summary["baselines"]} == {
        (t, b) for t in ("TDC1", "TDC2") for b in ("dp", "ecms", "aecms", "rule")
    }
    against = [c for c in summary["claims"] if c["statement"].startswith("the learned EMS uses less fuel")]
    assert len(against) == 4 and all(
        c["condition"] == "n_source=20, include_targets=true, init=expert" for c in against
    )
    assert all("undecidable (needs >= 2 seeds)" in c["text"] for c in against)  # quick: one seed
    res = runner.invoke(app, ["study", "summary", "source_count", *_opts(tmp_path), *out])
    assert res.exit_code == 0 and "ECMS (tuned on the known cycle, not causal)" in res.output, res.output
    res = runner.invoke(app, ["study", "status", "target_inclusion", *_opts(tmp_path)])
    assert res.exit_code == 1 and "does not exist" in res.output


def test_best_exports_a_config_the_other_studies_accept(tmp_path: Path) -> None:
    assert run(_spec(tmp_path, "tune_ppo", TUNE_FAKE), workers=1, progress=False).complete
    out = tmp_path / "best.toml"
    res = runner.invoke(app, ["study", "best", "tune_ppo", *_opts(tmp_path), "-o", str(out), "--json"])
    assert res.exit_code == 0, res.output
    best = json.loads(res.output)
    assert best["defaults_trial"] == 0 and best["best_value"] >= best["defaults_value"]
    cfg = load_config(out)
    assert cfg.ppo.learning_rate == best["best_ppo"]["learning_rate"]
    assert list(cfg.ppo.net_arch) == best["best_ppo"]["net_arch"]
    res = runner.invoke(app, ["study", "best", "source_count", *_opts(tmp_path)])
    assert res.exit_code == 2 and "not a tuning study" in res.output


def test_run_rejects_an_unknown_study_or_profile(tmp_path: Path) -> None:
    res = runner.invoke(app, ["study", "run", "nope", *_opts(tmp_path)])
    assert res.exit_code == 2 and "unknown study 'nope'" in res.output
    assert "leaderboard" not in res.output.split("defined studies are:")[1]
    res = runner.invoke(app, ["study", "run", "leaderboard", *_opts(tmp_path)])
    assert res.exit_code == 2 and "run `workbench leaderboard`" in res.output
    opts = _opts(tmp_path)
    opts[1] = "huge"
    res = runner.invoke(app, ["study", "run", "source_count", *opts])
    assert res.exit_code == 2 and "unknown profile 'huge'" in res.output
