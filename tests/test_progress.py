"""Progress bars (:mod:`workbench.progress`): drawn on a real pseudo-terminal, never in ``--json`` output,
with ``--no-progress`` or when stdout is a pipe; for training, transfer's callback, ``baseline all``,
multi-cycle ``evaluate`` and ``study run``. Off a terminal, ``study run`` logs throttled plain lines on
stderr instead (:class:`~workbench.progress.ProgressLog`).

A terminal here is a real pty (``os.openpty``): the CLI runs in a subprocess whose stdout is the pty, or
in-process with ``sys.stdout`` on it. The tiny PPO config, the short cycles and the temp stores are those
of ``test_agents_train``.
"""

from __future__ import annotations

import contextlib
import fcntl
import io
import json
import os
import re
import struct
import subprocess
import sys
import termios
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from test_agents_train import TINY, creep_cycle, tiny_config, urban_cycle
from test_studies_runner import FAKE
from test_studies_runner import _spec as study_spec
from typer.main import get_command
from typer.testing import CliRunner

from workbench import agents
from workbench.baselines import dp as dp_module
from workbench.baselines.suite import run_suite
from workbench.cli import app
from workbench.paths import project_root
from workbench.progress import (
    INTERVAL_ENV,
    LOG_INTERVAL_S,
    ProgressLog,
    duration,
    log_interval_s,
    show_progress,
)
from workbench.studies import run as run_study

_ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")
COARSE = ["--soc-step", "0.005", "--torque-step", "5"]


def _plain(raw: bytes) -> str:
    """Terminal output as text: ANSI control sequences removed, each redraw on its own line."""
    return _ANSI.sub("", raw.decode("utf-8", "replace")).replace("\r", "\n")


def _pty(columns: int = 160) -> tuple[int, int]:
    """A pseudo-terminal (master, slave) ``columns`` wide."""
    master, slave = os.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    return master, slave


def _drain(master: int, chunks: list[bytes]) -> None:
    """Read the pty until its slave side is closed (Linux reports EIO then)."""
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:
            return
        if not data:
            return
        chunks.append(data)


@contextlib.contextmanager
def terminal_stdout(monkeypatch: pytest.MonkeyPatch) -> Iterator[list[str]]:
    """``sys.stdout`` on a pty for the block; the yielded list receives what was written, as text."""
    master, slave = _pty()
    monkeypatch.setenv("COLUMNS", "160")  # rich sizes a console by the process's own fds, not this file
    chunks: list[bytes] = []
    reader = threading.Thread(target=_drain, args=(master, chunks), daemon=True)
    reader.start()
    stream = os.fdopen(slave, "w", encoding="utf-8")
    out: list[str] = []
    try:
        with monkeypatch.context() as m:
            m.setattr(sys, "stdout", stream)
            yield out
    finally:
        stream.close()
        reader.join(timeout=10)
        os.close(master)
        out.append(_plain(b"".join(chunks)))


def _cli_in_process(args: list[str]) -> None:
    """Run the CLI in this process with the streams as they are (CliRunner would replace stdout)."""
    get_command(app).main(args, prog_name="workbench", standalone_mode=False)


def _cli_on_pty(args: list[str], tmp_path: Path) -> str:
    """Run ``workbench ARGS`` in a subprocess whose stdout is a pty; the terminal's text (exit code 0)."""
    master, slave = _pty()
    env = {**os.environ, "PYTHONPATH": str(project_root()), "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "workbench.cli", *args],
        stdin=subprocess.DEVNULL,
        stdout=slave,
        stderr=subprocess.PIPE,
        cwd=tmp_path,
        env=env,
    )
    os.close(slave)
    chunks: list[bytes] = []
    _drain(master, chunks)
    os.close(master)
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr.decode()[-3000:]
    return _plain(b"".join(chunks))


