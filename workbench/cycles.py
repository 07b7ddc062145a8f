"""The driving-cycle value type shared by the data layer, the env, the baselines and the agents.

A cycle is a 1 Hz speed trace. Acceleration follows one rule everywhere (:func:`accel_from_speed`):
the forward difference ``a[k] = v[k+1] - v[k]`` over the 1 s step, and 0 at the last sample, so that
``v[k] + a[k]`` is the next speed and the kinetic-energy change of step ``k`` is exact when the model
uses the step's mean speed.

The fixed state bounds of eq. (8) live here too, in one place: the ingest counts and clips cycles to
them (:mod:`workbench.data.cleaning`) and the env normalises its observation by them
(:mod:`workbench.envs._kernel`).
"""

from __future__ import annotations

import dataclasses
import hashlib

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

DT_S = 1.0  # the paper's 1 s time step
SPEED_MAX_M_PER_S = 45.0  # eq. (8): v in [0, 45] m/s
ACCEL_MAX_M_PER_S2 = 5.0  # eq. (8): a in [-5, 5] m/s2


def accel_from_speed(speed_m_per_s: npt.ArrayLike) -> FloatArray:
    """Forward-difference acceleration in m/s2 of a 1 Hz speed trace; the last sample gets 0."""
    v = np.asarray(speed_m_per_s, dtype=np.float64)
    a = np.zeros_like(v)
    if v.size > 1:
        a[:-1] = np.diff(v) / DT_S
    return a


@dataclasses.dataclass(frozen=True, eq=False)
class Cycle:
    """One driving cycle at 1 Hz: speed and acceleration arrays of equal length (read-only)."""

    cycle_id: str
    speed_m_per_s: FloatArray
    accel_m_per_s2: FloatArray

    def __post_init__(self) -> None:
        v = np.asarray(self.speed_m_per_s, dtype=np.float64)
        a = np.asarray(self.accel_m_per_s2, dtype=np.float64)
        if v.ndim != 1 or v.shape != a.shape or v.size < 2:
            raise ValueError(
                f"cycle {self.cycle_id!r}: speed and acceleration must be 1-D arrays of equal length >= 2, "
                f"got shapes {v.shape} and {a.shape}"
            )
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(a))):
            raise ValueError(f"cycle {self.cycle_id!r}: speed and acceleration must be finite")
        if np.any(v < 0):
            bad = int(np.argmax(v < 0))
            raise ValueError(f"cycle {self.cycle_id!r}: negative speed {float(v[bad])!r} m/s at t={bad} s")
        v.setflags(write=False)
        a.setflags(write=False)
        object.__setattr__(self, "speed_m_per_s", v)
        object.__setattr__(self, "accel_m_per_s2", a)

    @classmethod
    def from_speed(cls, cycle_id: str, speed_m_per_s: npt.ArrayLike) -> Cycle:
        """Build a cycle from a 1 Hz speed trace, acceleration by :func:`accel_from_speed`."""
        v = np.asarray(speed_m_per_s, dtype=np.float64)
        return cls(cycle_id, v, accel_from_speed(v))

    @property
    def duration_s(self) -> int:
        """Number of 1 s steps (samples)."""
        return int(self.speed_m_per_s.size)

    @property
    def distance_m(self) -> float:
        """Distance driven, by the trapezoid rule over the 1 s samples."""
        v = self.speed_m_per_s
        return float(np.sum(0.5 * (v[1:] + v[:-1])) * DT_S)

    def content_hash(self) -> str:
        """Short sha256 of the id and both arrays, for provenance."""
        h = hashlib.sha256(self.cycle_id.encode())
        h.update(self.speed_m_per_s.tobytes())
        h.update(self.accel_m_per_s2.tobytes())
        return h.hexdigest()[:16]
