"""The truth's agreement with itself: the best agreement any world model could reach with it.

Two ceilings, for two questions. `noise_ceiling`: what a perfect world model with as many
rollouts per cell as the truth would score. `rollout_ceiling`: what a perfect world model with
the rollouts the world model actually ran would score, which at a few rollouts per cell is far
lower, because its own values then carry binomial noise of their own.

A perfect world model with as many rollouts per cell as the truth is, statistically, a second
measurement of the truth; its expected agreement with the truth is this noise ceiling. It is
estimated by splitting each (policy, task) cell's true episodes at random into two halves of
m = floor(n/2) (one episode left out when n is odd), computing every metric of
`wpe.evaluation.metrics` between the halves' values, averaging over splits, and correcting
from half to full count:

* Pearson and Spearman: Spearman-Brown, r_full = 2 r / (1 + r) (the halves' correlation is the
  reliability of a half; exact for Pearson under classical test theory, the usual approximation
  for ranks). A negative split-half correlation (halves agreeing less than chance, where noise
  swamps the differences between policies) has no reliability to correct and is kept as it is.
* Kendall: the same through Greiner's relation r = sin(pi tau / 2) and back.
* MAE, normalised MAE, bias: times 1/sqrt(2), since the difference of two means of 2m episodes
  has 1/sqrt(2) the spread of that of two means of m (exact for the spread; for the mean
  absolute value where differences are near normal).
* MMRV and regret@1 have no such correction: they are the halves' values, a ceiling for a truth
  of m episodes per cell, so lower (worse) than the full-count ceiling.

The interval is a bootstrap over episodes: each replicate draws both halves of every cell with
replacement from its episodes. Resampled halves vary around the cell means, which already
carry noise, so the replicates lean towards agreement; the percentile interval is shifted by
that lean (replicate mean minus the split-half value), a first-order bias correction, and kept
within the metric's range.

`rollout_ceiling` needs no correction: each draw takes k of a cell's n true episodes (k the
world model's rollouts in that cell) as the perfect model's and the other n - k as the truth,
and computes every metric at those counts; the value is the mean over draws and the range the
central `confidence` share of the draws: how far one perfect model's score spreads, not an
interval of the mean. The truth of a draw is n - k episodes, not n, which makes it a little
pessimistic; it needs k <= n / 2 in every cell (NaN otherwise: then the truth, not the model's
rollouts, is what limits agreement, and `noise_ceiling` says how far).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np

from wpe.evaluation.metrics import METRICS, Estimate, all_metrics, interval

UNCORRECTED = ("mmrv", "regret@1")  # reported at half count
_CORRELATIONS = ("pearson", "spearman", "kendall")


def _spearman_brown(r: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(r >= 0, 2 * r / (1 + r), r)


def _to_full_count(metric: str, value: np.ndarray) -> np.ndarray:
    if metric in ("pearson", "spearman"):
        return _spearman_brown(value)
    if metric == "kendall":
        return 2 / np.pi * np.arcsin(_spearman_brown(np.sin(np.pi * value / 2)))
    if metric in ("mae", "nmae", "bias"):
        return value / np.sqrt(2)
    return value


def _parts(cells: Sequence[Sequence], pick) -> tuple[np.ndarray, np.ndarray]:
    """Both parts' means, (B, T, P) each: ``pick(cell)`` gives a cell's (B, L) episode picks and
    the count s of them that make the first part (the rest make the second)."""
    a, b = [], []
    for row in cells:
        picks = [pick(x) for x in row]
        a.append(np.stack([p[:, :s].mean(1) for p, s in picks], -1))
        b.append(np.stack([p[:, s:].mean(1) for p, s in picks], -1))
    return np.stack(a, 1), np.stack(b, 1)


def _permutations(rng: np.random.Generator, x: np.ndarray, draws: int) -> np.ndarray:
    """(draws, len(x)): the episodes of x in a fresh random order per draw."""
    return x[np.argsort(rng.random((draws, len(x))), axis=1)]


def _half_count_metrics(a: np.ndarray, b: np.ndarray) -> tuple[list[dict], dict]:
    """Every metric between the halves, per task and pooled, (B,) each."""
    per_task, pooled, _ = all_metrics(a, b)
    return per_task, pooled


def noise_ceiling(
    cells: Sequence[Sequence[np.ndarray]],
    n_splits: int = 200,
    n_boot: int = 1000,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[list[dict[str, Estimate]], dict[str, Estimate]]:
    """Per task and pooled ceiling of every metric, from the true episodes of each cell
    (``cells[task][policy]``, valid outcomes). NaN where a cell has fewer than 2 episodes."""
    if any(len(x) < 2 for row in cells for x in row):
        nan = Estimate(float("nan"), float("nan"), float("nan"))
        return [dict.fromkeys(METRICS, nan) for _ in cells], dict.fromkeys(METRICS, nan)
    rng = np.random.default_rng(seed)

    def split(x: np.ndarray) -> tuple[np.ndarray, int]:  # without replacement: a split of the episodes
        m = len(x) // 2
        return _permutations(rng, x, n_splits)[:, : 2 * m], m

    def resample(x: np.ndarray) -> tuple[np.ndarray, int]:  # with replacement: the bootstrap
        m = len(x) // 2
        return x[rng.integers(0, len(x), size=(n_boot, 2 * m))], m

    point = _half_count_metrics(*_parts(cells, split))
    boot = _half_count_metrics(*_parts(cells, resample))

    def estimate(metric: str, v: np.ndarray, b: np.ndarray) -> Estimate:
        # Averaged over splits first, then corrected: the correction is not linear.
        value = float(_to_full_count(metric, np.nanmean(v))) if np.isfinite(v).any() else float("nan")
        b = _to_full_count(metric, b)
        lean = np.nanmean(b) - value if np.isfinite(b).any() else 0.0
        # The shift must not carry replicates past what the metric can be.
        low, high = (-1.0, 1.0) if metric in _CORRELATIONS else (-np.inf if metric == "bias" else 0.0, np.inf)
        return interval(value, np.clip(b - lean, low, high), confidence)

    per_task = [{m: estimate(m, point[0][i][m], boot[0][i][m]) for m in METRICS} for i in range(len(cells))]
    return per_task, {m: estimate(m, point[1][m], boot[1][m]) for m in METRICS}


def rollout_ceiling(
    cells: Sequence[Sequence[np.ndarray]],
    rollouts: Sequence[Sequence[int]],
    n_draws: int = 400,
    confidence: float = 0.95,
    seed: int = 0,
) -> tuple[list[dict[str, Estimate]], dict[str, Estimate]]:
    """Per task and pooled agreement of a perfect world model that ran ``rollouts[task][policy]``
    episodes per cell with the truth ``cells[task][policy]`` (valid outcomes); see the module
    docstring. NaN unless every cell has at least twice as many true episodes as rollouts."""
    if any(not 1 <= k <= len(x) // 2 for row, ks in zip(cells, rollouts, strict=True) for x, k in zip(row, ks)):
        nan = Estimate(float("nan"), float("nan"), float("nan"))
        return [dict.fromkeys(METRICS, nan) for _ in cells], dict.fromkeys(METRICS, nan)
    rng = np.random.default_rng(seed)
    paired = [list(zip(row, ks)) for row, ks in zip(cells, rollouts)]
    per_task, pooled, _ = all_metrics(*_parts(paired, lambda cell: (_permutations(rng, cell[0], n_draws), cell[1])))

    def estimate(draws: np.ndarray) -> Estimate:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # metrics undefined in every draw stay NaN
            return interval(float(np.nanmean(draws)), draws, confidence)

    return [{m: estimate(t[m]) for m in METRICS} for t in per_task], {m: estimate(pooled[m]) for m in METRICS}
