"""WPE-vs-true agreement metrics on hand-computed examples, the table and the scatter plot."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from wpe.evaluation.agreement import (
    AgreementError,
    agreement,
    display_spec,
    format_table,
    pooled_shares,
    scatter_plot,
    write_table,
)
from wpe.evaluation.metrics import mmrv, regret_at_1


def _episodes(rate: float, n: int = 10) -> list[float]:
    k = round(rate * n)
    return [1.0] * k + [0.0] * (n - k)


def _outcomes(values: dict[str, float], task: str = "reach") -> dict[tuple[str, str], list[float]]:
    return {(p, task): _episodes(v) for p, v in values.items()}


def simpler_mmrv(perf_sim, perf_real) -> float:
    """simpler-env's simpler_env/utils/metrics.py::mean_maximum_rank_violation, transcribed."""
    violations = []
    for i in range(len(perf_sim)):
        worst = 0.0
        for j in range(len(perf_sim)):
            if (perf_sim[i] > perf_sim[j]) != (perf_real[i] > perf_real[j]):
                worst = max(worst, abs(perf_real[i] - perf_real[j]))
        violations.append(worst)
    return float(np.mean(violations))


def test_flipped_pair_hand_computed():
    true = {"a": 0.9, "b": 0.6, "c": 0.3}
    wpe = {"a": 0.5, "b": 0.7, "c": 0.2}  # a and b swap places
    r = agreement(_outcomes(wpe), _outcomes(true), n_boot=200)
    m = {k: e.value for k, e in r.per_task["reach"].items()}
    # a and b each see one violation of |0.9 - 0.6|; c none: (0.3 + 0.3 + 0) / 3.
    assert m["mmrv"] == pytest.approx(0.2)
    assert m["regret@1"] == pytest.approx(0.3)  # WPE picks b (true 0.6); the best is 0.9
    assert m["spearman"] == pytest.approx(0.5)  # 1 - 6 * (1 + 1) / (3 * 8)
    assert m["kendall"] == pytest.approx(1 / 3)  # 2 concordant, 1 discordant pair
    assert m["mae"] == pytest.approx(0.2) and m["nmae"] == pytest.approx(0.2 / 0.6)
    assert m["bias"] == pytest.approx(-0.4 / 3)
    assert r.bias_per_policy["a"].value == pytest.approx(-0.4)
    assert r.wpe[("b", "reach")] == pytest.approx(0.7) and r.true[("a", "reach")] == pytest.approx(0.9)
    bias = r.per_task["reach"]["bias"]
    assert bias.low <= bias.value <= bias.high


def test_perfect_agreement():
    values = {"a": 0.9, "b": 0.6, "c": 0.3, "d": 0.1}
    r = agreement(_outcomes(values), _outcomes(values), n_boot=50)
    m = {k: e.value for k, e in r.per_task["reach"].items()}
    assert m["mmrv"] == 0 and m["regret@1"] == 0 and m["mae"] == 0 and m["bias"] == 0
    assert m["pearson"] == pytest.approx(1) and m["spearman"] == pytest.approx(1) and m["kendall"] == pytest.approx(1)


def test_mmrv_matches_simpler_reference():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(2, 8))
        sim, real = rng.integers(0, 5, size=(2, n)) / 4  # coarse values: plenty of ties
        assert mmrv(sim[None], real[None])[0] == pytest.approx(simpler_mmrv(sim, real))


def test_regret_breaks_ties_by_expectation():
    w = np.array([[0.5, 0.5, 0.1]])
    t = np.array([[0.9, 0.5, 0.2]])
    assert regret_at_1(w, t)[0] == pytest.approx(0.9 - (0.9 + 0.5) / 2)


def test_pooled_over_tasks():
    wpe = _outcomes({"a": 0.5, "b": 0.7, "c": 0.2}) | _outcomes({"a": 0.8, "b": 0.4, "c": 0.1}, "push")
    true = _outcomes({"a": 0.9, "b": 0.6, "c": 0.3}) | _outcomes({"a": 0.8, "b": 0.5, "c": 0.2}, "push")
    r = agreement(wpe, true, n_boot=100)
    assert r.tasks == ["push", "reach"] and r.policies == ["a", "b", "c"]
    per = r.per_task
    assert per["push"]["mmrv"].value == 0
    assert r.pooled["mmrv"].value == pytest.approx((per["push"]["mmrv"].value + per["reach"]["mmrv"].value) / 2)
    assert r.pooled["mae"].value == pytest.approx((0.4 + 0.1 + 0.1 + 0 + 0.1 + 0.1) / 6)
    assert r.pooled["nmae"].value == pytest.approx(np.mean([0.4 / 0.6, 0.1 / 0.6, 0.1 / 0.6, 0, 0.1 / 0.6, 0.1 / 0.6]))
    assert r.bias_per_policy["a"].value == pytest.approx((-0.4 + 0) / 2)


