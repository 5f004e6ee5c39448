"""`wpe select`: LUCB best-policy identification on synthetic arms of known gaps, and on the real
simulator through a results store (resumable, nothing run twice)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import betaln

from wpe.cli import select as select_cli
from wpe.evaluation.evaluate import EvalConfig, evaluate
from wpe.evaluation.select import SelectConfig, SelectError, Selector, SimulatedArms, StoreArms, arm_bounds, select_best
from wpe.evaluation.store import EpisodeKey, EpisodeResult, ResultStore, StoreError
from wpe.policies.base import PolicyError

GAPS = (0.9, 0.6, 0.5, 0.3)  # arm 0 is best by 0.3


def bernoulli_arms(means, seed: int, common: bool = False, rounds: int = 5000) -> SimulatedArms:
    """Arms of success rates ``means``; ``common``: round j of every arm uses one uniform draw
    (common random numbers: arms' outcomes move together, as policies' do on one scene)."""
    u = np.random.default_rng(seed).random((1 if common else len(means), rounds))
    return SimulatedArms(
        tuple(f"arm{i}" for i in range(len(means))), lambda i, j: float(u[0 if common else i, j] < means[i])
    )


@pytest.mark.parametrize(
    "mean, variance, n, delta",
    [(0.5, 0.25, 10, 0.1), (0.0, 0.0, 40, 0.05), (1.0, 0.0, 7, 0.2), (0.3, 0.21, 300, 0.01), (0.5, 0.01, 400, 0.1)],
)
def test_bounds_are_the_stated_anytime_bounds(mean, variance, n, delta):
    # The docstring's bounds, computed independently, each at delta / 2. KL: the values below the
    # level 2 / delta of the Beta(1/2, 1/2) mixture of Bernoulli likelihood ratios. Empirical
    # Bernstein: each side at d / 4, d = delta / (n (n + 1)).
    s = mean * n

    def log_mixture(q: float) -> float:
        return betaln(0.5 + s, 0.5 + n - s) - betaln(0.5, 0.5) - s * math.log(q) - (n - s) * math.log(1 - q)

    def root(a: float, b: float) -> float:
        return brentq(lambda q: log_mixture(q) - math.log(2 / delta), a, b, xtol=1e-14)

    tiny = 1e-15
    kl_high = 1.0 if log_mixture(1 - tiny) < math.log(2 / delta) else root(max(mean, tiny), 1 - tiny)
    kl_low = 0.0 if log_mixture(tiny) < math.log(2 / delta) else root(tiny, min(mean, 1 - tiny))
    log_term = math.log(8 * n * (n + 1) / delta)
    radius = math.sqrt(2 * variance * log_term / n) + 7 * log_term / (3 * (n - 1))
    low, high = arm_bounds(mean, variance, n, delta)
    assert low == pytest.approx(max(kl_low, mean - radius), abs=1e-9)
    assert high == pytest.approx(min(kl_high, mean + radius), abs=1e-9)
    assert low <= mean <= high


def test_bounds_hold_at_every_round_count_at_once():
    # 8 arms from nearly always failing to nearly always succeeding, 120 rounds each: the chance
    # that any arm's bounds miss its value at any round count is at most delta.
    means, delta, reps = np.array([0.01, 0.05, 0.2, 0.4, 0.6, 0.8, 0.95, 0.99]), 0.3, 60
    rng = np.random.default_rng(1)
    cfg = SelectConfig(budget=1, confidence=1 - delta)
    missed = 0
    for _ in range(reps):
        sel = Selector(len(means), cfg)
        draws = (rng.random((len(means), 120)) < means[:, None]).astype(float)
        miss = False
        for j in range(draws.shape[1]):
            for i in range(len(means)):
                sel.add(i, [draws[i, j]])
            miss = miss or any(not lo <= m <= hi for (lo, hi), m in zip(sel.bounds(), means))
        missed += miss
    assert missed <= delta * reps


def test_select_finds_the_best_with_the_stated_probability_and_fewer_rollouts_than_uniform():
    confidence, reps = 0.9, 50
    found: dict[str, list] = {"lucb": [], "uniform": []}
    for rule in found:
        cfg = SelectConfig(budget=100_000, confidence=confidence, rule=rule)
        found[rule] = [select_best(bernoulli_arms(GAPS, seed), cfg) for seed in range(reps)]
    for rule, runs in found.items():
        assert all(r.identified for r in runs), rule
        assert sum(r.best != 0 for r in runs) <= (1 - confidence) * reps, rule
        assert all(r.confidence_reached >= confidence and not r.unresolved for r in runs)
    lucb, uniform = (np.mean([r.rollouts for r in found[k]]) for k in ("lucb", "uniform"))
    assert lucb < 0.8 * uniform, (lucb, uniform)
    # LUCB spends most on the two best arms, least on the worst.
    rounds = np.mean([r.rounds for r in found["lucb"]], axis=0)
    assert rounds[0] > rounds[2] > rounds[3] and rounds[1] > rounds[3]
    # The plug-in estimate of uniform allocation's cost is near what uniform allocation spent.
    estimate = np.median([r.uniform_rollouts for r in found["lucb"]])
    assert 0.5 * uniform < estimate < 2 * uniform


def test_a_wrong_prior_costs_rollouts_not_confidence():
    # The prior puts the worst arm first: the allocation starts there, the decision does not change.
    cfg = SelectConfig(budget=100_000, confidence=0.9, prior_weight=50.0)
    runs = [select_best(bernoulli_arms(GAPS, seed), cfg, prior=[0.0, 0.1, 0.2, 1.0]) for seed in range(30)]
    assert sum(r.best != 0 for r in runs) <= 0.1 * 30 and all(r.identified for r in runs)
    first = select_best(bernoulli_arms(GAPS, 0), SelectConfig(budget=8), prior=[0.0, 0.1, 0.2, 1.0])
    assert first.rounds[3] >= 1 and first.prior == [0.0, 0.1, 0.2, 1.0]


def test_a_spent_budget_reports_the_leader_and_the_arms_not_ruled_out():
    arms = bernoulli_arms((0.6, 0.55, 0.1), 3)
    s = select_best(arms, SelectConfig(budget=60, confidence=0.9))
    assert not s.identified and s.rollouts == s.budget == 60 and sum(s.rounds) == 60
    assert s.best == int(np.argmax(s.means)) and 0 <= s.confidence_reached < 0.9
    assert s.unresolved and all(s.high[j] >= s.low[s.best] for j in s.unresolved)
    # The bounds are each arm's anytime bounds at its share of delta (a union over the 3 arms).
    for j, values in enumerate(arms.values):
        x = np.array(values)
        assert (s.low[j], s.high[j]) == pytest.approx(arm_bounds(x.mean(), x.var(ddof=1), len(x), 0.1 / 3), abs=1e-9)
        assert s.low[j] <= s.means[j] <= s.high[j]


def test_paired_difference_uses_common_rounds():
    # Round j of both arms from one draw: the difference is 1 exactly when u falls in [0.5, 0.52),
    # never -1, so it varies far less than that of independent rounds.
    means = (0.52, 0.5)
    cfg = SelectConfig(budget=8000, confidence=0.9, rule="uniform")
    common = select_best(bernoulli_arms(means, 4, common=True), cfg)
    independent = select_best(bernoulli_arms(means, 4), cfg)
    for s in (common, independent):
        p = s.paired
        assert (p.best, p.other, p.pairs) == ("arm0", "arm1", 4000) and p.low <= 0.02 <= p.high
    assert common.paired.high - common.paired.low < 0.7 * (independent.paired.high - independent.paired.low)


def _four_arms() -> tuple[Selector, tuple[str, ...]]:
    """Four arms of fixed rounds, means 0.8, 0.2, 0.6, 0.4: arm 0 is best, arm 2 the runner-up."""
    sel = Selector(4, SelectConfig(budget=1, confidence=0.9))
    rounds = [[1, 1, 1, 0, 1] * 8, [0, 0, 1, 0, 0] * 8, [1, 0, 1, 0, 1] * 8, [0, 1, 0, 1, 0] * 8]
    for i, values in enumerate(rounds):
        sel.add(i, [float(v) for v in values])
    return sel, ("best", "worst", "second", "third")


def test_paired_difference_is_against_the_runner_up_not_any_other_arm():
    sel, names = _four_arms()
    p = sel.paired(0, names)
    assert (p.best, p.other, p.pairs) == ("best", "second", 40) and p.mean == pytest.approx(0.2)


def test_paired_bounds_share_delta_over_every_pair():
    # Differences best - second, mapped to [0, 1], bounded at delta / (K (K - 1) / 2) = 0.1 / 6.
    sel, names = _four_arms()
    d = (np.array(sel.values[0]) - np.array(sel.values[2]) + 1) / 2
    low, high = arm_bounds(d.mean(), d.var(ddof=1), len(d), 0.1 / 6)
    p = sel.paired(0, names)
    assert (p.low, p.high) == pytest.approx((2 * low - 1, 2 * high - 1), abs=1e-9)
    assert p.low < 0.2 < p.high


def test_stored_rounds_count_and_are_never_drawn_again():
    draws: list[tuple[int, int]] = []
    arms = bernoulli_arms(GAPS, 5)
    base = arms.draw
    arms.draw = lambda i, j: draws.append((i, j)) or base(i, j)
    cfg = SelectConfig(budget=40, confidence=0.9)
    first = select_best(arms, cfg)
    assert not first.identified and first.ran == 40 and len(draws) == 40
    again = select_best(arms, SelectConfig(budget=10_000, confidence=0.9))
    assert again.ran == again.rollouts - 40 and len(draws) == again.rollouts == len(set(draws))
    assert again.identified and again.best == 0
    assert select_best(arms, SelectConfig(budget=10_000, confidence=0.9)).ran == 0 and len(draws) == again.rollouts


def _select(args: list[str]) -> int:
    parser = argparse.ArgumentParser()
    select_cli.register(parser.add_subparsers())
    parsed = parser.parse_args(["select", *args])
    return parsed.func(parsed)


PRESS, RANDOM = "eval_policies:press", "random:"
TRUE = dict(tasks=("handle-press-v3",), seed=990, max_steps=24, resolution=32, batch_size=1, save_videos=False)
FLAGS = ["--tasks", "handle-press-v3", "--seed", "990", "--max-steps", "24", "--resolution", "32",
         "--batch-size", "1", "--no-videos", "--policy", PRESS, "--policy", RANDOM]  # fmt: skip


def _rows(store) -> dict[tuple[str, int], tuple[str, str]]:
    with ResultStore(store, readonly=True) as s:
        return {(r.key.policy, r.key.seed): (r.created_at, json.dumps(r.timings)) for r in s.results(env="metaworld")}


def test_select_in_the_simulator_resumes_from_the_store_and_reruns_nothing(tmp_path, capsys):
    store, out = tmp_path / "s.db", tmp_path / "sel.json"
    # Two stored episodes of each policy from `wpe evaluate`, and world-model values as the prior.
    evaluate(EvalConfig(policies=(PRESS, RANDOM), episodes=2, **TRUE), store, progress=False)
    with ResultStore(store) as s:
        for policy, ok in ((PRESS, True), (RANDOM, False)):
            s.record(
                EpisodeResult(EpisodeKey("eval", policy, "handle-press-v3", 990, "worldmodel:wm", "clf"), 0, "ok", ok)
            )
    before = _rows(store)
    prior = ["--prior-env", "worldmodel:wm", "--prior-reward", "clf"]
    assert _select([*FLAGS, "--store", str(store), "--budget", "6", "--batch", "2", *prior, "--json", str(out)]) == 0
    first = json.loads(out.read_text())
    assert first["rollouts"] == 6 and first["ran"] == 2 and not first["identified"] and first["prior"] == [1.0, 0.0]
    after = _rows(store)
    assert len(after) == 6 and all(after[k] == v for k, v in before.items())  # the stored ones untouched
    # Interrupted by its budget, started again with a larger one: only new seeds run.
    assert _select([*FLAGS, "--store", str(store), "--budget", "8", "--batch", "2", "--json", str(out)]) == 0
    second = json.loads(out.read_text())
    rows = _rows(store)
    assert second["rollouts"] == 8 and second["ran"] == 2 and all(rows[k] == v for k, v in after.items())
    # Each policy's rounds are its first seeds (990 + j), as the stored outcomes say.
    assert sorted(rows) == sorted((p, 990 + j) for p, n in zip((PRESS, RANDOM), second["rounds"]) for j in range(n))
    with ResultStore(store, readonly=True) as s:
        press = [r.success for r in s.results(env="metaworld", policy=PRESS)]
    assert second["means"][0] == pytest.approx(np.mean(press)) and second["means"][1] == 0.0
    assert second["paired"]["pairs"] == min(second["rounds"]) and second["best_name"] == PRESS
    capsys.readouterr()
    assert _select([*FLAGS, "--store", str(store), "--budget", "8"]) == 0 and _rows(store) == rows
    text = capsys.readouterr().out
    assert "| eval_policies:press |" in text and "(0 run now, 8 from the store)" in text and "paired difference" in text


def test_bad_input_is_refused_naming_the_value(tmp_path):
    store = tmp_path / "s.db"
    with pytest.raises(SelectError, match="budget 3 is less than one round of every policy: 2 policies x 2 tasks"):
        select_best(SimulatedArms(("a", "b"), lambda i, j: 0.0, cost=2), SelectConfig(budget=3))
    for value in (0.0, 1.0, 1.5):
        with pytest.raises(SelectError, match=f"confidence must be in \\(0, 1\\), got {value}"):
            SelectConfig(budget=10, confidence=value)
    with pytest.raises(SelectError, match="epsilon must be in"):
        SelectConfig(budget=10, epsilon=-0.1)
    with pytest.raises(SelectError, match="at least two policies"):
        select_best(SimulatedArms(("a",), lambda i, j: 0.0), SelectConfig(budget=10))
    with pytest.raises(SelectError, match=r"the same policy is given twice: \['a'\]"):
        select_best(SimulatedArms(("a", "a"), lambda i, j: 0.0), SelectConfig(budget=10))
    with pytest.raises(SelectError, match=r"prior: need 2 values in \[0, 1\]"):
        select_best(SimulatedArms(("a", "b"), lambda i, j: 0.0), SelectConfig(budget=10), prior=[0.5, 2.0])
    with pytest.raises(PolicyError, match="nonsense"):
        StoreArms(store, EvalConfig(policies=(RANDOM, "nonsense"), **TRUE))
    # A prior store without the values of one policy names it.
    with ResultStore(store) as s:
        s.record(
            EpisodeResult(EpisodeKey("eval", PRESS, "handle-press-v3", 990, "worldmodel:wm", "clf"), 0, "ok", True)
        )
    args = [*FLAGS, "--store", str(store), "--budget", "4", "--prior-env", "worldmodel:wm", "--prior-reward", "clf"]
    with pytest.raises(SelectError, match="no worldmodel:wm episodes of policy 'random:' on handle-press-v3"):
        _select(args)
    with pytest.raises(SelectError, match="needs both --prior-env and --prior-reward"):
        _select([*FLAGS, "--store", str(store), "--budget", "4", "--prior-env", "worldmodel:wm"])


def test_select_resumes_a_store_on_the_device_it_was_evaluated_on(four_gpus, tmp_path):
    store = tmp_path / "s.db"
    evaluate(EvalConfig(policies=(PRESS, RANDOM), episodes=1, device="cpu", **TRUE), store, progress=False)
    args = [*FLAGS, "--store", str(store), "--budget", "4", "--batch", "1"]
    with pytest.raises(StoreError, match=r"other settings \(stored, now\): \{'device': \('cpu', 'cuda'\)\}"):
        _select(args)  # auto on a machine with GPUs is a GPU: the CPU run's settings do not match
    assert _select([*args, "--device", "cpu"]) == 0
    assert len(_rows(store)) == 4