def test_a_bar_is_drawn_only_on_a_terminal_and_only_when_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    with terminal_stdout(monkeypatch) as out, show_progress("demo [x]", 3, enabled=True) as bar:
        assert bar.drawn
        for i in range(3):
            bar.update(i + 1, f"step {i + 1}")
    assert "demo [x]" in out[0] and "3/3 step 3" in out[0] and "ETA 0:00:00" in out[0]
    with terminal_stdout(monkeypatch) as out:
        with show_progress("demo", 3, enabled=False) as bar:
            bar.advance(2, "two")
        assert not bar.drawn and (bar.completed, bar.note) == (2, "two")
    assert out[0] == ""
    piped = io.StringIO()
    monkeypatch.setattr(sys, "stdout", piped)
    with show_progress("demo", 3, enabled=True) as bar:
        bar.advance()
    assert not bar.drawn and piped.getvalue() == ""


def test_training_bar_counts_episodes_with_rate_and_latest_reward(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tiny_config(tmp_path)
    with terminal_stdout(monkeypatch) as out:
        result = agents.train(cfg, [creep_cycle()], seed=0, episodes=4, progress_bar=True)
    assert result.status == "FINISHED" and len(result.episode_rewards) == 4
    text = out[0]
    assert "expert-synthetic-creep-seed0" in text and "4/4" in text and "ETA 0:00:00" in text
    assert re.search(r"\d steps/s, episode 4 reward -?\d", text), text[-2000:]
    # The same run without a terminal draws nothing.
    piped = io.StringIO()
    monkeypatch.setattr(sys, "stdout", piped)
    agents.train(cfg, [creep_cycle()], seed=0, episodes=2, progress_bar=True)
    assert piped.getvalue() == ""


def test_evaluate_cycles_and_baseline_suite_count_cycles(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path / "dp-cache")
    cfg = tiny_config(tmp_path)
    trained = agents.train(cfg, [creep_cycle()], seed=0, steps=128)
    cycles = [creep_cycle(), urban_cycle()]
    with terminal_stdout(monkeypatch) as out:
        results = agents.evaluate_cycles(trained.run_id, cycles, cfg=cfg, log=False, progress_bar=True)
    assert [r.cycle_id for r in results] == ["synthetic-creep", "synthetic-urban"]
    assert f"evaluate {trained.run_id[:8]}" in out[0] and "2/2 synthetic-urban: reward" in out[0]
    assert "0/2 on synthetic-creep" in out[0]
    with terminal_stdout(monkeypatch) as out:
        runs = run_suite(cycles, cfg, baselines=("rule",), log=False, progress_bar=True)
    assert len(runs) == 2
    assert "baselines rule" in out[0] and "1/2 on synthetic-urban" in out[0] and "2/2 done" in out[0]


def test_study_run_draws_its_bar_through_the_shared_helper(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    spec = study_spec(tmp_path, trial_fn=FAKE)
    with terminal_stdout(monkeypatch) as out:
        assert run_study(spec, workers=1, progress=True).complete
    assert spec.name in out[0] and "8/8" in out[0] and "ETA 0:00:00" in out[0]
    piped = io.StringIO()
    monkeypatch.setattr(sys, "stdout", piped)
    assert run_study(spec, workers=1, progress=True).complete  # resumed: nothing left to run
    assert piped.getvalue() == ""


@pytest.mark.slow
@pytest.mark.realdata
def test_cli_bars_on_a_pty_but_not_with_json_no_progress_or_a_pipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(dp_module, "cache_dir", lambda: tmp_path / "dp-cache")
    store = [
        f"--set=tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
        "--set=tracking.experiment=bars",
    ]
    train = ["train", "--cycles", "udds", "--steps", "128", *store, *(f"--set={s}" for s in TINY)]

    text = _cli_on_pty(train, tmp_path)
    assert re.search(r"expert-udds-seed0 .* 128/128 [\d,]+ steps/s .*ETA 0:00:00", text), text[-2000:]
    text = _cli_on_pty([*train, "--json"], tmp_path)
    assert "steps/s" not in text and "ETA" not in text
    run_id = json.loads(text)["run_id"]

    with terminal_stdout(monkeypatch) as out:
        _cli_in_process([*train, "--no-progress"])
    assert "timesteps" in out[0] and "steps/s" not in out[0] and "ETA" not in out[0]
    piped = CliRunner().invoke(app, train)  # stdout is not a terminal
    assert piped.exit_code == 0, piped.output
    assert "timesteps" in piped.stdout and "steps/s" not in piped.stdout and "ETA" not in piped.stdout

    evaluate = ["evaluate", "--run", run_id, "--cycle", "udds,us06", "--no-log", *store]
    with terminal_stdout(monkeypatch) as out:
        _cli_in_process(evaluate)
    assert f"evaluate {run_id[:8]}" in out[0] and "2/2 us06: reward" in out[0]
    assert "evaluation on udds" in out[0] and "evaluation on us06" in out[0]
    with terminal_stdout(monkeypatch) as out:
        _cli_in_process([*evaluate, "--json"])
    assert [e["cycle_id"] for e in json.loads(out[0])] == ["udds", "us06"]

    baseline = ["baseline", "all", "--cycles", "us06", "--baselines", "rule", "--no-log", *COARSE, *store]
    with terminal_stdout(monkeypatch) as out:
        _cli_in_process(baseline)
    assert "baselines rule" in out[0] and "1/1 done us06" in out[0]
    with terminal_stdout(monkeypatch) as out:
        _cli_in_process([*baseline, "--json"])
    assert json.loads(out[0])["runs"][0]["cycle"] == "us06" and "ETA" not in out[0]


# --- plain progress lines off a terminal -----------------------------------------------------------------

_LINE = re.compile(
    r"^progress: (?P<label>\S+): (?P<counts>(?:\w+ \d+/\d+)(?:, \w+ \d+/\d+)*)"
    r" \| elapsed (?P<elapsed>[\dhms]+) \| (?P<tail>eta (?:-|[\dhms]+)|finished|stopped)$"
)


class _Clock:
    """A clock the test moves by hand."""

    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_progress_lines_are_throttled_greppable_and_mask_credentials() -> None:
    clock, out = _Clock(), io.StringIO()
    counts = {"experts": (0, 2), "students": (0, 4), "evaluations": (0, 4)}
    log = ProgressLog("board-quick", counts, stream=out, interval_s=30.0, clock=clock)
    log.update(counts)  # nothing finished: no line
    assert out.getvalue() == ""
    clock.now += 5
    log.update({**counts, "experts": (1, 2)})  # the first change is written at once
    clock.now += 10
    log.update({**counts, "experts": (2, 2)})  # 10 s later: only recorded
    clock.now += 10
    log.update({**counts, "experts": (2, 2), "students": (1, 4)})  # 20 s after the line: recorded
    lines = out.getvalue().splitlines()
    assert lines == [
        "progress: board-quick: experts 1/2, students 0/4, evaluations 0/4 | elapsed 5s | eta 45s"
    ]
    clock.now += 10  # 30 s after the last line: the latest counts
    log.update({"experts": (2, 2), "students": (1, 4), "evaluations": (1, 4)})
    clock.now += 200
    log.close({"experts": (2, 2), "students": (4, 4), "evaluations": (4, 4)})
    lines = out.getvalue().splitlines()
    assert (
        lines[1]
        == "progress: board-quick: experts 2/2, students 1/4, evaluations 1/4 | elapsed 35s | eta 52s"
    )
    assert (
        lines[2]
        == "progress: board-quick: experts 2/2, students 4/4, evaluations 4/4 | elapsed 3m55s | finished"
    )
    assert all(_LINE.match(line) for line in lines), lines
    assert [duration(s) for s in (0, 59.9, 61, 3599, 3600 * 2 + 5 * 60 + 7)] == [
        "0s",
        "59s",
        "1m01s",
        "59m59s",
        "2h05m",
    ]

    secret, out = "postgresql://alice:s3cret@db.example/studies", io.StringIO()
    leaky = ProgressLog(f"study@{secret}", {"trials": (0, 1)}, stream=out, interval_s=0.0, clock=clock)
    leaky.close()
    assert "s3cret" not in out.getvalue() and "stopped" in out.getvalue()


def test_the_interval_is_a_constant_overridden_by_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(INTERVAL_ENV, raising=False)
    assert log_interval_s() == LOG_INTERVAL_S == 30.0
    assert ProgressLog("x", {}).interval_s == 30.0
    monkeypatch.setenv(INTERVAL_ENV, "0.5")
    assert log_interval_s() == 0.5 and ProgressLog("x", {}).interval_s == 0.5
    for bad in ("soon", "-1", "nan"):
        monkeypatch.setenv(INTERVAL_ENV, bad)
        with pytest.raises(ValueError, match=INTERVAL_ENV):
            log_interval_s()


def test_study_run_logs_plain_lines_on_stderr_when_stdout_is_a_pipe(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A fake-trial study in process with stdout on a pipe: evaluation counts on stderr, stdout clean."""
    spec = study_spec(tmp_path, trial_fn=FAKE)
    monkeypatch.setenv(INTERVAL_ENV, "0")
    piped, err = io.StringIO(), io.StringIO()
    monkeypatch.setattr(sys, "stdout", piped)
    monkeypatch.setattr(sys, "stderr", err)
    assert run_study(spec, workers=1, progress=True).complete
    lines = [line for line in err.getvalue().splitlines() if line.startswith("progress: ")]
    assert lines and all(_LINE.match(line) for line in lines), lines
    assert lines[-1].startswith(f"progress: {spec.name}: evaluations 8/8 | elapsed ")
    assert lines[-1].endswith("| finished") and piped.getvalue() == ""
    err.truncate(0)
    err.seek(0)
    assert run_study(spec, workers=1, progress=False).complete  # --no-progress: no line
    assert "progress: " not in err.getvalue()


TINY_STUDY = """
name = "progress_tiny"
title = "progress lines"
kind = "transfer"
metric = "total_reward"

[design]
n_source = [5]
include_targets = [false]
init = ["expert", "scratch"]
target = ["TDC2"]

[profiles.quick]
seeds = 1
expert_steps = 128
student_episodes = 1

[profiles.paper]
seeds = 1
expert_steps = 128
student_episodes = 1
"""


@pytest.mark.slow
@pytest.mark.realdata
def test_cli_study_run_with_stdout_to_a_pipe_logs_experts_students_and_evaluations(tmp_path: Path) -> None:
    """The real ``workbench study run`` (PPO agents, Optuna journal, SQLite MLflow) in a subprocess whose
    stdout is a pipe: its stderr has the progress lines with the three kinds, the final one complete."""
    definition = tmp_path / "progress_tiny.toml"
    definition.write_text(TINY_STUDY)
    store = [
        f"--set=tracking.mlflow_uri=sqlite:///{tmp_path / 'mlflow.db'}",
        "--set=tracking.experiment=lines",
        *(f"--set={s}" for s in TINY),
    ]
    args = [str(definition), "--profile", "quick", "--storage", str(tmp_path / "journal.log"), *store]
    args += ["--results-dir", str(tmp_path / "results")]
    env = {
        **os.environ,
        "PYTHONPATH": str(project_root()),
        "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false",
        INTERVAL_ENV: "0",
        "WORKBENCH_BASELINE_CACHE": str(tmp_path / "baseline-cache"),
    }
    proc = subprocess.run(
        [sys.executable, "-m", "workbench.cli", "study", "run", *args],
        stdin=subprocess.DEVNULL,
        capture_output=True,
        cwd=tmp_path,
        env=env,
        timeout=1200,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.startswith("progress: ")]
    assert lines and all(_LINE.match(line) for line in lines), lines
    kinds = [m["counts"] for line in lines if (m := _LINE.match(line))]
    assert all(re.fullmatch(r"experts \d/1, students \d/2, evaluations \d/2", k) for k in kinds), kinds
    assert lines[-1].startswith("progress: progress_tiny-quick: experts 1/1, students 2/2, evaluations 2/2")
    assert lines[-1].endswith("| finished")
    assert len(lines) >= 2 and "eta" in lines[0]  # a line while it ran, then the final one
    assert "progress:" not in proc.stdout and "progress_tiny-quick: 2/2 done" in proc.stdout