def test_values_carry_clopper_pearson_intervals_per_cell_and_policy():
    # Two true episodes per cell, both successes on reach and one of two on push: per cell the exact
    # binomial intervals, which two agreeing outcomes do not shrink to a point; per policy (the mean
    # over the tasks) the exact interval of the 3 successes in 4.
    wpe = {("a", "reach"): [1.0, 0.0, 1.0, 1.0], ("a", "push"): [0.0, 0.0, 1.0, 0.0]}
    true = {("a", "reach"): [1.0, 1.0], ("a", "push"): [1.0, 0.0]}
    r = agreement(wpe, true, n_boot=20)

    def ci(k: int, n: int) -> tuple[float, float]:
        c = scipy.stats.binomtest(k, n).proportion_ci(method="exact")
        return c.low, c.high

    cells = [
        (r.true_interval["a", "reach"], 2, 2),
        (r.true_interval["a", "push"], 1, 2),
        (r.wpe_interval["a", "reach"], 3, 4),
    ]
    for e, k, n in cells:
        assert (e.value, e.low, e.high) == pytest.approx((k / n, *ci(k, n))), (k, n)
    assert r.true_se["a", "reach"] == 0 and r.true_interval["a", "reach"].low > 0.15
    e = r.true_policy["a"]
    assert (e.value, e.low, e.high) == pytest.approx((0.75, *ci(3, 4)))
    assert r.wpe_policy["a"].value == pytest.approx(0.5)
    row = r.to_dict()["cells"][1]  # (a, reach)
    assert (row["true_low"], row["true_high"]) == pytest.approx(ci(2, 2))
    assert r.to_dict()["per_policy"]["a"]["true"]["low"] == pytest.approx(ci(3, 4)[0])
    text = format_table(r)
    assert (
        f"| a | reach | 0.750 ± 0.250 [{ci(3, 4)[0]:.3f}, {ci(3, 4)[1]:.3f}] | 1.000 ± 0.000 [0.158, 1.000] |" in text
    )
    assert f"| a | 0.500 [{r.wpe_policy['a'].low:.3f}, {r.wpe_policy['a'].high:.3f}] | 0.750 [0.194, 0.994] |" in text


def test_constant_true_values_give_nan_not_errors():
    r = agreement(_outcomes({"a": 0.5, "b": 0.5}), _outcomes({"a": 0.3, "b": 0.3}), n_boot=20)
    m = r.per_task["reach"]
    assert np.isnan(m["nmae"].value) and np.isnan(m["pearson"].value)
    assert "n/a" in format_table(r)


def test_mismatched_cells_rejected():
    with pytest.raises(AgreementError, match="only WPE"):
        agreement(_outcomes({"a": 0.5, "b": 0.2}), _outcomes({"a": 0.5}))
    with pytest.raises(AgreementError, match="no valid episodes for policy 'a'"):
        agreement({("a", "reach"): [None]}, {("a", "reach"): [1.0]})


def test_table_and_scatter_written(tmp_path):
    wpe = _outcomes({"a": 0.5, "b": 0.7, "c": 0.2})
    true = _outcomes({"a": 0.9, "b": 0.6, "c": 0.3})
    r = agreement(wpe, true, n_boot=50)
    write_table(r, tmp_path / "agreement.md")
    text = (tmp_path / "agreement.md").read_text()
    assert "| reach |" in text and "| pooled |" in text and "mmrv" in text and "| a | reach |" in text
    fig = scatter_plot(r, tmp_path / "scatter.png")
    data = (tmp_path / "scatter.png").read_bytes()
    assert data.startswith(b"\x89PNG") and len(data) > 5000
    rho = r.per_task["reach"]["spearman"].value
    assert [ax.get_title() for ax in fig.axes] == [f"reach\nSpearman {rho:.2f}"] and len(fig.legends) == 1


