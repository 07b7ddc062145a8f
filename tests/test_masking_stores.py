"""No password reaches the stores through failures or the study's record of its tracking store.

Exception text (MLflow's HTTP errors read "API request to {url} failed", the URL with its password) is
masked in a training run's failure tag and in a study trial's storage reason, ``traceback.txt`` and
failure tag; the study's ``workbench.mlflow_uri`` attribute holds the masked tracking URI. Checked on real
SQLite MLflow stores and Optuna journal storages by searching every byte they wrote for the password.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient
from test_agents_train import creep_cycle, tiny_config
from test_studies_runner import _spec as study_spec

from workbench import agents
from workbench.agents import training
from workbench.redact import mask_text, mask_uri
from workbench.studies import TrialContext, TrialOutcome, run, runner
from workbench.tags import FAILURE_REASON, PARENT_URI_ATTR, REASON, RUN_ID

SECRET = "s3cret"
LEAKY = f"API request to postgresql://u:{SECRET}@h/db failed"
MASKED = "API request to postgresql://u:***@h/db failed"
# SQLite ignores the password query parameter (it is there to be masked); SQLAlchemy says so each time.
QUERY_IGNORED = "ignore:Query string argument.*pysqlite:sqlalchemy.exc.SAWarning"


def leaky_trial(ctx: TrialContext) -> TrialOutcome:
    """Seed 0 raises with a password in the message; seed 1 reports it as its failure reason."""
    assert ctx.cell is not None
    if ctx.cell.seed == 0:
        raise RuntimeError(LEAKY)
    return TrialOutcome(math.nan, {}, failure_reason=LEAKY)


def _files_holding_the_secret(folder: Path) -> list[str]:
    return [str(f) for f in folder.rglob("*") if f.is_file() and SECRET.encode() in f.read_bytes()]


def test_a_training_run_failing_with_a_password_in_the_error_tags_it_masked(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def unreachable_store(*args: object, **kwargs: object) -> None:
        raise RuntimeError(LEAKY)

    monkeypatch.setattr(training, "build_agent", unreachable_store)  # fails inside the open run
    cfg = tiny_config(tmp_path)
    with pytest.raises(RuntimeError, match=SECRET):  # the caller's own exception is left as it is
        agents.train(cfg, [creep_cycle()], seed=0, steps=64)
    client = MlflowClient(cfg.tracking.mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("agents-test").experiment_id])
    assert run.info.status == "FAILED"
    assert run.data.tags[FAILURE_REASON] == f"RuntimeError: {MASKED}"
    assert _files_holding_the_secret(tmp_path) == []


@pytest.mark.filterwarnings(QUERY_IGNORED)
def test_a_missing_model_error_names_the_store_masked(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, f"tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}?password={SECRET}")
    with pytest.raises(
        ValueError, match=r"has no model/model\.json in sqlite:///.*\?password=\*\*\*:"
    ) as info:
        agents.load_spec("0" * 32, cfg)
    assert SECRET not in str(info.value)


@pytest.mark.filterwarnings(QUERY_IGNORED)
def test_failing_trials_and_the_study_record_leave_no_password_in_the_stores(tmp_path: Path) -> None:
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}?password={SECRET}"
    spec = study_spec(
        tmp_path,
        trial_fn=f"{__name__}:leaky_trial",
        overrides=(f"tracking.mlflow_uri={uri}", "tracking.experiment=t"),
    )
    report = run(spec, workers=1, progress=False)
    assert report.progress.failed == report.progress.total == 8
    study = runner.load_study(spec)
    client = MlflowClient(uri)
    for trial in study.get_trials():
        reason = trial.user_attrs[REASON]
        assert reason == (f"RuntimeError: {MASKED}" if trial.params["seed"] == 0 else MASKED)
        run_id = trial.user_attrs[RUN_ID]
        assert client.get_run(run_id).data.tags[FAILURE_REASON] == reason
        if trial.params["seed"] == 0:
            local = client.download_artifacts(run_id, "traceback.txt", str(tmp_path / "tb"))
            assert MASKED in Path(local).read_text()
    assert study.user_attrs[PARENT_URI_ATTR] == mask_uri(uri) == mask_text(uri) != uri
    assert _files_holding_the_secret(tmp_path) == []
    # Resuming compares the masked forms: the same parent run, also for an attribute an older workbench
    # stored unmasked (which is then masked).
    assert runner.prepare(spec)[1] == report.parent_run_id
    study.set_user_attr(PARENT_URI_ATTR, uri)
    assert runner.prepare(spec)[1] == report.parent_run_id
    assert runner.load_study(spec).user_attrs[PARENT_URI_ATTR] == mask_uri(uri)
