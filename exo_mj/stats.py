"""Small statistics for paired simulation studies: t-intervals on log ratios, binomial intervals,
rank correlations.

Paired ratios.  Two controllers run on the same seeds (same human motion, same sensor noise)
give per-seed indices a_i and b_i.  The ratio a/b is multiplicative and positive, so the
interval is a Student-t interval on the per-seed log ratios d_i = ln(a_i/b_i)::

    d̄ ± t_(0.975, n−1) · s_d/√n,    reported as exp(d̄) and [exp(lo), exp(hi)]

i.e. the geometric-mean ratio and its 95 % interval.  Pairing removes the seed-to-seed spread
that both share (a faster human raises every row's force); the difference of two rows is
called significant only if this interval excludes a ratio of 1 (a log difference of 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from scipy import stats as _st


class PairedRatio(NamedTuple):
    """Geometric-mean ratio of paired positive values and its t-interval (NaN if n < 2)."""

    ratio: float
    lo: float
    hi: float
    n: int

    @property
    def significant(self) -> bool:
        """True if the interval excludes 1 (both bounds on the same side)."""
        return bool(self.n >= 2 and (self.lo > 1.0 or self.hi < 1.0))


def paired_log_ratio(a: Sequence[float], b: Sequence[float], confidence: float = 0.95) -> PairedRatio:
    """exp(mean ln(a_i/b_i)) with a Student-t interval over the pairs (module docstring).

    Pairs with a non-finite or non-positive member are dropped.  One pair gives its ratio and
    a NaN interval; none gives NaN throughout.
    """
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if x.shape != y.shape:
        raise ValueError(f"paired samples need equal lengths, got {x.size} and {y.size}")
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    d = np.log(x[ok] / y[ok])
    n = int(d.size)
    if n == 0:
        return PairedRatio(math.nan, math.nan, math.nan, 0)
    mean = float(np.mean(d))
    if n == 1:
        return PairedRatio(math.exp(mean), math.nan, math.nan, 1)
    half = float(_st.t.ppf(0.5 + confidence / 2, n - 1)) * float(np.std(d, ddof=1)) / math.sqrt(n)
    return PairedRatio(math.exp(mean), math.exp(mean - half), math.exp(mean + half), n)


def mean_sd(values: Sequence[float]) -> tuple[float, float, int]:
    """Mean, sample standard deviation (ddof 1; NaN for one value) and count of the finite values."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return math.nan, math.nan, 0
    return float(np.mean(v)), float(np.std(v, ddof=1)) if v.size > 1 else math.nan, int(v.size)


def binomial_interval(successes: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a proportion (scipy.stats.binomtest), (NaN, NaN) for n = 0.

    Wilson rather than Clopper-Pearson: its coverage is close to nominal at the small n of a
    simulation study without Clopper-Pearson's systematic over-coverage, and it stays inside
    [0, 1] at 0 and n successes.
    """
    if n <= 0:
        return math.nan, math.nan
    ci = _st.binomtest(int(successes), int(n)).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def spearman(x: Sequence[float], y: Sequence[float]) -> float:
    """Spearman rank correlation of the finite pairs (NaN if fewer than 3 or either is constant)."""
    a, b = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size < 3 or np.ptp(a) == 0 or np.ptp(b) == 0:
        return math.nan
    return float(_st.spearmanr(a, b).statistic)
