"""Bounded, visible waits for the shared services: the study storage (an RDB) and the tracking server.

Every call to one of them goes through :func:`call`: a call that fails because the service is
unreachable is retried with backoff (0.5 s doubling to 10 s) for at most :func:`window_s` seconds
(``tracking.service_wait_s``). The first caller that starts waiting prints one line on stderr, and the
first call that succeeds after it prints one when the service is back (on a terminal or not). Past the
window the call raises :class:`ServiceUnavailableError`, whose one-line message names the service, its
masked URL, what failed and what to check; from then on the process does not wait again for that
service (each later call tries once), so a worker's clean-up after the fault costs no second window.

Which exceptions mean "unreachable" is the caller's test (``is_outage``): connection errors of the
database driver and of HTTP, not the service's answers (a missing run, a finished trial).
"""

from __future__ import annotations

import re
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from typing import TypeVar

from workbench.redact import mask_text, mask_uri

DEFAULT_WINDOW_S = 180.0
FIRST_BACKOFF_S = 0.5
MAX_BACKOFF_S = 10.0
EXIT_CODE = 75  # EX_TEMPFAIL of sysexits.h: a temporary failure, the same command can be run again

T = TypeVar("T")

_window_s = DEFAULT_WINDOW_S
_lock = threading.Lock()
_down_since: dict[tuple[str, str], float] = {}  # services this process is waiting for
_gone: set[tuple[str, str]] = set()  # services whose window ran out: try once, do not wait again


class ServiceUnavailableError(RuntimeError):
    """A shared service stayed unreachable for the whole wait window; the message is one masked line."""

    def __init__(self, service: str, url: str, detail: str, waited_s: float, check: str) -> None:
        self.service = service
        self.url = mask_uri(url)
        message = (
            f"{service} unreachable at {self.url} (waited {waited_s:.0f} s, tracking.service_wait_s = "
            f"{window_s():g}): {first_line(detail)}; {check}, then run the same command again"
        )
        super().__init__(mask_text(message))


def set_window(seconds: float) -> None:
    """How long a call waits for an unreachable service before it gives up (``tracking.service_wait_s``)."""
    global _window_s
    _window_s = max(0.0, float(seconds))


def window_s() -> float:
    return _window_s


_ERRNO = re.compile(r"\[Errno -?\d+\] [^'\"()]+")


def first_line(text: str, limit: int = 300) -> str:
    """The first non-empty line of ``text`` (an exception message), masked and at most ``limit`` chars;
    an HTTP client's nested connection error shortened to its ``[Errno N] reason``."""
    line = next((ln.strip() for ln in str(text).splitlines() if ln.strip()), "")
    errno = _ERRNO.search(line) if "HTTPConnectionPool" in line or "HTTPSConnectionPool" in line else None
    if errno is not None:
        line = f"{line.partition(':')[0]}: {errno[0].strip()}"
    return mask_text(line)[:limit]


def chain(exc: BaseException) -> Iterator[BaseException]:
    """``exc`` and the exceptions it was raised from or during (``__cause__``, ``__context__``)."""
    seen: set[int] = set()
    todo: list[BaseException] = [exc]
    while todo:
        e = todo.pop(0)
        if id(e) in seen:
            continue
        seen.add(id(e))
        yield e
        todo += [c for c in (e.__cause__, e.__context__) if c is not None]


def root_cause(exc: BaseException) -> BaseException:
    """The exception at the bottom of ``exc``'s explicit chain (``raise ... from``): what a wrapper such as
    Optuna's "invalid data in the commit" was raised from, the driver's error that names the fault."""
    seen = {id(exc)}
    while exc.__cause__ is not None and id(exc.__cause__) not in seen:
        exc = exc.__cause__
        seen.add(id(exc))
    return exc


def describe(exc: BaseException) -> str:
    """``Type: message`` of the root cause of ``exc`` (its first line, masked)."""
    cause = root_cause(exc)
    return first_line(f"{type(cause).__name__}: {cause}")


def unavailable(exc: BaseException) -> ServiceUnavailableError | None:
    """The :class:`ServiceUnavailableError` behind ``exc`` (itself or one it was raised from), if any."""
    return next((e for e in chain(exc) if isinstance(e, ServiceUnavailableError)), None)


def _say(text: str) -> None:
    with _lock:
        sys.stderr.write(mask_text(text) + "\n")
        sys.stderr.flush()


def call(
    service: str,
    url: str,
    fn: Callable[[], T],
    is_outage: Callable[[BaseException], bool],
    check: str,
) -> T:
    """``fn()``, retried while it fails with an outage (see the module docstring)."""
    key = (service, mask_uri(url))
    started: float | None = None
    delay = FIRST_BACKOFF_S
    while True:
        try:
            result = fn()
        except BaseException as exc:
            if not isinstance(exc, Exception) or not is_outage(exc):
                raise
            now = time.monotonic()
            with _lock:
                gone = key in _gone
                first = key not in _down_since
                if first:
                    _down_since[key] = now
            if started is None:
                started = now
            if gone or now - started >= _window_s:
                with _lock:
                    _gone.add(key)
                waited = now - _down_since.get(key, started)
                raise ServiceUnavailableError(service, url, describe(exc), waited, check) from None
            if first:
                _say(
                    f"waiting for the {service} at {key[1]} (up to {_window_s:g} s, "
                    f"tracking.service_wait_s): {describe(exc)}"
                )
            time.sleep(min(delay, max(0.05, started + _window_s - now)))
            delay = min(MAX_BACKOFF_S, delay * 2)
            continue
        with _lock:
            since = _down_since.pop(key, None)
            _gone.discard(key)
        if since is not None:
            _say(f"the {service} at {key[1]} is back after {time.monotonic() - since:.0f} s")
        return result


def attempt(fn: Callable[[], object]) -> bool:
    """Run ``fn`` (a clean-up write after a fault); False when it failed on an unavailable service,
    whose error it swallows. Any other error is raised."""
    try:
        fn()
    except Exception as exc:
        if unavailable(exc) is None:
            raise
        return False
    return True


def report(exc: BaseException) -> None:
    """Print on stderr what ended a command: the one line of an unavailable service, else the masked
    traceback (chained exceptions included)."""
    lost = unavailable(exc)
    if lost is not None:
        sys.stderr.write(f"error: {lost}\n")
    else:
        sys.stderr.write(mask_text("".join(traceback.format_exception(exc))))
    sys.stderr.flush()
