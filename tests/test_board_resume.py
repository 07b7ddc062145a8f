"""kill -9 of the whole leaderboard mid-board (its process and its workers), then the same command:
every cell, expert, student and held-out evaluation exactly once, nothing left RUNNING.

A tiny board (two PPO strategies, one seed, TDC2 and HWFET cells, one held-out cycle; tiny networks)
through the real CLI, study runner, agents, Optuna journal and SQLite MLflow store. The kill point is
a state, not a time: the first student run RUNNING in MLflow. The process group is killed with SIGKILL,
so no worker records anything on its way out.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
import tomllib
from collections import Counter
from pathlib import Path

import mlflow
from test_leaderboard import TINY
from test_studies_e2e import pytestmark  # noqa: F401  (same skips and markers)
from test_studies_runner import _cell_counts

from workbench.paths import project_root
from workbench.studies import experts as ex
from workbench.studies import storage as st
from workbench.studies import students as sr
from workbench.studies.board_schedule import eval_registry
from workbench.studies.board_spec import leaderboard_path, load_leaderboard, strategy_spec
from workbench.studies.definition import cells
from workbench.tags import ROLE, RUN_CELL, SLOT, STUDY

HELD = "4107032_1_008"


def _board_file(tmp_path: Path) -> Path:
    data = tomllib.loads(leaderboard_path().read_text())
    keep = ("ppo_tuned", "ppo_paper")
    lines = [
        f"title = {json.dumps(data['title'])}",
        f"n_source = {data['n_source']}",
        'targets = ["TDC2"]',
        f"held_out_file = {json.dumps(str(project_root() / 'data' / 'leaderboard_held_out.json'))}",
    ]
    for s in data["strategies"]:
        if s["key"] in keep:
            s["config"] = str(leaderboard_path().parent / s["config"])
            lines += ["[[strategies]]", *(f"{k} = {json.dumps(v)}" for k, v in s.items())]
    for name in ("quick", "paper"):
        lines += [f"[profiles.{name}]", "seeds = 1", "expert_steps = 256", "student_episodes = 1"]
        lines += ["held_out = 1", 'certification = ["hwfet"]']
    path = tmp_path / "leaderboard.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _done_once(reg: object, keys: int) -> None:
    claims = Counter((t.user_attrs[SLOT], st.status_of(t)) for t in reg.get_trials())  # type: ignore[attr-defined]
    done = [slot for slot, status in claims if status == "done"]
    assert len(done) == keys and all(claims[(slot, "done")] == 1 for slot in done), claims


def _student_running(db: Path) -> bool:
    """Whether a student run is RUNNING, read from the store's tables without an MLflow client: a client
    would run the store's schema migrations while the board's own processes are running them."""
    if not db.exists():
        return False
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=5) as con:
            rows = con.execute(
                "SELECT 1 FROM runs JOIN tags ON tags.run_uuid = runs.run_uuid WHERE runs.status = 'RUNNING'"
                " AND tags.key = 'workbench.role' AND tags.value = 'student' LIMIT 1"
            ).fetchall()
    except sqlite3.OperationalError:  # the tables do not exist yet, or the database is locked
        return False
    return bool(rows)


def test_kill_9_mid_board_resumes_every_cell_once(tmp_path: Path) -> None:
    board_file = _board_file(tmp_path)
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    journal = str(tmp_path / "journal.log")
    sets = (*TINY, f"tracking.mlflow_uri={uri}", "tracking.experiment=lb")
    cmd = [sys.executable, "-m", "workbench", "leaderboard", "--profile", "quick", "--file", str(board_file)]
    cmd += ["--storage", journal, "--workers", "2", "--no-page", "--results-dir", str(tmp_path / "results")]
    cmd += [x for s in sets for x in ("--set", s)]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL)
    try:
        deadline = time.time() + 900  # only bounds a hang
        while True:  # the kill point: a student run of the agents training
            assert proc.poll() is None and time.time() < deadline, "the board did not start a student"
            if _student_running(tmp_path / "mlflow.db"):
                break
            time.sleep(0.2)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    again = subprocess.run([*cmd, "--json"], capture_output=True, text=True, check=False)
    assert again.returncode == 0, again.stderr[-3000:]
    rows = json.loads(again.stdout)["rows"]
    learned = [r for r in rows if r["strategy"] not in ("DP", "ECMS", "A-ECMS", "rule")]
    assert len(learned) == 2 * 3 and all(r["n"] == 1 for r in learned)  # 2 strategies x 3 cycles
    board = load_leaderboard(board_file)
    client = mlflow.MlflowClient(uri)
    runs = client.search_runs([e.experiment_id for e in client.search_experiments()], max_results=5000)
    for s in board.strategies:  # each strategy's cells: one done trial and one finished trial run each
        spec = strategy_spec(board, s, "quick", journal, sets)
        keys = [c.key for c in cells(spec.definition, spec.budget)]
        assert _cell_counts(spec) == Counter(keys)
        finished = Counter(
            r.data.tags[RUN_CELL]
            for r in runs
            if r.data.tags.get(STUDY) == spec.definition.name
            and r.data.tags.get(ROLE) == "trial"
            and r.info.status == "FINISHED"
        )
        assert finished == Counter(keys)
    storage = st.open_storage(journal)
    _done_once(ex.registry(storage), 2)  # one expert per strategy
    _done_once(sr.registry(storage), 4)  # TDC2 and HWFET per strategy
    _done_once(eval_registry(storage), 2)  # each expert's held-out rollout
    assert not [r.info.run_name for r in runs if r.info.status == "RUNNING"]
    experts = [
        r for r in runs if r.data.tags.get("workbench.role") == "expert" and r.info.status == "FINISHED"
    ]
    assert len(experts) == 2
    for r in experts:  # logged once: the killed run's rollout, if any, was never half-recorded twice
        assert len(client.get_metric_history(r.info.run_id, f"eval/{HELD}/gap_to_dp_pct")) == 1
