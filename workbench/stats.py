"""Statistics over seeds: means with 95 % confidence intervals, two-sample and one-sample comparisons.

The paper reports single runs, so its differences cannot be judged; every study here reports a
mean with a Student-t 95 % interval over seeds and states each of the paper's claims as a one-sided
Welch test at the 5 % level (:func:`greater`), and a learned policy against a deterministic baseline
as a one-sided one-sample t-test (:func:`below`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as _st


@dataclasses.dataclass(frozen=True)
class MeanCI:
    """Mean and two-sided 95 % Student-t confidence interval (NaN bounds for fewer than 2 values)."""

    mean: float
    low: float
    high: float
    n: int


def mean_ci95(values: Sequence[float]) -> MeanCI:
    """Mean and 95 % t-interval of finite ``values`` (NaN/inf are excluded and counted out of ``n``)."""
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    if x.size == 0:
        return MeanCI(math.nan, math.nan, math.nan, 0)
    mean = float(np.mean(x))
    if x.size < 2:
        return MeanCI(mean, math.nan, math.nan, int(x.size))
    half = float(_st.t.ppf(0.975, x.size - 1) * np.std(x, ddof=1) / math.sqrt(x.size))
    return MeanCI(mean, mean - half, mean + half, int(x.size))


@dataclasses.dataclass(frozen=True)
class Comparison:
    """One-sided Welch test that ``a`` is greater than ``b``."""

    claim: str
    mean_a: float
    mean_b: float
    p_value: float
    supported: bool
    n_a: int
    n_b: int

    @property
    def verdict(self) -> str:
        if math.isnan(self.p_value):
            return f"{self.claim}: undecidable (needs >= 2 seeds per group)"
        word = "supported" if self.supported else "not supported"
        return f"{self.claim}: {word} at 95 % (p = {self.p_value:.3g}, n = {self.n_a}/{self.n_b})"


def greater(claim: str, a: Sequence[float], b: Sequence[float], alpha: float = 0.05) -> Comparison:
    """Test ``mean(a) > mean(b)`` with a one-sided Welch t-test at level ``alpha``."""
    xa = np.asarray(a, dtype=np.float64)
    xb = np.asarray(b, dtype=np.float64)
    xa, xb = xa[np.isfinite(xa)], xb[np.isfinite(xb)]
    mean_a = float(np.mean(xa)) if xa.size else math.nan
    mean_b = float(np.mean(xb)) if xb.size else math.nan
    if xa.size < 2 or xb.size < 2:
        return Comparison(claim, mean_a, mean_b, math.nan, False, int(xa.size), int(xb.size))
    if np.std(xa) == 0.0 and np.std(xb) == 0.0:
        p = 0.0 if mean_a > mean_b else 1.0
    else:
        p = float(_st.ttest_ind(xa, xb, equal_var=False, alternative="greater").pvalue)
    return Comparison(claim, mean_a, mean_b, p, p < alpha, int(xa.size), int(xb.size))


def below(claim: str, values: Sequence[float], reference: float, alpha: float = 0.05) -> Comparison:
    """Test ``mean(values) < reference`` with a one-sided one-sample t-test at level ``alpha``.

    For seeds of a learned policy against a deterministic baseline: ``reference`` is one exact value,
    not a sample, so only the seeds' spread enters. ``mean_b`` is ``reference`` and ``n_b`` is 1.
    """
    x = np.asarray(values, dtype=np.float64)
    x = x[np.isfinite(x)]
    mean = float(np.mean(x)) if x.size else math.nan
    if x.size < 2 or not math.isfinite(reference):
        return Comparison(claim, mean, reference, math.nan, False, int(x.size), 1)
    if np.std(x) == 0.0:
        p = 0.0 if mean < reference else 1.0
    else:
        p = float(_st.ttest_1samp(x, reference, alternative="less").pvalue)
    return Comparison(claim, mean, reference, p, p < alpha, int(x.size), 1)
