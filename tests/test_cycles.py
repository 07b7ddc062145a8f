"""The shared cycle type and its acceleration rule."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.cycles import Cycle, accel_from_speed


def test_forward_difference_and_last_zero() -> None:
    a = accel_from_speed([0.0, 1.0, 3.0, 3.0])
    np.testing.assert_allclose(a, [1.0, 2.0, 0.0, 0.0])


def test_distance_trapezoid() -> None:
    c = Cycle.from_speed("x", [0.0, 2.0, 2.0, 0.0])
    assert c.distance_m == pytest.approx(1.0 + 2.0 + 1.0)
    assert c.duration_s == 4


def test_rejects_negative_and_shape() -> None:
    with pytest.raises(ValueError, match=r"cycle 'x': negative speed -1\.0 m/s at t=1 s"):
        Cycle.from_speed("x", [0.0, -1.0])
    with pytest.raises(ValueError, match="equal length"):
        Cycle("y", np.zeros(3), np.zeros(4))


def test_arrays_are_read_only() -> None:
    c = Cycle.from_speed("x", [0.0, 1.0])
    with pytest.raises(ValueError):
        c.speed_m_per_s[0] = 5.0
