"""The RDB storage path (the documented multi-machine set-up) against a real PostgreSQL server.

The server is the ``postgres_url`` fixture of ``conftest.py`` (started by the test; where PostgreSQL is
not installed the test skips with the reason, or fails under ``CI=true``).
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
from optuna.trial import TrialState
from test_studies_runner import _assert_grid_exactly_once, _spec

from workbench.studies import experts as ex
from workbench.studies import run, runner
from workbench.studies import storage as st


def test_two_workers_share_a_study_through_postgresql(
    postgres_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    monkeypatch.setenv("WB_FAKE_BARRIER", str(barrier))  # both workers hold a cell at once
    spec = _spec(tmp_path, storage_url=postgres_url)
    report = run(spec, workers=2, progress=False)
    assert report.complete
    _assert_grid_exactly_once(spec)
    study = runner.load_study(spec)
    assert type(study._storage).__name__ in ("RDBStorage", "_CachedStorage")
    pids = Counter(t.user_attrs[st.PID] for t in study.get_trials(states=(TrialState.COMPLETE,)))
    assert len(pids) == 2 and {int(p.name) for p in barrier.iterdir()} == {int(p) for p in pids}
    reg = ex.registry(st.open_storage(postgres_url))
    assert len(reg.get_trials(states=(TrialState.COMPLETE,))) == 4
    again = run(spec, workers=1, progress=False)  # resume: nothing left to do
    assert again.complete and len(runner.load_study(spec).get_trials()) == 8
