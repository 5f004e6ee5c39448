"""What a few true rollouts buy on the shipped metaworld-5 suite: PPI, PPI++ and cross-policy
calibration against the world model alone and the true rollouts alone.

Reads a results store holding, for every (policy, task) cell, world-model rollouts and true
rollouts of the same seeds (``wpe demo --episodes 8 --out DIR`` makes one: 8 world-model rollouts
per cell on seeds 1000-1007, beside the shipped 8 true ones). Then, with n = 1, 2, 4 true rollouts
per cell drawn at random from the paired seeds (many repetitions), every estimator is scored
against the full truth (all 8 true episodes of the cell): absolute error per cell and per policy
(mean over tasks), coverage of the 95% intervals of the per-policy values, and the effective
sample size gain. The full truth is itself an 8-episode estimate that contains the n drawn ones,
so the true-only errors are slightly flattered and coverage is measured against a noisy target.

Cross-policy calibration is scored leaving one policy out: each policy's values predicted from
the other six policies' full truth on every task.

Last, a synthetic world model of known quality on the same cells: the true outcome of each
episode is drawn from the cell's true value, the world model's verdict equals it with
probability ``agree`` and is otherwise drawn from the cell's world-model value, so the per-episode
correlation grows with ``agree`` while the bias of the disagreeing verdicts stays that of the shipped
world model. It shows how the gain of PPI++ grows with the correlation and the number N of
world-model rollouts.

Usage: python benchmarks/calibration_study.py --store demo8/results.db [--reps 400]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

from wpe.evaluation.calibrate import Calibration, PairedCell, calibrate, cross_policy, paired_cells, ppi
from wpe.evaluation.evaluate import SIM_REWARD
from wpe.io import write_json
from wpe.policies.suite import SUITE_DIR
from wpe.suite import Suite

ESTIMATORS = ("wpe", "true", "ppi", "ppi++")  # "wpe": the world-model rollouts alone
OUT = Path(__file__).with_name("results") / "calibration_study.json"


def _scores(cal: Calibration, cell_truth: dict, policy_truth: dict) -> dict[str, dict[str, list]]:
    """Absolute errors and interval hits of every estimator, per cell and per policy."""
    out: dict[str, dict[str, list]] = {k: {e: [] for e in ESTIMATORS} for k in ("cell", "policy")}
    hits: dict[str, dict[str, list]] = {k: {e: [] for e in ESTIMATORS[1:]} for k in ("cell", "policy")}
    for scope, estimates, truth in (("cell", cal.per_cell, cell_truth), ("policy", cal.per_policy, policy_truth)):
        for key, methods in estimates.items():
            wpe = cal.wpe[key] if scope == "cell" else np.mean([v for (p, _), v in cal.wpe.items() if p == key])
            out[scope]["wpe"].append(abs(wpe - truth[key]))
            for e, est in methods.items():
                out[scope][e].append(abs(est.value - truth[key]))
                if math.isfinite(est.low):
                    hits[scope][e].append(est.low <= truth[key] <= est.high)
    return {"abs_error": out, "covered": hits}


def _summary(runs: list[dict], gains: list[float], lams: list[float]) -> dict:
    mean = lambda x: float(np.mean(x)) if len(x) else None  # noqa: E731
    merged = {kind: {scope: {e: [v for r in runs for v in r[kind][scope][e]] for e in runs[0][kind][scope]}
                     for scope in ("cell", "policy")} for kind in ("abs_error", "covered")}  # fmt: skip
    return {
        "mae": {scope: {e: mean(v) for e, v in d.items()} for scope, d in merged["abs_error"].items()},
        "coverage": {scope: {e: mean(v) for e, v in d.items()} for scope, d in merged["covered"].items()},
        "ppi++_gain_policy_median": float(np.median(gains)) if gains else None,
        "ppi++_lambda_mean": mean(lams),
    }


def _truths(cells: dict) -> tuple[dict, dict]:
    truth = {c: float(np.mean(list(x.true.values()))) for c, x in cells.items()}
    tasks = sorted({t for _, t in cells})
    return truth, {p: float(np.mean([truth[p, t] for t in tasks])) for p in sorted({p for p, _ in cells})}


def _gain(cal: Calibration, n: int) -> list[float]:
    return [d["ppi++"].ess / n for d in cal.per_policy.values() if math.isfinite(d["ppi++"].ess)]


def subsample_study(cells: dict, n: int, reps: int, rng: np.random.Generator) -> dict:
    """Each estimator's errors with n true rollouts per cell drawn from the paired seeds."""
    cell_truth, policy_truth = _truths(cells)
    runs, gains, lams = [], [], []
    for _ in range(reps):
        drawn = {}
        for c, x in cells.items():
            seeds = rng.choice(x.paired, size=n, replace=False)
            drawn[c] = PairedCell(x.wpe, {int(s): x.true[int(s)] for s in seeds})
        cal = calibrate(drawn)
        runs.append(_scores(cal, cell_truth, policy_truth))
        gains += _gain(cal, n)
        lams.append(cal.pooled["ppi++"].lam)
    return {"n_true_per_cell": n, **_summary(runs, gains, lams)}


