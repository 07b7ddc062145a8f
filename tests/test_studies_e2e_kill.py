"""A real quick study (transfer_vs_scratch, real agents) killed with SIGKILL mid-training resumes once."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import Counter
from pathlib import Path

import mlflow
from test_studies_e2e import _tiny, pytestmark  # noqa: F401  (same skips and markers)
from test_studies_runner import _assert_grid_exactly_once

from workbench.studies import run, runner
from workbench.studies import storage as st
from workbench.studies import students as sr

_KILLED = """
import sys
from pathlib import Path
sys.path.insert(0, {tests!r})
from workbench.studies import runner
import test_studies_e2e as t
if __name__ == "__main__":
    runner.run(t._tiny("transfer_vs_scratch", Path({tmp!r})), workers=1, progress=False)
"""


def test_real_study_killed_during_training_resumes_once(tmp_path: Path) -> None:
    spec = _tiny("transfer_vs_scratch", tmp_path)
    runner.prepare(spec)  # creates the stores first, so this process never races their creation
    code = textwrap.dedent(_KILLED).format(tests=str(Path(__file__).parent), tmp=str(tmp_path))
    proc = subprocess.Popen([sys.executable, "-c", code], env=dict(os.environ))
    uri = spec.config().tracking.mlflow_uri
    try:
        deadline = time.time() + 300  # only bounds a hang
        while True:  # wait for a student (or scratch) run of the agents to be training
            assert proc.poll() is None and time.time() < deadline, "the study did not start training"
            client = mlflow.MlflowClient(uri)
            running = client.search_runs(
                [e.experiment_id for e in client.search_experiments()], "attributes.status = 'RUNNING'"
            )
            if any(r.data.tags.get("workbench.role") in ("student", "scratch") for r in running):
                break
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    report = run(spec, workers=1, progress=False)
    assert report.complete
    _assert_grid_exactly_once(spec)
    statuses = Counter(st.status_of(t) for t in runner.load_study(spec).get_trials())
    assert statuses["done"] == 2 and statuses["interrupted"] == 1
    assert report.summary is not None
    assert {r["init"] for r in report.summary.trials.to_dicts()} == {"expert", "scratch"}
    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()])
    assert not [r for r in runs if r.info.status == "RUNNING"]
    experts = [
        r for r in runs if r.data.tags.get("workbench.role") == "expert" and r.info.status == "FINISHED"
    ]
    assert len(experts) == 1  # trained once, reused by both transfer cells (and across the resume)
    # the killed student's claim in the student registry is taken over: one done claim per cell
    claims = Counter(
        (t.user_attrs[st.SLOT], st.status_of(t))
        for t in sr.registry(st.open_storage(spec.storage_url)).get_trials()
    )
    assert sorted(status for _slot, status in claims) == ["done", "done", "interrupted"]
    assert len({slot for slot, status in claims if status == "done"}) == 2
