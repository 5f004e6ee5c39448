"""Success-rate estimates: a policy's value is its expected success over initial states
(Eq. 2 of the paper), estimated by the mean over rollouts.

Standard error follows Appendix C.2: split the rollouts, in episode order, into groups of
8, and take the standard deviation of the group means over sqrt(number of groups). With
n = G*g + r (r left over), every valid episode counts in the mean, the spread comes from
the G full groups, and the SE is scaled to the n episodes actually averaged:
``std(group means, ddof=1) * sqrt(g / n)``, which is exactly std/sqrt(G) when r = 0.
With fewer than two full groups there is no spread between groups to measure, so the SE
falls back to the episode-level ``std(x, ddof=1) / sqrt(n)`` (groups of one).
Errored episodes (None) are left out of everything and counted.

A few binary outcomes need an interval made for small binomial samples: two agreeing rollouts
have sample variance 0, so a normal interval shrinks to a point (at n = 2 per cell it covered
0.75 of cells). `binomial_interval` is the Clopper-Pearson interval, at least its confidence at
every success rate; a mean over cells of unequal size (`mean_interval`) takes it at the cells'
effective count (Korn & Graubard 1998). Pooled over cells of one count it is the exact interval
of the summed successes, conservative for cells of different rates (their sum varies less than a
binomial one).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.stats

GROUP_SIZE = 8


@dataclass
class SuccessEstimate:
    mean: float
    se: float
    low: float  # bootstrap percentile interval
    high: float
    n: int  # valid episodes
    n_errors: int
    n_groups: int  # full groups behind the SE
    remainder: int  # episodes past the last full group
    group_size: int = GROUP_SIZE
    confidence: float = 0.95


def bootstrap_interval(
    x: np.ndarray, n_boot: int = 2000, confidence: float = 0.95, seed: int = 0
) -> tuple[float, float]:
    """Percentile interval of the mean of ``x`` over ``n_boot`` seeded resamples."""
    if len(x) == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, len(x), size=(n_boot, len(x)))].mean(axis=1)
    tail = (1 - confidence) / 2
    low, high = np.quantile(means, [tail, 1 - tail])
    return float(low), float(high)


def success_rate(
    outcomes: Sequence[float | bool | None],
    group_size: int = GROUP_SIZE,
    n_boot: int = 2000,
    confidence: float = 0.95,
    seed: int = 0,
) -> SuccessEstimate:
    """Mean, grouped standard error and bootstrap interval of per-episode outcomes
    (1/0, or scores), in episode order; None marks an errored episode."""
    if group_size < 1 or not 0 < confidence < 1:
        raise ValueError(f"need group_size >= 1 and 0 < confidence < 1, got {group_size}, {confidence}")
    valid = [float(o) for o in outcomes if o is not None]
    x = np.asarray(valid, dtype=np.float64)
    n, n_errors = len(x), len(outcomes) - len(valid)
    groups, remainder = divmod(n, group_size)
    if groups >= 2:
        group_means = x[: groups * group_size].reshape(groups, group_size).mean(axis=1)
        se = float(group_means.std(ddof=1) * np.sqrt(group_size / n))
    else:
        se = float(x.std(ddof=1) / np.sqrt(n)) if n >= 2 else float("nan")
    mean = float(x.mean()) if n else float("nan")
    low, high = bootstrap_interval(x, n_boot, confidence, seed)
    return SuccessEstimate(mean, se, low, high, n, n_errors, groups, remainder, group_size, confidence)


def binomial_interval(mean: float, n: float, confidence: float = 0.95) -> tuple[float, float]:
    """Clopper-Pearson interval of a success rate from ``n`` outcomes of this mean: the beta
    quantiles that invert the binomial tails (`scipy.stats.binomtest(...).proportion_ci` for whole
    counts). ``n`` may be an effective count and the successes ``mean * n`` not whole (Korn &
    Graubard 1998); 0 gives [0, 1]. A mean outside [0, 1] (a corrected estimate) is clipped, as the
    rate it estimates is not."""
    if math.isnan(mean) or math.isnan(n):
        return float("nan"), float("nan")
    x, tail = min(max(mean, 0.0), 1.0) * n, (1 - confidence) / 2
    low = float(scipy.stats.beta.ppf(tail, x, n - x + 1)) if x > 0 else 0.0
    high = float(scipy.stats.beta.ppf(1 - tail, x + 1, n - x)) if x < n else 1.0
    return low, high


def effective_count(counts: Sequence[float]) -> float:
    """The binomial sample size whose mean varies as the mean over cells of these sizes does at a
    common rate: k^2 / sum(1 / n_c) (Kish), the total when the cells are of one size."""
    return len(counts) ** 2 / sum(1 / n for n in counts)


def mean_interval(cells: Sequence[Sequence[float]], confidence: float = 0.95) -> tuple[float, float, float]:
    """The mean over cells of their success rates (each cell's outcomes in [0, 1], at least one)
    and its `binomial_interval` at the cells' `effective_count`."""
    value = float(np.mean([np.mean(c) for c in cells]))
    return value, *binomial_interval(value, effective_count([len(c) for c in cells]), confidence)
