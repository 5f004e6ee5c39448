"""The truth's noise ceiling: known answers at both ends, the full-count correction against
simulated second measurements, and where it is shown."""

from __future__ import annotations

import numpy as np
import pytest

from wpe.evaluation.agreement import agreement, format_table
from wpe.evaluation.ceiling import noise_ceiling, rollout_ceiling
from wpe.evaluation.metrics import all_metrics


def test_a_truth_without_noise_is_its_own_perfect_match():
    # Every episode of a cell scores the same: both halves equal the cell's value exactly.
    values = np.array([[0.1, 0.4, 0.5, 0.9], [0.3, 0.2, 0.8, 0.6]])
    cells = [[np.full(6, v) for v in row] for row in values]
    per_task, pooled = noise_ceiling(cells, n_splits=20, n_boot=50)
    for metrics in (*per_task, pooled):
        for m in ("pearson", "spearman", "kendall"):
            assert (metrics[m].value, metrics[m].low, metrics[m].high) == pytest.approx((1, 1, 1))
        for m in ("mmrv", "regret@1", "mae", "nmae", "bias"):
            assert metrics[m].value == pytest.approx(0)


def test_a_truth_that_is_all_noise_agrees_with_nothing():
    # Every cell has the same success probability: the halves are independent.
    rng = np.random.default_rng(1)
    cells = [[(rng.random(40) < 0.5).astype(float) for _ in range(20)] for _ in range(3)]
    _, pooled = noise_ceiling(cells, n_splits=100, n_boot=300)
    for m in ("pearson", "spearman", "kendall"):
        assert abs(pooled[m].value) < 0.1
        assert pooled[m].low < 0 < pooled[m].high
    assert abs(pooled["bias"].value) < 0.02


def test_full_count_correction_matches_a_second_measurement():
    # The ceiling from one truth of n episodes per cell, against the agreement of two independent
    # truths of n episodes each (what a perfect world model with n rollouts would get).
    rng = np.random.default_rng(0)
    n, reps = 8, 30
    got, want, _, _ = _against_simulated(
        rng, reps, n, (n, n), lambda cells, rep: noise_ceiling(cells, n_splits=50, n_boot=2, seed=rep)
    )
    assert np.mean(got["pearson"]) == pytest.approx(np.mean(want["pearson"]), abs=0.03)
    assert np.mean(got["spearman"]) == pytest.approx(np.mean(want["spearman"]), abs=0.03)
    assert np.mean(got["mae"]) == pytest.approx(np.mean(want["mae"]), rel=0.12)
    # Uncorrected, the halves' correlation is the reliability of half the episodes: clearly lower.
    half = [
        all_metrics(*_halves_once(rng, rng.beta(0.7, 0.7, size=(TASKS, POLICIES)), n))[1]["pearson"][0]
        for _ in range(reps)
    ]
    assert np.mean(half) < np.mean(want["pearson"]) - 0.05


TASKS, POLICIES = 5, 7


def _against_simulated(rng, reps: int, n: int, sizes: tuple[int, int], ceiling):
    """Per metric, over ``reps`` sets of random true rates (TASKS x POLICIES cells): the pooled
    value of ``ceiling(cells, rep)`` from a truth of n episodes per cell, and the agreement of two
    independent measurements of ``sizes`` episodes per cell. Also the last set's cells and ceiling."""
    got: dict[str, list[float]] = {}
    want: dict[str, list[float]] = {}
    for rep in range(reps):
        p = rng.beta(0.7, 0.7, size=(TASKS, POLICIES))
        cells = [[(rng.random(n) < p[i, j]).astype(float) for j in range(POLICIES)] for i in range(TASKS)]
        _, pooled = ceiling(cells, rep)
        first, second = ((rng.random((1, TASKS, POLICIES, s)) < p[None, ..., None]).mean(-1) for s in sizes)
        _, reference, _ = all_metrics(first, second)
        for m in pooled:
            got.setdefault(m, []).append(pooled[m].value)
            want.setdefault(m, []).append(reference[m][0])
    return got, want, cells, pooled


