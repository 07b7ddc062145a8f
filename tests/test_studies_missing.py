"""A study asked for under a profile it was not run with: the error names the studies the storage holds
and the option that selects each (real Optuna journal, SQLite MLflow store, fake trials)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from test_studies_cli import TUNE_FAKE, _opts, _spec
from test_studies_runner import FAKE
from typer.testing import CliRunner

from workbench.cli import app
from workbench.studies import run
from workbench.studies.results import missing_board_message, missing_study_message

cli = CliRunner()


def _paper(tmp_path: Path) -> list[str]:
    return [o if o != "quick" else "paper" for o in _opts(tmp_path)]


def test_status_summary_and_best_under_the_wrong_profile_name_the_stored_ones(tmp_path: Path) -> None:
    assert run(_spec(tmp_path, "source_count", FAKE), workers=1, progress=False).complete
    for command in ("status", "summary"):
        res = cli.invoke(app, ["study", command, "source_count", *_paper(tmp_path)])
        assert res.exit_code == 1, res.output
        text = " ".join(res.output.split())  # the console wraps long lines
        assert (
            "study 'source_count-paper' does not exist in this storage; "
            "stored: source_count-quick (use --profile quick)"
        ) in text, text
    res = cli.invoke(app, ["study", "status", "target_inclusion", *_opts(tmp_path)])
    assert res.exit_code == 1
    text = " ".join(res.output.split())
    assert (
        "no study of target_inclusion is stored yet: start it with `workbench study run target_inclusion`"
        in text
    )

    tune = _spec(tmp_path, "tune_ppo", TUNE_FAKE)
    renamed = dataclasses.replace(tune, study_name="tune_ppo-mine")
    assert run(renamed, workers=1, progress=False).complete
    res = cli.invoke(app, ["study", "best", "tune_ppo", *_opts(tmp_path)])
    assert res.exit_code == 1
    assert "stored: tune_ppo-mine (use --study-name tune_ppo-mine)" in " ".join(res.output.split())
    assert missing_study_message(tune) == (
        "study 'tune_ppo-quick' does not exist in this storage; "
        "stored: tune_ppo-mine (use --study-name tune_ppo-mine)"
    )


def test_a_board_read_under_the_wrong_profile_names_the_profiles_it_was_run_with(tmp_path: Path) -> None:
    quick = [_spec(tmp_path, name, FAKE) for name in ("source_count", "target_inclusion")]
    paper = [dataclasses.replace(spec, profile="paper") for spec in quick]
    assert missing_board_message(paper) == (
        "no study of this board's profile 'paper' is in this storage; none under another profile either"
    )
    assert run(quick[0], workers=1, progress=False).complete
    assert missing_board_message(quick) is None  # one strategy's study is there
    assert missing_board_message(paper) == (
        "no study of this board's profile 'paper' is in this storage; "
        "stored under: quick (use --profile quick)"
    )