def test_scatter_has_a_panel_per_task_and_a_style_per_policy(tmp_path):
    policies = [f"noise({i / 10}):bc:/srv/ckpt/bc-{i}.safetensors" for i in range(12)]
    tasks = [f"task-{t:02d}" for t in range(10)]
    rng = np.random.default_rng(0)
    wpe, true = ({(p, t): _episodes(rng.random()) for p in policies for t in tasks} for _ in range(2))
    r = agreement(wpe, true, n_boot=10)
    fig = scatter_plot(r, tmp_path / "scatter.png", title="worldmodel:/srv/runs/wm vs metaworld", blind=["task-03"])
    assert [ax.get_title().split("\n")[0] for ax in fig.axes] == tasks
    # each panel says how well its task is ranked, and a task the reward cannot judge says so in red
    assert fig.axes[3].get_title().endswith(", reward blind") and fig.axes[3].title.get_color() == "#b00020"
    assert all(
        "Spearman" in ax.get_title() and "blind" not in ax.get_title() for i, ax in enumerate(fig.axes) if i != 3
    )
    corners = [ax.get_position() for ax in fig.axes]
    assert len({round(b.x0, 3) for b in corners}) == 4 and len({round(b.y0, 3) for b in corners}) == 3  # 4, 4, 2
    # Every panel draws each policy in its own (colour, marker), and one legend names them, without directories.
    for ax in fig.axes:
        assert len({(c.lines[0].get_color(), c.lines[0].get_marker()) for c in ax.containers}) == len(policies)
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels == [display_spec(p) for p in r.policies] and labels[-1] == "noise(1.1):bc:bc-11.safetensors"
    assert fig.get_suptitle().startswith("worldmodel:wm vs metaworld")


def test_display_spec_drops_machine_directories_and_credentials():
    shown = {
        "worldmodel:/srv/runs/world_model": "worldmodel:world_model",
        "classifier:/srv/rewards/reward.safetensors": "classifier:reward.safetensors",
        "noise(0.3):bc:/srv/ckpt/bc-3000.safetensors?device=cpu": "noise(0.3):bc:bc-3000.safetensors?device=cpu",
        "suite:pi0?root=/srv/suites/": "suite:pi0?root=suites",
        "worldmodel:~/runs/wm": "worldmodel:wm",
        "vlm:Qwen/Qwen2-VL@https://user:pw@gpu-box:8000/v1": "vlm:Qwen/Qwen2-VL@https://***@gpu-box:8000/v1",
        "/srv/a/results.db, /srv/b/r.db: no episodes of env 'worldmodel:/srv/wm'": (
            "results.db, r.db: no episodes of env 'worldmodel:wm'"
        ),
    }
    kept = ["http:http://gpu-box:8000/act?unnorm_key=bridge_orig", "bc:runs/bc/step-300.safetensors", "WPE / true, n/a"]
    assert {s: display_spec(s) for s in [*shown, *kept]} == shown | {s: s for s in kept}


def test_rank_correlations_match_scipy_with_ties():
    # Success rates in quarters over 3-7 policies and two tasks: ties within WPE, within true, and in both.
    rng = np.random.default_rng(3)
    tied = 0
    for _ in range(40):
        n = int(rng.integers(3, 8))
        w, t = rng.integers(0, 5, size=(2, 2, n)) / 4  # (task, policy)
        if any(len(set(v)) == 1 for v in (*w, *t)):
            continue  # a constant task: undefined, checked elsewhere
        tasks = ("push", "reach")
        cells = [
            {(f"p{j}", task): _episodes(v[i, j], n=4) for i, task in enumerate(tasks) for j in range(n)} for v in (w, t)
        ]
        r = agreement(*cells, n_boot=2)
        for i, task in enumerate(tasks):
            m = r.per_task[task]
            assert m["spearman"].value == pytest.approx(scipy.stats.spearmanr(w[i], t[i]).statistic, abs=1e-12)
            assert m["kendall"].value == pytest.approx(scipy.stats.kendalltau(w[i], t[i]).statistic, abs=1e-12)
            tied += len(set(w[i])) < n or len(set(t[i])) < n
        pooled = r.pooled
        assert pooled["spearman"].value == pytest.approx(scipy.stats.spearmanr(w.ravel(), t.ravel()).statistic)
        assert pooled["kendall"].value == pytest.approx(scipy.stats.kendalltau(w.ravel(), t.ravel()).statistic)
    assert tied >= 40  # most tasks had ties (kendalltau's default is tau-b)


