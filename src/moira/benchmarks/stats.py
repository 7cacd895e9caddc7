"""Small statistics helpers for benchmark reports (the paper's tests: Fisher for success, Welch for MSE).

Usage::

    lo, hi = wilson_interval(successes=42, trials=50)
    p = fisher_exact_p(42, 50, 30, 50)                 # two-sided
    p = welch_t_p([0.1, 0.2, 0.15], [0.4, 0.5, 0.3])  # two-sided
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from moira.errors import InputError

__all__ = ["fisher_exact_p", "wilson_interval", "welch_t_p"]


def wilson_interval(successes: int, trials: int, confidence: float = 0.95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion; (0, 1) when there are no trials."""
    if trials < 0 or successes < 0 or successes > trials:
        raise InputError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if not 0 < confidence < 1:
        raise InputError(f"confidence must be in (0, 1), got {confidence}")
    if trials == 0:
        return 0.0, 1.0
    from scipy.stats import norm

    z = float(norm.ppf(0.5 + confidence / 2))
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def fisher_exact_p(s1: int, n1: int, s2: int, n2: int, alternative: str = "two-sided") -> float:
    """Fisher's exact test on two success counts (``s1`` of ``n1`` vs ``s2`` of ``n2``)."""
    for s, n in ((s1, n1), (s2, n2)):
        if n < 0 or s < 0 or s > n:
            raise InputError(f"need 0 <= successes <= trials, got {s}/{n}")
    if n1 == 0 or n2 == 0:
        return 1.0
    from scipy.stats import fisher_exact

    return float(fisher_exact([[s1, n1 - s1], [s2, n2 - s2]], alternative=alternative).pvalue)


def welch_t_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Two-sided Welch's t-test p-value; 1.0 when either side has fewer than two values or no variance."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(x) < 2 or len(y) < 2:
        return 1.0
    if np.var(x) == 0 and np.var(y) == 0:
        return 1.0 if np.mean(x) == np.mean(y) else 0.0
    from scipy.stats import ttest_ind

    return float(ttest_ind(x, y, equal_var=False).pvalue)