def cross_policy_study(cells: dict) -> dict:
    """Each policy's values from the other policies' full truth, task by task."""
    wpe = {c: float(np.mean(list(x.wpe.values()))) for c, x in cells.items()}
    truth = {c: float(np.mean(list(x.true.values()))) for c, x in cells.items()}
    policies = sorted({p for p, _ in cells})
    raw, calibrated, covered = [], [], []
    for held in policies:
        cp = cross_policy(wpe, {c: v for c, v in truth.items() if c[0] != held})
        for c, v in cp.values.items():
            raw.append(abs(wpe[c] - truth[c]))
            calibrated.append(abs(v - truth[c]))
            covered.append(abs(v - truth[c]) <= cp.half_width)
    return {"mae_cell_wpe": float(np.mean(raw)), "mae_cell_calibrated": float(np.mean(calibrated)),
            "coverage_cell": float(np.mean(covered))}  # fmt: skip


def synthetic_study(cells: dict, agree: float, n: int, N: int, reps: int, rng: np.random.Generator) -> dict:
    """The estimators on a world model whose verdicts match the truth with probability ``agree``
    (else drawn from the shipped world model's value of the cell)."""
    cell_truth, policy_truth = _truths(cells)
    wpe = {c: float(np.mean(list(x.wpe.values()))) for c, x in cells.items()}
    runs, gains, lams, rho = [], [], [], []
    for _ in range(reps):
        drawn = {}
        for c in cells:
            y = rng.random(N) < cell_truth[c]
            f = np.where(rng.random(N) < agree, y, rng.random(N) < wpe[c])
            drawn[c] = PairedCell(dict(enumerate(f.astype(float))), dict(enumerate(y[:n].astype(float))))
        cal = calibrate(drawn)
        runs.append(_scores(cal, cell_truth, policy_truth))
        gains += _gain(cal, n)
        lams.append(cal.pooled["ppi++"].lam)
        rho.append(cal.pooled["ppi++"].rho)
    return {"agree": agree, "n_true_per_cell": n, "n_wpe_per_cell": N, "rho_mean": float(np.nanmean(rho)),
            **_summary(runs, gains, lams)}  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True, help="results store with paired world-model and true rollouts")
    ap.add_argument("--reps", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args()
    suite = Suite.load(SUITE_DIR)
    start = time.perf_counter()
    cells = paired_cells([args.store], (suite.env, suite.reward), ("metaworld", SIM_REWARD), run_id="demo")
    short = {c: len(x.paired) for c, x in cells.items() if len(x.paired) < 4}
    if short:
        raise SystemExit(f"cells with fewer than 4 paired seeds: {short}")
    rng = np.random.default_rng(args.seed)
    result = {
        "store": args.store,
        "cells": len(cells),
        "wpe_per_cell": sorted({len(x.wpe) for x in cells.values()}),
        "true_per_cell": sorted({len(x.true) for x in cells.values()}),
        "paired_correlation": ppi(list(cells.values())).rho,
        "subsample": [subsample_study(cells, n, args.reps, rng) for n in (1, 2, 4)],
        "cross_policy": cross_policy_study(cells),
        "synthetic": [
            synthetic_study(cells, agree, 4, N, args.reps // 2, rng) for N in (8, 64) for agree in (0.0, 0.5, 0.8, 0.95)
        ],
        "reps": args.reps,
        "seed": args.seed,
    }
    result["seconds"] = time.perf_counter() - start
    write_json(args.out, result)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
