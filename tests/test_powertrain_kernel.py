"""The compiled kernel's building blocks against numpy (exact equality, not a tolerance)."""

from __future__ import annotations

import numpy as np
import pytest

from workbench.powertrain import kernel as kn
from workbench.powertrain import load_powertrain

PAPER = load_powertrain("paper")
TABLES = kn.kernel_tables(PAPER)


def _interp_all(
    x: np.ndarray, xp: np.ndarray, fp: np.ndarray, starts: np.ndarray, scale: float
) -> np.ndarray:
    slopes = np.zeros(xp.size)
    slopes[:-1] = (fp[1:] - fp[:-1]) / (xp[1:] - xp[:-1])
    return np.array([kn.interp_at(kn.locate(v, xp, starts, scale), v, xp, fp, slopes) for v in x])


@pytest.mark.parametrize(
    ("x_row", "f_row", "scale_at"),
    [
        (kn.OOL_TORQUE, kn.OOL_SPEED, kn.S_OOL_T_SCALE),
        (kn.OOL_TORQUE, kn.OOL_FUEL, kn.S_OOL_T_SCALE),
        (kn.OOL_POWER, kn.OOL_TORQUE, kn.S_OOL_P_SCALE),
    ],
)
def test_interp_equals_numpy_on_the_ool_tables(x_row: int, f_row: int, scale_at: int) -> None:
    xp, fp = TABLES.ool[x_row], TABLES.ool[f_row]
    rng = np.random.default_rng(0)
    x = np.concatenate(
        [
            rng.uniform(xp[0] - 5.0, xp[-1] + 5.0, 3000),
            xp,  # every node exactly
            np.nextafter(xp, np.inf),
            np.nextafter(xp, -np.inf),
            [np.nan, -np.inf, np.inf],
        ]
    )
    starts = kn.bucket_index(xp)
    ours = _interp_all(x, xp, fp, starts, float(TABLES.scalars[scale_at]))
    np.testing.assert_array_equal(ours, np.interp(x, xp, fp))


def test_locate_is_exact_whatever_the_bucket_index() -> None:
    """The bucket index only sets where the walk starts: a wrong or useless index gives the same node."""
    xp = TABLES.mg1[kn.MG1_SPEED_ROW]
    x = np.random.default_rng(1).uniform(xp[0], xp[-1], 500)
    scale = float(TABLES.scalars[kn.S_MG1_SCALE])
    truth = np.searchsorted(xp, x, side="right") - 1
    for starts in (
        kn.bucket_index(xp),
        np.zeros(7, dtype=np.int64),
        np.full(400, xp.size - 1, dtype=np.int64),
    ):
        got = np.array([kn.locate(v, xp, starts, scale) for v in x])
        np.testing.assert_array_equal(got, truth)
