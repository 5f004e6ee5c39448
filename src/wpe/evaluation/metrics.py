"""Agreement metrics between two sets of per-(policy, task) values, batched over replicates.

Per task, over the policies' values (mean success of their rollouts), ``w`` the estimate and
``t`` the reference:

* ``pearson``, ``spearman``, ``kendall`` (tau-b): scipy.stats correlations.
* ``mmrv``: Mean Maximum Rank Violation (SIMPLER, Li et al. 2024), as in simpler-env's
  ``mean_maximum_rank_violation``: for each policy i, the largest |t_i - t_j| over
  policies j with (w_i > w_j) != (t_i > t_j), averaged over i. Violations are
  weighted by reference values; a tie in ``w`` against a gap in ``t`` counts as a violation.
* ``regret@1``: best reference value minus the reference value of the policy ``w`` ranks first
  (the mean over policies tied for first, i.e. the expected regret of a random tie-break).
* ``mae``: mean |w - t|; ``nmae``: the same divided by the task's range of reference values
  (max - min over policies; Fu et al. 2021), undefined (NaN) when that range is 0.
* ``bias``: mean (w - t).

Pooled: correlations, MAE, normalised MAE and bias over all (policy, task) points (each
point normalised by its own task's range); MMRV and regret@1, which compare policies on
one task, as the mean over tasks. Bias is also reported per policy (mean over tasks).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.stats

METRICS = ("pearson", "spearman", "kendall", "mmrv", "regret@1", "mae", "nmae", "bias")


@dataclass
class Estimate:
    value: float
    low: float
    high: float


def interval(value: float, replicates: np.ndarray, confidence: float) -> Estimate:
    """``value`` with the percentile interval of its bootstrap ``replicates`` (NaNs left out)."""
    tail = 100 * (1 - confidence) / 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN replicates: a NaN interval
        low, high = np.nanpercentile(replicates, [tail, 100 - tail])
    return Estimate(float(value), float(low), float(high))


def correlations(w: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    if w.shape[-1] < 2:
        nan = np.full(w.shape[0], np.nan)
        return {"pearson": nan, "spearman": nan, "kendall": nan}
    with warnings.catch_warnings():  # constant inputs give NaN, which is the honest answer
        warnings.simplefilter("ignore")
        rank = scipy.stats.rankdata
        return {
            "pearson": scipy.stats.pearsonr(w, t, axis=-1).statistic,
            # Spearman's rho is Pearson's r of the (average-tie) ranks, batched here.
            "spearman": scipy.stats.pearsonr(rank(w, axis=-1), rank(t, axis=-1), axis=-1).statistic,
            "kendall": kendall_tau_b(w, t),
        }


def kendall_tau_b(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Kendall's tau-b over the last axis, batched over the others (scipy.stats.kendalltau
    loops over them in Python, which dominated bootstraps of thousands of replicates)."""
    sw = np.sign(w[..., :, None] - w[..., None, :])
    st = np.sign(t[..., :, None] - t[..., None, :])
    # Each pair appears twice in the matrices; the factors of 2 cancel.
    concordance = (sw * st).sum(axis=(-2, -1))
    untied = np.count_nonzero(sw, axis=(-2, -1)) * np.count_nonzero(st, axis=(-2, -1))
    with np.errstate(divide="ignore", invalid="ignore"):
        return concordance / np.sqrt(untied)


def mmrv(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Mean Maximum Rank Violation over the last axis (see the module docstring)."""
    flipped = (w[..., :, None] > w[..., None, :]) != (t[..., :, None] > t[..., None, :])
    return (np.abs(t[..., :, None] - t[..., None, :]) * flipped).max(axis=-1).mean(axis=-1)


def regret_at_1(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    top = w == w.max(axis=-1, keepdims=True)
    return t.max(axis=-1) - (t * top).sum(axis=-1) / top.sum(axis=-1)


def task_metrics(w: np.ndarray, t: np.ndarray) -> dict[str, np.ndarray]:
    span = t.max(axis=-1) - t.min(axis=-1)
    mae = np.abs(w - t).mean(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        nmae = np.where(span > 0, mae / span, np.nan)
    return correlations(w, t) | {
        "mmrv": mmrv(w, t),
        "regret@1": regret_at_1(w, t),
        "mae": mae,
        "nmae": nmae,
        "bias": (w - t).mean(axis=-1),
    }


def all_metrics(w: np.ndarray, t: np.ndarray) -> tuple[list[dict], dict, np.ndarray]:
    """w, t: (B, T, P) -> per-task metric dicts, pooled dict, bias per policy (B, P)."""
    per_task = [task_metrics(w[:, i], t[:, i]) for i in range(w.shape[1])]
    B = w.shape[0]
    pooled = correlations(w.reshape(B, -1), t.reshape(B, -1))
    span = t.max(axis=-1, keepdims=True) - t.min(axis=-1, keepdims=True)
    with warnings.catch_warnings(), np.errstate(divide="ignore", invalid="ignore"):
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices stay NaN
        pooled |= {
            "mmrv": np.nanmean([m["mmrv"] for m in per_task], axis=0),
            "regret@1": np.nanmean([m["regret@1"] for m in per_task], axis=0),
            "mae": np.abs(w - t).mean(axis=(1, 2)),
            "nmae": np.nanmean(np.where(span > 0, np.abs(w - t) / span, np.nan).reshape(B, -1), axis=1),
            "bias": (w - t).mean(axis=(1, 2)),
        }
    return per_task, pooled, (w - t).mean(axis=1)
