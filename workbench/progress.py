"""Progress bars on the terminal, one look for every long command.

Training and transfer (timesteps or episodes), ``baseline all`` (cycles), multi-cycle ``evaluate``
(cycles) and ``study run`` (trials) all show the same rich bar: description, bar, done/total, a note
(rate, latest reward, what is running), elapsed time, and the ETA at this session's pace (:func:`eta`).

A bar is drawn only when it is asked for and stdout is a terminal. Otherwise :func:`show_progress` yields
a :class:`Bar` that draws nothing, so callers update it without branching, and output that goes to a file,
a pipe or ``--json`` stays clean.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from collections.abc import Iterator

from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

__all__ = ["Bar", "eta", "on_terminal", "show_progress"]


def eta(elapsed_s: float, finished: float, remaining: float) -> str:
    """Time left at this session's pace, ``H:MM:SS`` (``-`` before anything finished).

    The pace is the whole session's (``elapsed_s / finished``), not a moving window: study trials take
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

    The ETA counts only what this session did (``completed`` at creation is the starting point, e.g. the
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
