"""Two workers that need one expert at once: the second waits for the first and reuses its run.

The interleaving is forced, not hoped for: worker A trains only once worker B has seen A's claim and
entered the registry's wait (B's poll touches a file), so the test cannot pass with the workers in turn.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from optuna.trial import TrialState

from workbench.studies import experts as ex
from workbench.studies import storage as st

_WORKER = """
import json, sys, time
from pathlib import Path
from workbench.studies import experts as ex
from workbench.studies import storage as st

role, journal, folder = sys.argv[1], sys.argv[2], Path(sys.argv[3])
deadline = time.monotonic() + 300.0  # bounds a hang only


def wait_for(name):
    while not (folder / name).exists():
        if time.monotonic() > deadline:
            raise SystemExit(f"{role}: {name} never appeared")
        time.sleep(0.02)


def train(claim):
    (folder / "a-holds").touch()
    wait_for("b-waits")  # B is inside get_or_run's wait for this claim
    return "run-of-a"


if role == "b":
    wait_for("a-holds")
    real_sleep = time.sleep

    def polling(seconds):
        (folder / "b-waits").touch()
        real_sleep(seconds)

    ex.time.sleep = polling  # the registry's poll while another worker holds the key
reg = ex.registry(st.open_storage(journal))
run_id, trained = ex.get_or_train(reg, "expert-1", train if role == "a" else None)
print(json.dumps({"run_id": run_id, "trained": trained}))
"""


def test_a_second_worker_waits_for_the_expert_the_first_trains_and_reuses_it(tmp_path: Path) -> None:
    journal = str(tmp_path / "journal.log")
    ex.registry(st.open_storage(journal))  # created once, before the workers race for the key
    procs = {
        role: subprocess.Popen(
            [sys.executable, "-c", _WORKER, role, journal, str(tmp_path)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for role in ("a", "b")
    }
    out: dict[str, dict[str, object]] = {}
    for role, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=600)
        assert proc.returncode == 0, f"{role}: {stderr[-2000:]}"
        out[role] = json.loads(stdout.strip().splitlines()[-1])
    assert out["a"] == {"run_id": "run-of-a", "trained": True}
    assert out["b"] == {"run_id": "run-of-a", "trained": False}  # awaited, not trained again
    assert (tmp_path / "b-waits").exists()
    reg = ex.registry(st.open_storage(journal))
    trials = reg.get_trials()
    assert [t.state for t in trials] == [TrialState.COMPLETE]  # one claim, completed once
