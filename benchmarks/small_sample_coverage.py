"""Coverage of the intervals wpe reports with a few true rollouts per cell: the binomial ones
(`wpe.evaluation.stats`, Clopper-Pearson) it reports now against the normal ones it reported before
(value ± z SE, from the same estimates' SEs).

Synthetic: `calibrate` (what `wpe calibrate` and the report show; `wpe compare` gives the true
rollouts the same intervals) on suites of known success rates, n = 2, 4, 8 true rollouts per cell
beside N = 16 world-model rollouts of the same seeds, each of whose verdicts equals the true outcome
with probability ``agree`` and is otherwise drawn at 0.5. Per cell the target is its rate, per
policy the mean over its 5 tasks. Two suites: "grid", 21 policies whose 5 tasks take the rates
0, 0.05, ..., 1 in turn (every rate in every task once), and "suite", the 7 x 5 rates of the shipped
metaworld-5 truth (24 episodes per cell; 14 of its 35 cells are 0 or 1).

Shipped truth: the true rollouts alone on the shipped outcomes, as benchmarks/calibration_study.py
measured them (n of the first 4 seeds per cell, against the mean of the first 8), and n of the 24
seeds against all 24; a target that is itself an estimate containing the drawn episodes.

Usage: python benchmarks/small_sample_coverage.py [--reps 100]   (about 90 s on one core)
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path
from statistics import NormalDist

import numpy as np

from wpe.evaluation.calibrate import Calibrated, PairedCell, calibrate, true_only
from wpe.io import write_json
from wpe.policies.suite import SUITE_DIR

OUT = Path(__file__).with_name("results") / "small_sample_coverage.json"
N_TRUE, N_WPE, TASKS = (2, 4, 8), 16, 5
GRID = np.linspace(0, 1, 21)


def _hits(est: Calibrated, target: float, z: float) -> dict[str, tuple[bool, float]]:
    """(covered, width) of the interval reported now and of the normal one reported before."""
    old = (est.value - z * est.se, est.value + z * est.se)
    return {m: (lo <= target <= hi, hi - lo) for m, (lo, hi) in (("new", (est.low, est.high)), ("old", old))}


def _summary(hits: list[dict]) -> dict:
    return {k: {"coverage": float(np.mean([h[k][0] for h in hits])), "width": float(np.mean([h[k][1] for h in hits]))}
            for k in ("new", "old")}  # fmt: skip


def synthetic(rates: np.ndarray, n: int, agree: float, reps: int, confidence: float, rng: np.random.Generator) -> dict:
    """Coverage of every method per cell and per policy; per cell also the lowest over the rates."""
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    cell_hits, policy_hits = defaultdict(list), defaultdict(list)
    by_rate: dict[tuple[str, float], list] = defaultdict(list)
    for _ in range(reps):
        y = rng.random((*rates.shape, N_WPE)) < rates[..., None]
        f = np.where(rng.random(y.shape) < agree, y, rng.random(y.shape) < 0.5)
        cells = {(p, t): PairedCell(dict(enumerate(f[p, t].astype(float))), dict(enumerate(y[p, t, :n].astype(float))))
                 for p in range(rates.shape[0]) for t in range(rates.shape[1])}  # fmt: skip
        cal = calibrate(cells, confidence)
        for (p, t), methods in cal.per_cell.items():
            for m, est in methods.items():
                cell_hits[m].append(h := _hits(est, rates[p, t], z))
                by_rate[m, round(float(rates[p, t]), 3)].append(h)
        for p, methods in cal.per_policy.items():
            for m, est in methods.items():
                policy_hits[m].append(_hits(est, rates[p].mean(), z))
    per_rate = {key: _summary(h) for key, h in by_rate.items()}
    lowest = {m: {k: min(s[k]["coverage"] for (m2, _), s in per_rate.items() if m2 == m) for k in ("new", "old")}
              for m in cell_hits}  # fmt: skip
    return {"n_true": n, "n_wpe": N_WPE, "agree": agree, "reps": reps,
            "cell": {m: _summary(h) for m, h in cell_hits.items()}, "cell_lowest_over_rates": lowest,
            "policy": {m: _summary(h) for m, h in policy_hits.items()}}  # fmt: skip


def shipped(outcomes: np.ndarray, n: int, draw_from: int, truth_of: int, reps: int, confidence: float,
            rng: np.random.Generator) -> dict:  # fmt: skip
    """The true rollouts alone: n of the first ``draw_from`` seeds of each cell against the mean of
    its first ``truth_of``; ``outcomes`` (policies, tasks, seeds)."""
    z = NormalDist().inv_cdf(0.5 + confidence / 2)
    truth = outcomes[..., :truth_of].mean(-1)
    cell_hits, policy_hits = [], []
    for _ in range(reps):
        drawn = [[PairedCell({}, dict(enumerate(rng.choice(outcomes[p, t, :draw_from], n, replace=False))))
                  for t in range(outcomes.shape[1])] for p in range(outcomes.shape[0])]  # fmt: skip
        for p, row in enumerate(drawn):
            cell_hits += [_hits(true_only([c], confidence), truth[p, t], z) for t, c in enumerate(row)]
            policy_hits.append(_hits(true_only(row, confidence), truth[p].mean(), z))
    return {"n_true": n, "drawn_from_first": draw_from, "truth_of_first": truth_of, "reps": reps,
            "cell": _summary(cell_hits), "policy": _summary(policy_hits)}  # fmt: skip


def _truth() -> np.ndarray:
    """The shipped per-episode outcomes as (policies, tasks, seeds), each in order."""
    rows = json.loads((SUITE_DIR / "truth.json").read_text())["episodes"]
    by_cell: dict[tuple[str, str], dict[int, float]] = defaultdict(dict)
    for r in rows:
        by_cell[r["policy"], r["task"]][r["seed"]] = float(r["success"])
    policies, tasks = sorted({p for p, _ in by_cell}), sorted({t for _, t in by_cell})
    return np.array([[[v for _, v in sorted(by_cell[p, t].items())] for t in tasks] for p in policies])


def _cov(d: dict) -> str:
    return f"{d['new']['coverage']:.3f} / {d['old']['coverage']:.3f}"


def _table(result: dict) -> str:
    """Markdown: coverage now / before, per cell (and its lowest over the grid's rates) and per policy."""
    lines = ["| suite | n | agree | method | per cell, now / before (lowest over rates) | per policy, now / before |",
             "|---|---|---|---|---|---|"]  # fmt: skip
    for r in result["synthetic"]:
        for m in r["cell"]:
            lo = r["cell_lowest_over_rates"][m]
            low = f" ({lo['new']:.3f} / {lo['old']:.3f})" if r["suite"] == "grid" else ""
            cells, policies = _cov(r["cell"][m]), _cov(r["policy"][m])
            lines.append(f"| {r['suite']} | {r['n_true']} | {r['agree']} | {m} | {cells}{low} | {policies} |")
    for r in result["shipped_truth"]:
        suite = f"shipped truth, {r['n_true']} of the first {r['drawn_from_first']} vs {r['truth_of_first']}"
        lines.append(f"| {suite} | {r['n_true']} | | true | {_cov(r['cell'])} | {_cov(r['policy'])} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=100, help="repetitions of each synthetic suite (4x for the truth)")
    ap.add_argument("--confidence", type=float, default=0.95)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    start, rng = time.perf_counter(), np.random.default_rng(args.seed)
    outcomes = _truth()
    suites = {"grid": np.array([[GRID[(i + 4 * t) % len(GRID)] for t in range(TASKS)] for i in range(len(GRID))]),
              "suite": outcomes.mean(-1)}  # fmt: skip
    result = {
        "confidence": args.confidence,
        "synthetic": [
            {"suite": name, **synthetic(rates, n, agree, args.reps, args.confidence, rng)}
            for name, rates in suites.items()
            for agree in (0.0, 0.8)
            for n in N_TRUE
        ],
        "shipped_truth": [shipped(outcomes, n, 4, 8, 4 * args.reps, args.confidence, rng) for n in (2, 4)]
        + [shipped(outcomes, n, 24, 24, 4 * args.reps, args.confidence, rng) for n in N_TRUE],
        "seed": args.seed,
    }
    result["seconds"] = time.perf_counter() - start
    write_json(args.out, result)
    print(_table(result))
    print(f"wrote {args.out} in {result['seconds']:.0f} s")


if __name__ == "__main__":
    main()