def _halves_once(rng, p: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    x = rng.random((*p.shape, n)) < p[..., None]
    return x[None, ..., : n // 2].mean(-1), x[None, ..., n // 2 :].mean(-1)


def test_halves_that_disagree_are_not_corrected():
    # One success and one failure per cell: each split's halves are complements, correlation -1,
    # which Spearman-Brown would send to -infinity; a negative reliability is kept as it is.
    cells = [[np.array([1.0, 0.0]) for _ in range(6)] for _ in range(2)]
    per_task, pooled = noise_ceiling(cells, n_splits=50, n_boot=50)
    assert pooled["pearson"].value == pytest.approx(-1) and pooled["spearman"].value == pytest.approx(-1)
    assert per_task[0]["kendall"].value == pytest.approx(-1)
    for metrics in (*per_task, pooled):  # intervals stay within each metric's range
        assert all(-1 <= metrics[m].low <= metrics[m].high <= 1 for m in ("pearson", "spearman", "kendall"))
        assert all(metrics[m].low >= 0 for m in ("mae", "nmae", "mmrv", "regret@1"))


def test_cells_of_one_episode_have_no_ceiling():
    per_task, pooled = noise_ceiling([[np.ones(1), np.zeros(3)]])
    assert np.isnan(pooled["spearman"].value) and np.isnan(per_task[0]["mae"].value)


def test_agreement_shows_the_ceiling_beside_every_metric():
    rng = np.random.default_rng(2)
    true = {(f"p{j}", t): list((rng.random(8) < j / 5).astype(float)) for j in range(6) for t in ("push", "reach")}
    wpe = {k: list((rng.random(4) < 0.5).astype(float)) for k in true}
    r = agreement(wpe, true, n_boot=100)
    cells = [[np.asarray(true[p, t]) for p in r.policies] for t in r.tasks]
    per_task, pooled = noise_ceiling(cells, n_boot=100)
    assert r.ceiling == pooled and r.ceiling_per_task == dict(zip(r.tasks, per_task))
    table = format_table(r)
    assert table.count("↳ truth ceiling") == 3  # two tasks and pooled
    assert r.to_dict()["ceiling"]["spearman"]["value"] == pytest.approx(pooled["spearman"].value)
    # and what a perfect model with the WPE's 4 rollouts per cell would score
    _, at_four = rollout_ceiling(cells, [[4] * len(r.policies) for _ in r.tasks])
    assert r.rollout_ceiling == at_four and r.rollouts() == "4"
    assert table.count("↳ perfect model, 4 rollouts") == 3
    assert r.to_dict()["rollout_ceiling"]["mae"]["value"] == pytest.approx(at_four["mae"].value)


def test_rollout_ceiling_of_a_truth_without_noise_is_perfect():
    values = np.array([[0.1, 0.4, 0.5, 0.9], [0.3, 0.2, 0.8, 0.6]])
    cells = [[np.full(8, v) for v in row] for row in values]
    per_task, pooled = rollout_ceiling(cells, [[2, 3, 4, 1], [4, 4, 4, 4]], n_draws=20)
    for metrics in (*per_task, pooled):
        assert metrics["spearman"].value == pytest.approx(1) and metrics["mae"].value == pytest.approx(0)


def test_rollout_ceiling_matches_a_perfect_model_with_that_many_rollouts():
    # A perfect world model is a second measurement of each cell with k episodes; against the
    # other n - k true episodes it scores what rollout_ceiling estimates from the truth alone.
    rng = np.random.default_rng(3)
    n, k, reps = 24, 4, 30
    got, want, cells, pooled = _against_simulated(
        rng, reps, n, (k, n - k), lambda c, rep: rollout_ceiling(c, [[k] * POLICIES] * TASKS, n_draws=50, seed=rep)
    )
    assert np.mean(got["spearman"]) == pytest.approx(np.mean(want["spearman"]), abs=0.04)
    assert np.mean(got["mae"]) == pytest.approx(np.mean(want["mae"]), rel=0.1)
    assert np.mean(got["mmrv"]) == pytest.approx(np.mean(want["mmrv"]), abs=0.02)
    # Four rollouts per cell are noisier than the 24 of the truth ceiling: a clearly lower bar.
    _, full = noise_ceiling(cells, n_boot=2)
    assert pooled["spearman"].value < full["spearman"].value - 0.03 and pooled["mae"].value > full["mae"].value


def test_rollout_ceiling_needs_twice_the_rollouts_in_true_episodes():
    cells = [[np.ones(8), np.zeros(8)]]
    assert not np.isnan(rollout_ceiling(cells, [[4, 4]])[1]["mae"].value)
    for ks in ([[5, 4]], [[0, 4]]):
        assert np.isnan(rollout_ceiling(cells, ks)[1]["mae"].value)