def test_rank_correlations_with_ties_hand_computed():
    wpe = {"a": 0.5, "b": 0.5, "c": 0.25, "d": 0.0}
    true = {"a": 0.75, "b": 0.5, "c": 0.5, "d": 0.0}
    m = agreement(_quarters(wpe), _quarters(true), n_boot=2).per_task["reach"]
    # Average ranks (3.5, 3.5, 2, 1) and (4, 2.5, 2.5, 1); centred on 2.5: (1, 1, -0.5, -1.5) and
    # (1.5, 0, 0, -1.5). Products sum to 1.5 + 2.25 = 3.75, squares to 4.5 each: rho = 3.75 / 4.5.
    assert m["spearman"].value == pytest.approx(5 / 6)
    # Of the 6 pairs, ab is tied in WPE only, bc in true only, the other 4 concordant:
    # tau-b = (4 - 0) / sqrt((6 - 1) * (6 - 1)).
    assert m["kendall"].value == pytest.approx(0.8)


def _quarters(values: dict[str, float], task: str = "reach") -> dict[tuple[str, str], list[float]]:
    return {(p, task): _episodes(v, n=4) for p, v in values.items()}


# One policy whose five of ten WPE episodes succeed, against a true value of 1 (ten successes, so
# every resample of it is 1): a bootstrap bias is Binomial(10, 1/2)/10 - 1. Its 2.5% and 97.5%
# quantiles are -0.8 and -0.2, its 25% and 75% ones -0.6 and -0.4 (the CDF steps straddle them
# widely: P(X <= 1) = 0.011, P(X <= 2) = 0.055, P(X <= 3) = 0.17, P(X <= 4) = 0.38).
@pytest.mark.parametrize("confidence, low, high", [(0.95, -0.8, -0.2), (0.5, -0.6, -0.4)])
def test_bootstrap_intervals_are_at_the_confidence_asked(confidence, low, high):
    tail = (1 - confidence) / 2
    assert (scipy.stats.binom.ppf([tail, 1 - tail], 10, 0.5) / 10 - 1).tolist() == pytest.approx([low, high])
    wpe = {("a", "reach"): [1.0] * 5 + [0.0] * 5}
    true = {("a", "reach"): [1.0] * 10}
    r = agreement(wpe, true, n_boot=20_000, confidence=confidence, seed=4)
    for e in (r.per_task["reach"]["bias"], r.pooled["bias"], r.bias_per_policy["a"]):
        assert (e.value, e.low, e.high) == pytest.approx((-0.5, low, high))
    mae = r.per_task["reach"]["mae"]  # |bias|: the interval mirrored
    assert (mae.value, mae.low, mae.high) == pytest.approx((0.5, -high, -low))
    assert f"{round(100 * confidence)}% bootstrap interval" in format_table(r)


def test_pooled_shares_tell_a_ranking_of_tasks_from_one_of_policies():
    """Two tasks at different levels, each ranked backwards within: the pooled Spearman is positive
    only because easy cells score high and hard cells low; within tasks it is -1."""
    easy_true, easy_wpe = {"a": 1.0, "b": 0.875, "c": 0.75}, {"a": 0.75, "b": 0.875, "c": 1.0}
    hard_true, hard_wpe = {"a": 0.25, "b": 0.125, "c": 0.0}, {"a": 0.0, "b": 0.125, "c": 0.25}

    def outcomes(values: dict[str, float], task: str) -> dict[tuple[str, str], list[float]]:
        return {(p, task): _episodes(v, 8) for p, v in values.items()}  # eighths: exact in binary

    wpe, true = (
        outcomes(easy_wpe, "easy") | outcomes(hard_wpe, "hard"),
        outcomes(easy_true, "easy") | outcomes(hard_true, "hard"),
    )
    result = agreement(wpe, true, n_boot=50)
    shares = pooled_shares(result)
    pooled = scipy.stats.spearmanr([*easy_wpe.values(), *hard_wpe.values()], [*easy_true.values(), *hard_true.values()])
    assert shares.pooled == pytest.approx(pooled.statistic) and shares.pooled > 0.5
    assert shares.within == pytest.approx(-1.0)
    assert shares.true_range == {"easy": 0.25, "hard": 0.25}
    assert shares.pooled_without == pytest.approx({"easy": -1.0, "hard": -1.0})  # one task left: its own rho
    expected = f"Pooled Spearman {shares.pooled:.3f}; within tasks (each task's values centred on its own means) -1.000"
    assert expected in format_table(result)
