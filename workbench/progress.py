"""Progress bars on the terminal, one look for every long command.

Training and transfer (timesteps or episodes), ``baseline all`` (cycles), multi-cycle ``evaluate``
(cycles) and ``study run`` (trials) all show the same rich bar: description, bar, done/total, a note
(rate, latest reward, what is running), elapsed time, and the ETA at this run's pace (:func:`eta`).

A bar is drawn only when it is asked for and stdout is a terminal. Otherwise :func:`show_progress` yields
a :class:`Bar` that draws nothing, so callers update it without branching, and output that goes to a file,
a pipe or ``--json`` stays clean.

Off a terminal, the long commands (``study run``, ``leaderboard``) log plain lines on stderr instead
(:class:`ProgressLog`): counts done/total per kind, elapsed time and the ETA, at most one line every
:data:`LOG_INTERVAL_S` (``$WORKBENCH_PROGRESS_INTERVAL_S`` overrides it), and a final line, e.g.
``progress: source_count-quick: experts 3/10, students 12/40, evaluations 5/20 | elapsed 4m12s | eta 11m``.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from typing import TextIO

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from workbench.redact import mask_text  # a label can carry a storage URL

__all__ = [
    "INTERVAL_ENV",
    "LOG_INTERVAL_S",
    "Bar",
    "ProgressLog",
    "duration",
    "eta",
    "log_interval_s",
    "on_terminal",
    "show_progress",
]

LOG_INTERVAL_S = 30.0  # the shortest time between two lines of a ProgressLog
INTERVAL_ENV = "WORKBENCH_PROGRESS_INTERVAL_S"  # overrides LOG_INTERVAL_S (seconds, >= 0), e.g. in tests


def eta(elapsed_s: float, finished: float, remaining: float) -> str:
    """Time left at this run's pace, ``H:MM:SS`` (``-`` before anything finished).

    The pace is the whole run's (``elapsed_s / finished``), not a moving window: study trials take
    minutes, so a window would mostly hold nothing.
    """
    if remaining <= 0:
        return "0:00:00"
    if finished <= 0:
        return "-"
    left = int(elapsed_s / finished * remaining)
    return f"{left // 3600}:{left % 3600 // 60:02d}:{left % 60:02d}"


def on_terminal() -> bool:
    """Whether stdout is a terminal (a bar is drawn only then)."""
    isatty = getattr(sys.stdout, "isatty", None)
    return bool(isatty is not None and isatty())


class Bar:
    """One task of a progress bar: :meth:`update` sets how much is done and the note.

    The ETA counts only what this run did (``completed`` at creation is the starting point, e.g. the
    trials a resumed study had already done). Updates are thread-safe; each is drawn at once, except that
    updates less than ``min_interval_s`` after the last drawn one are only recorded (a training step is
    far shorter than a frame), and the latest values are drawn when the bar closes. A bar without a rich
    ``Progress`` (not asked for, or no terminal) records the values and draws nothing.
    """

    def __init__(
        self,
        progress: Progress | None,
        task: TaskID | None,
        total: float,
        completed: float,
        min_interval_s: float = 0.0,
    ) -> None:
        self._progress = progress
        self._task = task
        self.total = total
        self.completed = completed
        self.note = ""
        self.min_interval_s = min_interval_s
        self._start = completed
        self._t0 = time.monotonic()
        self._drawn_at = -math.inf
        self._lock = threading.Lock()

    @property
    def drawn(self) -> bool:
        """Whether this bar is drawn on the terminal."""
        return self._progress is not None

    def update(self, completed: float, note: str | None = None) -> None:
        """Set the amount done (in the bar's unit) and, if given, the note."""
        with self._lock:
            self.completed = completed
            if note is not None:
                self.note = note
            now = time.monotonic()
            if now - self._drawn_at >= self.min_interval_s:
                self._draw(now)

    def advance(self, amount: float = 1.0, note: str | None = None) -> None:
        """Add ``amount`` to the amount done."""
        self.update(self.completed + amount, note)

    def flush(self) -> None:
        """Draw the latest values now."""
        with self._lock:
            self._draw(time.monotonic())

    def _draw(self, now: float) -> None:
        self._drawn_at = now
        if self._progress is None or self._task is None:
            return
        left = eta(now - self._t0, self.completed - self._start, self.total - self.completed)
        self._progress.update(
            self._task, completed=self.completed, note=escape(self.note), eta=left, refresh=True
        )


@contextlib.contextmanager
def show_progress(
    description: str, total: float, *, enabled: bool, completed: float = 0.0, min_interval_s: float = 0.0
) -> Iterator[Bar]:
    """A bar of ``total`` units (``completed`` already done) shown while the block runs; updates closer
    than ``min_interval_s`` to the last drawn one wait for the next (see :class:`Bar`).

    Drawn only when ``enabled`` and stdout is a terminal (:func:`on_terminal`); otherwise the yielded bar
    draws nothing. The finished bar stays on the terminal, like SB3's ``progress_bar=True``. The bar has
    its own console on stdout as it is now (a redirected ``sys.stdout`` is honoured).
    """
    if not (enabled and on_terminal()):
        yield Bar(None, None, total, completed, min_interval_s)
        return
    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(),
        TextColumn("ETA {task.fields[eta]}"),
        console=Console(),
    )
    task = progress.add_task(escape(description), total=total, note="", eta="-")
    progress.update(task, completed=completed)
    bar = Bar(progress, task, total, completed, min_interval_s)
    with progress:
        try:
            yield bar
        finally:
            bar.flush()


