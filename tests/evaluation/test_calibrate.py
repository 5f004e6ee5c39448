"""PPI / PPI++ against known answers (a hand-computed cell, simulated data of known truth and
optimal lambda), cross-policy calibration, and `wpe calibrate` on a real results store."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.stats

from wpe.cli.main import main
from wpe.evaluation.calibrate import CalibrationError, PairedCell, calibrate, cross_policy, paired_cells, ppi, true_only
from wpe.evaluation.stats import binomial_interval
from wpe.evaluation.store import EpisodeKey, EpisodeResult, ResultStore

WM, CLS = "worldmodel:runs/wm", "classifier:reward.safetensors"


def _cell(y: list[float], f_paired: list[float], f_rest: list[float] = ()) -> PairedCell:
    wpe = dict(enumerate([*f_paired, *f_rest]))
    return PairedCell(wpe, dict(enumerate(y)))


def test_hand_computed_cell():
    # y = (1, 0, 1) on seeds 0-2, the world model (1, 0, 0) there and (1, 1, 0) on seeds 3-5.
    # var(y) = 1/3, cov(y, f) = 1/6 on the paired seeds, var(f) = 0.3 over all six; c = 1/3 - 1/6.
    cell = _cell([1, 0, 1], [1, 0, 0], [1, 1, 0])
    p = ppi([cell], lam=1.0)
    assert p.value == pytest.approx(0.5 + 2 / 3 - 1 / 3)
    assert p.se**2 == pytest.approx(1 / 9 - 2 * (1 / 6) * (1 / 6) + (1 / 6) * 0.3)
    tuned = ppi([cell])
    assert tuned.lam == pytest.approx((1 / 6) / 0.3)
    assert tuned.value == pytest.approx(tuned.lam * 0.5 + 2 / 3 - tuned.lam / 3)
    assert tuned.se**2 == pytest.approx(1 / 9 - (1 / 6) * (1 / 6) ** 2 / 0.3)
    assert tuned.rho == pytest.approx((1 / 6) / math.sqrt(1 / 3 * 1 / 3))
    alone = true_only([cell])
    assert (alone.value, alone.se**2) == pytest.approx((2 / 3, 1 / 9))
    assert tuned.ess == pytest.approx((1 / 3) / tuned.se**2)


def test_with_as_many_true_rollouts_as_world_model_ones_it_is_the_true_mean():
    cell = _cell([1, 0, 0, 1, 1], [0, 0, 1, 1, 1])
    for lam in (None, 0.3, 1.0):
        assert ppi([cell], lam).value == pytest.approx(0.6)
        assert ppi([cell], lam).se == pytest.approx(true_only([cell]).se)


def _simulate(rng, n: int, N: int, agree: float, p: float = 0.6) -> PairedCell:
    """Binary truth y ~ B(p); the world model's verdict equals it with probability ``agree``, else
    is an independent B(p) draw: Cov(y, f) = agree * Var(f), so lambda* = agree."""
    y = rng.random(N) < p
    f = np.where(rng.random(N) < agree, y, rng.random(N) < p)
    return PairedCell(dict(enumerate(f[:N].astype(float))), dict(enumerate(y[:n].astype(float))))


def test_intervals_cover_the_truth_and_lambda_is_the_optimal_one():
    rng = np.random.default_rng(0)
    reps, n, N, agree = 2000, 60, 600, 0.7
    cells = [_simulate(rng, n, N, agree) for _ in range(reps)]
    for lam in (None, 1.0):
        est = [ppi([c], lam) for c in cells]
        covered = np.mean([e.low <= 0.6 <= e.high for e in est])
        assert covered >= 0.93, (lam, covered)
        values = np.array([e.value for e in est])
        assert values.mean() == pytest.approx(0.6, abs=0.005)  # unbiased
        assert values.var() == pytest.approx(np.mean([e.se**2 for e in est]), rel=0.12)  # the stated variance
    tuned = [ppi([c]) for c in cells]
    assert np.mean([e.lam for e in tuned]) == pytest.approx(agree, abs=0.03)
    # Var(y)(1 - (1 - n/N) rho^2)/n with rho = agree: 1/(1 - 0.9 * 0.49) = 1.79 times the true rollouts.
    assert np.median([e.ess / n for e in tuned]) == pytest.approx(1 / (1 - 0.9 * agree**2), rel=0.1)
    alone = np.array([true_only([c]).value for c in cells])
    assert np.array([e.value for e in tuned]).var() < 0.7 * alone.var()


def test_a_world_model_that_knows_nothing_costs_nothing():
    rng = np.random.default_rng(1)
    tuned = [ppi([_simulate(rng, 40, 400, agree=0.0)]) for _ in range(300)]
    lams = [e.lam for e in tuned]
    assert np.mean(lams) < 0.1 and min(lams) == 0  # clipped at 0 about half the time
    assert np.median([e.ess / 40 for e in tuned]) == pytest.approx(1, abs=0.05)


def test_lambda_is_clipped_to_one():
    # World-model scores of half the true outcome: Cov / Var(f) = 2, PPI++ stops at PPI.
    y = [1.0, 0.0, 1.0, 1.0, 0.0, 0.0]
    cell = PairedCell({i: v / 2 for i, v in enumerate(y + y)}, dict(enumerate(y)))
    assert ppi([cell]).lam == 1.0 and ppi([cell]).value == pytest.approx(ppi([cell], 1.0).value)


def test_pooled_cells_share_one_lambda_and_add_variances():
    rng = np.random.default_rng(2)
    cells = [_simulate(rng, 20, 200, 0.8, p) for p in (0.2, 0.5, 0.9)]
    pooled = ppi(cells, lam=0.5)
    singles = [ppi([c], lam=0.5) for c in cells]
    assert pooled.value == pytest.approx(np.mean([s.value for s in singles]))
    assert pooled.se**2 == pytest.approx(sum(s.se**2 for s in singles) / 9)
    assert (pooled.n_true, pooled.n_wpe) == (60, 600)


def test_the_true_rollouts_alone_get_the_clopper_pearson_interval():
    # Two agreeing outcomes show no variance (SE 0), yet the rate may be anywhere above sqrt(0.025).
    both = true_only([_cell([1, 1], [0, 1])])
    assert both.se == 0 and (both.low, both.high) == pytest.approx((math.sqrt(0.025), 1.0))
    # Pooled over cells of one size: the interval of the summed successes, 3 of 6.
    cells = [_cell([1, 1], [0, 1]), _cell([0, 1], [1, 1]), _cell([0, 0], [0, 0])]
    want = scipy.stats.binomtest(3, 6).proportion_ci(method="exact")
    pooled = true_only(cells)
    assert (pooled.value, pooled.low, pooled.high) == pytest.approx((0.5, want.low, want.high))
    zero = ppi(cells, lam=0.0)  # the same estimate, and the same interval
    assert (zero.value, zero.low, zero.high) == pytest.approx((0.5, want.low, want.high))


def test_a_corrected_estimate_gets_the_interval_of_its_effective_true_rollouts():
    # The hand-computed cell at lambda 1: variance 0.10556 against Var(y)/n = 1/9 of its true rollouts
    # alone, so it is worth n_eff = 3 * (1/9) / 0.10556 of them; its correction's own variance,
    # c Var(f) - 2 c Cov = 0.05 - 0.0556, is below 0 and widens nothing.
    p = ppi([_cell([1, 0, 1], [1, 0, 0], [1, 1, 0])], lam=1.0)
    n_eff = 3 * (1 / 9) / p.se**2
    x = p.value * n_eff
    beta = scipy.stats.beta
    assert (p.low, p.high) == pytest.approx((beta.ppf(0.025, x, n_eff - x + 1), beta.ppf(0.975, x + 1, n_eff - x)))


def test_a_cell_whose_true_rollouts_agree_takes_the_design_effect_of_all_cells():
    # Cell b's three failures show no variance. Its PPI interval is the binomial one at the effective
    # count from both cells' moments, widened to the normal interval of its world-model correction
    # (c Var(f) = 0.05: all the noise of a cell whose rate is 0), which reaches 0 where the binomial
    # interval of an estimate above 0 would not.
    a, b = _cell([1, 0, 1], [1, 0, 0], [1, 1, 0]), _cell([0, 0, 0], [1, 0, 0], [1, 1, 0])
    est = calibrate({("p", "a"): a, ("p", "b"): b}).per_cell["p", "b"]["ppi"]
    assert est.value == pytest.approx(1 / 6) and est.se**2 == pytest.approx(0.05)
    binomial = binomial_interval(est.value, 3 * (1 / 9) / (ppi([a], 1.0).se ** 2 + 0.05))
    assert binomial[0] > 0 and est.low == 0
    assert est.high == pytest.approx(max(binomial[1], 1 / 6 + 1.96 * math.sqrt(0.05)), abs=1e-3)


def test_calibrated_intervals_cover_at_two_to_eight_true_rollouts():
    # 7 policies x 5 tasks at rates from 0 to 1; n true rollouts per cell beside 16 world-model ones
    # of the same seeds whose verdicts match the truth with probability 0.8 (else a coin). Every
    # method's intervals cover each cell's rate and each policy's mean at least 93% of the time; the
    # normal intervals of the same estimates (value ± 1.96 SE) do not.
    rng = np.random.default_rng(4)
    rates = rng.permutation(np.linspace(0, 1, 35)).reshape(7, 5)
    for n in (2, 4, 8):
        cell, policy, normal = [], [], []
        for _ in range(30):
            y = rng.random((7, 5, 16)) < rates[..., None]
            f = np.where(rng.random(y.shape) < 0.8, y, rng.random(y.shape) < 0.5).astype(float)
            cal = calibrate({(p, t): PairedCell(dict(enumerate(f[p, t])), dict(enumerate(y[p, t, :n].astype(float))))
                             for p in range(7) for t in range(5)})  # fmt: skip
            for (p, t), methods in cal.per_cell.items():
                cell += [(m, e.low <= rates[p, t] <= e.high) for m, e in methods.items()]
                e = methods["true"]
                normal.append(abs(e.value - rates[p, t]) <= 1.96 * e.se)
            policy += [
                (m, e.low <= rates[p].mean() <= e.high) for p, ms in cal.per_policy.items() for m, e in ms.items()
            ]
        for m in ("true", "ppi", "ppi++"):
            assert np.mean([ok for k, ok in cell if k == m]) >= 0.93, (n, m)
            assert np.mean([ok for k, ok in policy if k == m]) >= 0.93, (n, m)
        assert np.mean(normal) < 0.9, n


def test_bad_arguments_are_named():
    cell = _cell([1, 0], [1, 1])
    with pytest.raises(CalibrationError, match="lambda must be in"):
        ppi([cell], lam=1.5)
    with pytest.raises(CalibrationError, match="confidence"):
        ppi([cell], confidence=1.0)
    with pytest.raises(CalibrationError, match="no seed has both"):
        ppi([PairedCell({0: 1.0}, {5: 1.0})])
    with pytest.raises(CalibrationError, match="confidence"):
        calibrate({("a", "push"): cell}, confidence=0.0)


def test_cross_policy_recovers_a_linear_bias_and_says_how_sure_it_is():
    # true = 0.1 + 0.5 * wpe on every task, exactly: leave-one-out residuals are 0.
    wpe = {(p, t): v for t in ("push", "reach") for p, v in zip("abcde", (0.2, 0.4, 0.6, 0.8, 1.0))}
    true = {k: 0.1 + 0.5 * v for k, v in wpe.items() if k[0] != "e"}
    cp = cross_policy(wpe, true, confidence=0.8)
    assert cp.values == pytest.approx({("e", "push"): 0.6, ("e", "reach"): 0.6})
    assert cp.fits["push"] == pytest.approx((0.1, 0.5))
    assert cp.half_width == pytest.approx(0) and len(cp.residuals) == 8
    # With two known policies per task the fit is a shift; one residual per task and policy.
    few = cross_policy(wpe, {k: v for k, v in true.items() if k[0] in "ab"}, confidence=0.5)
    assert few.fits["push"] == pytest.approx((np.mean([0.2 - 0.2, 0.3 - 0.4]), 1.0))
    # Leaving a out, b's shift (-0.1) misses a by 0.1; leaving b out, a's (0) misses b by 0.1.
    assert few.residuals == pytest.approx([0.1, -0.1, 0.1, -0.1]) and few.half_width == pytest.approx(0.1)
    assert math.isinf(cross_policy(wpe, true, confidence=0.95).half_width)  # 8 residuals cannot give 95%


def _store(tmp_path, wpe_seeds: range, true_seeds: range) -> str:
    rng = np.random.default_rng(3)
    path = tmp_path / "results.db"
    with ResultStore(path) as store:
        for policy in ("bc-a", "bc-b", "bc-c"):
            for task in ("push-v3", "reach-v3"):
                for env, reward, seeds in ((WM, CLS, wpe_seeds), ("metaworld", "sim", true_seeds)):
                    for i, seed in enumerate(seeds):
                        key = EpisodeKey("family", policy, task, seed, env, reward)
                        success = bool(rng.random() < 0.5)
                        store.record(EpisodeResult(key, i, "ok", success, float(success)))
    return str(path)


def test_pairs_come_from_the_store_by_seed(tmp_path):
    path = _store(tmp_path, range(1000, 1008), range(1000, 1003))
    cells = paired_cells([path], (WM, CLS), ("metaworld", "sim"))
    assert len(cells) == 6 and all(c.paired == [1000, 1001, 1002] for c in cells.values())
    assert all(len(c.wpe) == 8 for c in cells.values())
    with ResultStore(path) as store:  # a second run of the same seeds: which one is meant?
        store.record(EpisodeResult(EpisodeKey("again", "bc-a", "push-v3", 1000, WM, CLS), 0, "ok", True, 1.0))
    with pytest.raises(CalibrationError, match="seed 1000 of \\(bc-a, push-v3\\) is in runs"):
        paired_cells([path], (WM, CLS), ("metaworld", "sim"))
    assert len(paired_cells([path], (WM, CLS), ("metaworld", "sim"), run_id="family")) == 6


def test_calibrate_command(tmp_path, capsys):
    path = _store(tmp_path, range(1000, 1008), range(1000, 1004))
    out = tmp_path / "cal"
    assert main(["calibrate", "--store", path, "--wpe-env", WM, "--wpe-reward", CLS, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "| pooled | 24 |" in printed and "| bc-a | 8 |" in printed
    data = json.loads((out / "calibration.json").read_text())
    cal = calibrate(paired_cells([path], (WM, CLS), ("metaworld", "sim")))
    assert data["pooled"]["ppi++"]["value"] == pytest.approx(cal.pooled["ppi++"].value)
    assert (out / "calibration.md").read_text() == printed.split("wrote ")[0].rstrip("\n") + "\n"


def test_policies_without_true_rollouts_get_cross_policy_values(tmp_path, capsys):
    path = _store(tmp_path, range(1000, 1008), range(1000, 1004))
    with ResultStore(path) as store:
        for task in ("push-v3", "reach-v3"):
            for i in range(8):
                key = EpisodeKey("family", "bc-new", task, 1000 + i, WM, CLS)
                store.record(EpisodeResult(key, i, "ok", i % 2 == 0, float(i % 2 == 0)))
    assert main(["calibrate", "--store", path, "--wpe-env", WM, "--wpe-reward", CLS]) == 0
    printed = capsys.readouterr().out
    assert "Cross-policy calibration" in printed and "| bc-new | push-v3 | 0.500 |" in printed
    assert "| bc-new |" not in printed.split("Cross-policy")[0]  # no PPI row without true rollouts
