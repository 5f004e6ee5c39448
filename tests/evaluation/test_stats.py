"""Success-rate estimates: grouped standard error (Appendix C.2), bootstrap intervals, and the
binomial (Clopper-Pearson) intervals of a few outcomes per cell."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.stats

from wpe.evaluation.stats import binomial_interval, bootstrap_interval, effective_count, mean_interval, success_rate


def test_sixteen_episodes_hand_computed():
    # Group means 4/8 = 0.5 and 8/8 = 1: mean 0.75; std (ddof=1) sqrt(0.125); SE over 2 groups 0.25.
    outcomes = [1, 1, 1, 1, 0, 0, 0, 0] + [1] * 8
    est = success_rate(outcomes)
    assert est.mean == pytest.approx(0.75)
    assert est.se == pytest.approx(math.sqrt(0.125) / math.sqrt(2)) == pytest.approx(0.25)
    assert (est.n, est.n_groups, est.remainder, est.n_errors) == (16, 2, 0, 0)
    assert est.low <= est.mean <= est.high


def test_errors_excluded_and_counted():
    outcomes = [1, None, 1, 1, 1, 0, 0, 0, 0] + [1] * 8 + [None]
    est = success_rate(outcomes)
    assert est.n_errors == 2 and est.n == 16
    assert est.mean == pytest.approx(0.75) and est.se == pytest.approx(0.25)


def test_remainder_counts_in_mean_and_scales_se():
    outcomes = [1, 1, 1, 1, 0, 0, 0, 0] + [1] * 8 + [0, 0, 0, 0]  # 20 = 2 groups + 4
    est = success_rate(outcomes)
    assert est.mean == pytest.approx(12 / 20)
    assert (est.n_groups, est.remainder) == (2, 4)
    assert est.se == pytest.approx(math.sqrt(0.125) * math.sqrt(8 / 20))


def test_fewer_than_two_groups_falls_back_to_episode_se():
    est = success_rate([1, 0, 1, 1, 0])
    x = np.array([1, 0, 1, 1, 0], float)
    assert est.n_groups == 0 and est.se == pytest.approx(x.std(ddof=1) / math.sqrt(5))
    assert math.isnan(success_rate([1]).se)
    empty = success_rate([None, None])
    assert empty.n == 0 and empty.n_errors == 2 and math.isnan(empty.mean) and math.isnan(empty.low)


def test_bootstrap_interval_covers_and_is_seeded():
    rng = np.random.default_rng(1)
    covered = 0
    for _ in range(100):
        x = (rng.random(64) < 0.3).astype(float)
        low, high = bootstrap_interval(x, n_boot=500, seed=int(rng.integers(1 << 30)))
        covered += low <= 0.3 <= high
    assert covered >= 85  # nominal 95%
    x = (rng.random(40) < 0.5).astype(float)
    assert bootstrap_interval(x, seed=3) == bootstrap_interval(x, seed=3)
    assert success_rate(x, seed=3) == success_rate(x, seed=3)


# Known answers worked out by hand. Per-episode SE of k successes in n: the squared deviations sum
# to k(n-k)/n, so std(ddof=1)^2 = k(n-k)/(n(n-1)) and SE = sqrt(k(n-k)/(n^2(n-1))).
@pytest.mark.parametrize(
    "outcomes, mean, se, groups",
    [
        # n = 8: one full group, no spread between groups: per-episode SE, sqrt(3*5 / (64*7)).
        ([1, 1, 1, 0, 0, 0, 0, 0], 3 / 8, math.sqrt(15 / 448), 1),
        # n = 9: one group and one over: per-episode, sqrt(4*5 / (81*8)) = sqrt(5/162).
        ([1, 0, 1, 1, 0, 0, 0, 0, 1], 4 / 9, math.sqrt(5 / 162), 1),
        # n = 15: still one full group: per-episode, sqrt(6*9 / (225*14)) = sqrt(3/175).
        ([1, 1, 0, 0, 0, 0, 0, 0] + [1, 1, 1, 1, 0, 0, 0], 6 / 15, math.sqrt(3 / 175), 1),
        # n = 16: group means 2/8 and 5/8 (consecutive episodes, not every other one): std of the
        # two is (3/8)/sqrt(2); SE = std/sqrt(2) = 3/16. The per-episode SE would be sqrt(7*9/(256*15)).
        ([1, 1, 0, 0, 0, 0, 0, 0] + [1, 1, 1, 1, 1, 0, 0, 0], 7 / 16, 3 / 16, 2),
        # n = 24: group means 1/8, 4/8, 7/8: deviations -3/8, 0, 3/8, std 3/8, SE (3/8)/sqrt(3).
        ([1] + [0] * 7 + [1, 1, 1, 1, 0, 0, 0, 0] + [1] * 7 + [0], 12 / 24, math.sqrt(3) / 8, 3),
        # n = 17: the 16 above plus one: std (3/8)/sqrt(2) scaled by sqrt(8/17).
        (
            [1, 1, 0, 0, 0, 0, 0, 0] + [1, 1, 1, 1, 1, 0, 0, 0] + [1],
            8 / 17,
            3 / 8 / math.sqrt(2) * math.sqrt(8 / 17),
            2,
        ),
    ],
    ids=["n8", "n9", "n15", "n16", "n24", "n17"],
)
def test_se_known_answers_around_the_group_boundaries(outcomes, mean, se, groups):
    est = success_rate(outcomes, n_boot=10)
    assert est.n == len(outcomes) and est.n_groups == groups and est.remainder == len(outcomes) - 8 * groups
    assert est.mean == pytest.approx(mean, rel=1e-12)
    assert math.isfinite(est.se) and est.se == pytest.approx(se, rel=1e-12)


# Ten episodes, five successes: a bootstrap mean is Binomial(10, 1/2) / 10. Its 2.5% and 97.5%
# quantiles are 2/10 and 8/10 (P(X <= 1) = 11/1024 and P(X <= 2) = 56/1024 straddle 0.025 far
# apart, some 13 standard errors of 20,000 resamples); its 25% and 75% ones 4/10 and 6/10.
# At 99.75% the interval would be [1/10 or 0, 9/10 or 1].
@pytest.mark.parametrize("confidence, low, high", [(0.95, 0.2, 0.8), (0.5, 0.4, 0.6)])
@pytest.mark.parametrize("seed", [0, 1])
def test_bootstrap_interval_is_at_the_confidence_asked(confidence, low, high, seed):
    tail = (1 - confidence) / 2
    assert scipy.stats.binom.ppf([tail, 1 - tail], 10, 0.5).tolist() == [10 * low, 10 * high]
    x = np.array([1.0] * 5 + [0.0] * 5)
    assert bootstrap_interval(x, n_boot=20_000, confidence=confidence, seed=seed) == pytest.approx((low, high))
    est = success_rate(x, n_boot=20_000, confidence=confidence, seed=seed)
    assert (est.low, est.high, est.confidence) == (pytest.approx(low), pytest.approx(high), confidence)


def test_bootstrap_interval_is_the_percentiles_of_its_resamples():
    # The same seeded resamples, their percentiles taken here: an interval at another level differs.
    x = np.random.default_rng(5).random(30)
    rng = np.random.default_rng(7)
    means = x[rng.integers(0, len(x), size=(4000, len(x)))].mean(axis=1)
    for confidence in (0.95, 0.8):
        want = np.percentile(means, [50 * (1 - confidence), 100 - 50 * (1 - confidence)])
        got = bootstrap_interval(x, n_boot=4000, confidence=confidence, seed=7)
        assert got == pytest.approx(tuple(want), rel=1e-12)


@pytest.mark.parametrize("k, n", [(0, 2), (1, 2), (2, 2), (0, 4), (3, 4), (5, 8), (0, 10), (7, 10), (12, 37)])
@pytest.mark.parametrize("confidence", [0.95, 0.8])
def test_binomial_interval_is_clopper_pearson(k, n, confidence):
    want = scipy.stats.binomtest(k, n).proportion_ci(confidence, method="exact")
    assert binomial_interval(k / n, n, confidence) == pytest.approx((want.low, want.high), abs=1e-9)


def test_binomial_interval_known_answers():
    # No successes in n: [0, 1 - (a/2)^(1/n)]; all n: [(a/2)^(1/n), 1]. 0 of 2: 1 - sqrt(0.025) = 0.8419.
    # 1 of 2 (symmetric): the lower bound solves 1 - (1 - p)^2 = 0.025, p = 1 - sqrt(0.975) = 0.01258.
    assert binomial_interval(0.0, 2) == pytest.approx((0.0, 1 - math.sqrt(0.025)))
    assert binomial_interval(1.0, 2) == pytest.approx((math.sqrt(0.025), 1.0))
    assert binomial_interval(0.5, 2) == pytest.approx((1 - math.sqrt(0.975), math.sqrt(0.975)))
    assert binomial_interval(0.0, 10)[1] == pytest.approx(0.3084971)  # the rule of three's exact value
    # Not whole (an effective count): the beta quantiles at x = mean * n; none; out of [0, 1]: clipped.
    assert binomial_interval(0.3, 2.5) == pytest.approx(
        (scipy.stats.beta.ppf(0.025, 0.75, 2.75), scipy.stats.beta.ppf(0.975, 1.75, 1.75))
    )
    assert binomial_interval(0.4, 0) == (0.0, 1.0) and binomial_interval(-0.1, 3) == binomial_interval(0.0, 3)
    assert all(math.isnan(b) for b in binomial_interval(float("nan"), 3))


def test_cells_pool_at_their_effective_count():
    assert effective_count([4, 4, 4]) == 12 and effective_count([2, 4]) == pytest.approx(4 / (1 / 2 + 1 / 4))
    # Cells of one size: the exact interval of the summed successes (1 + 2 + 0 of 3 * 4).
    cells = [[1, 0, 0, 0], [1, 1, 0, 0], [0, 0, 0, 0]]
    want = scipy.stats.binomtest(3, 12).proportion_ci(method="exact")
    assert mean_interval(cells) == pytest.approx((0.25, want.low, want.high))
    # Of unequal sizes: the mean of the cells' rates, at their effective count.
    value, low, high = mean_interval([[1, 0], [1, 1, 1, 0]])
    assert value == pytest.approx((0.5 + 0.75) / 2) and (low, high) == binomial_interval(value, 16 / 3)


def test_binomial_intervals_cover_at_two_to_eight_outcomes():
    # Seeded draws over rates from 0 to 1: each cell's interval, and a policy's (the mean over 5
    # cells of neighbouring rates), cover the rate at least as often as stated. The normal interval
    # of the same draws, which two agreeing outcomes shrink to a point, does not.
    rng = np.random.default_rng(0)
    rates = np.linspace(0, 1, 11)
    z = scipy.stats.norm.ppf(0.975)
    for n in (2, 4, 8):
        cell, normal, policy = [], [], []
        for draw in (rng.random((200, len(rates), n)) < rates[:, None]).astype(float):
            for rate, x in zip(rates, draw):
                mean, low, high = mean_interval([x])
                cell.append(low <= rate <= high)
                se = x.std(ddof=1) / math.sqrt(n)
                normal.append(mean - z * se <= rate <= mean + z * se)
            for i in range(len(rates) - 4):
                _, low, high = mean_interval(draw[i : i + 5])
                policy.append(low <= rates[i : i + 5].mean() <= high)
        assert np.mean(cell) >= 0.95 and np.mean(policy) >= 0.95, n
        assert np.mean(normal) < 0.9, n