def log_interval_s() -> float:
    """:data:`LOG_INTERVAL_S`, or ``$WORKBENCH_PROGRESS_INTERVAL_S`` when set (a number of seconds >= 0)."""
    raw = os.environ.get(INTERVAL_ENV)
    if raw is None or raw == "":
        return LOG_INTERVAL_S
    try:
        value = float(raw)
    except ValueError:
        raise ValueError(f"${INTERVAL_ENV} = {raw!r} is not a number of seconds") from None
    if not (value >= 0 and math.isfinite(value)):
        raise ValueError(f"${INTERVAL_ENV} = {raw!r} must be a finite number of seconds >= 0")
    return value


def duration(seconds: float) -> str:
    """A short duration: ``45s``, ``4m12s``, ``2h05m``."""
    s = max(0, int(seconds))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


Counts = Mapping[str, tuple[int, int]]  # kind -> (done, total), in the order the line shows them


class ProgressLog:
    """Plain progress lines on a stream (stderr by default) for output that is not a terminal.

    :meth:`update` takes the counts per kind (``{"experts": (3, 10), ...}``) and writes a line when
    something finished since the last line and at least ``interval_s`` passed since it (the first change
    is written at once); :meth:`close` writes the final line. The ETA is this run's pace over all
    kinds together (units finished here, as in :func:`eta`); the counts at creation are the start.
    """

    def __init__(
        self,
        label: str,
        counts: Counts,
        stream: TextIO | None = None,
        interval_s: float | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.label = label
        self.interval_s = log_interval_s() if interval_s is None else interval_s
        self._stream = stream
        self._clock = clock
        self._t0 = clock()
        self._start = sum(done for done, _ in counts.values())
        self._counts = dict(counts)
        self._shown = dict(counts)
        self._written_at = -math.inf
        self._lock = threading.Lock()
        self.lines = 0

    def update(self, counts: Counts) -> None:
        """Record the counts; write a line if something finished and the interval has passed."""
        with self._lock:
            self._counts = dict(counts)
            now = self._clock()
            if self._counts != self._shown and now - self._written_at >= self.interval_s:
                self._write(now, final=False)

    def close(self, counts: Counts | None = None) -> None:
        """Write the final line (with ``counts`` if given)."""
        with self._lock:
            if counts is not None:
                self._counts = dict(counts)
            self._write(self._clock(), final=True)

    def text(self, now: float, final: bool = False) -> str:
        """The line for the current counts at time ``now`` (of the log's clock)."""
        elapsed = now - self._t0
        parts = ", ".join(f"{kind} {done}/{total}" for kind, (done, total) in self._counts.items())
        done = sum(d for d, _ in self._counts.values())
        remaining = sum(max(0, t - d) for d, t in self._counts.values())
        if final:
            tail = "finished" if remaining == 0 else "stopped"
        elif remaining == 0:
            tail = "eta 0s"
        elif done - self._start <= 0:
            tail = "eta -"
        else:
            tail = f"eta {duration(elapsed / (done - self._start) * remaining)}"
        return f"progress: {self.label}: {parts} | elapsed {duration(elapsed)} | {tail}"

    def _write(self, now: float, final: bool) -> None:
        stream = self._stream or sys.stderr
        stream.write(mask_text(self.text(now, final)) + "\n")
        stream.flush()
        self._written_at = now
        self._shown = dict(self._counts)
        self.lines += 1
