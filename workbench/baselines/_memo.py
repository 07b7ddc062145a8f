"""An in-process memo of the DP's per-cycle tables, bounded in bytes.

Why: the yardstick solves one DP per rollout (at that rollout's final SOC), so a board solves the same
cycle many times over; the action table of a cycle and the exact tables of its non-nominal SOC nodes
(about 40 % of a solve) do not depend on the terminal bound. They are kept here, least recently used
dropped first beyond :data:`MAX_BYTES`, and returned read-only (a caller that writes into one raises
instead of changing a later solve).
"""

from __future__ import annotations

import collections
import dataclasses
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

import numpy as np

V = TypeVar("V")
MAX_BYTES = 1 << 30  # per process; the board's 16 cycles take about 0.6 GiB


def _arrays(value: object, seen: set[int]) -> list[np.ndarray[Any, Any]]:
    """The numpy arrays ``value`` holds: itself, in tuples, or in dataclass fields (each object once)."""
    if id(value) in seen:
        return []
    seen.add(id(value))
    if isinstance(value, np.ndarray):
        return [value]
    if isinstance(value, tuple):
        return [a for v in value for a in _arrays(v, seen)]
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return [a for f in dataclasses.fields(value) for a in _arrays(getattr(value, f.name), seen)]
    return []


def freeze(value: V, skip: tuple[object, ...] = ()) -> tuple[V, int]:
    """``value`` with its arrays made read-only (not those reachable from ``skip``), and their bytes."""
    seen: set[int] = set()
    for other in skip:
        _arrays(other, seen)
    arrays = _arrays(value, seen)
    for a in arrays:
        a.flags.writeable = False
    return value, sum(a.nbytes for a in arrays)


class ByteLru(Generic[V]):
    """``get(key, compute)``: the memoised value of ``key``, computing it on a miss."""

    def __init__(self, max_bytes: int = MAX_BYTES) -> None:
        self.max_bytes = max_bytes
        self._entries: collections.OrderedDict[Hashable, tuple[V, int]] = collections.OrderedDict()
        self.hits = 0
        self.misses = 0

    @property
    def n_bytes(self) -> int:
        return sum(size for _, size in self._entries.values())

    def get(self, key: Hashable, compute: Callable[[], tuple[V, int]]) -> V:
        """The value of ``key``; on a miss ``compute()`` gives (value, its bytes), kept unless larger
        than the whole budget."""
        if key in self._entries:
            self._entries.move_to_end(key)
            self.hits += 1
            return self._entries[key][0]
        self.misses += 1
        value, size = compute()
        if size <= self.max_bytes:
            self._entries[key] = (value, size)
            while self.n_bytes > self.max_bytes:
                self._entries.popitem(last=False)
        return value

    def clear(self) -> None:
        self._entries.clear()
        self.hits = self.misses = 0
