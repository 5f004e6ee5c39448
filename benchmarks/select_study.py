"""How many true rollouts `wpe select` (LUCB) needs to name the best policy, against uniform
allocation under the same anytime bounds and stopping rule, and how often it is right.

1. Synthetic Bernoulli arms of known gaps: for each instance, ``--reps`` selections per rule
   (LUCB without a prior, with the true values as the prior, with the reversed prior; uniform
   allocation), each with a budget large enough never to bind. Reported: the fraction that named
   an epsilon-best arm, the rollouts used (mean, median, 90th percentile), LUCB's saving over
   uniform, and the plug-in estimate of uniform's cost that `wpe select` prints (at the means
   LUCB measured) beside what uniform allocation actually spent.
2. The shipped metaworld-5 truth (``artifacts/metaworld-5/truth.json``: 8 true episodes per
   (policy, task) cell, 7 policies x 5 tasks), pooled over the tasks as `wpe select` pools
   them. First what select concludes from the 8 stored rounds alone. Then a bootstrap world in
   which the 8 scenes are the whole scene distribution: round j of every policy is one scene
   drawn at random (the same for all policies: common random numbers), its value the policy's
   mean outcome over the 5 tasks on that scene; the shipped world model's values
   (docs/evaluation.md, fine-tuned model) serve as the prior.

Usage: python benchmarks/select_study.py [--reps 100] [--suite-reps 30]
Results: benchmarks/results/select_study.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from wpe.evaluation.select import SelectConfig, Selection, SimulatedArms, select_best
from wpe.io import write_json
from wpe.policies.suite import SUITE_DIR

OUT = Path(__file__).with_name("results") / "select_study.json"
NEVER_BINDS = 10**7
# name: (success rates, epsilon); arm 0 is the best.
INSTANCES = {
    "one clear best (gap 0.3)": ((0.9, 0.6, 0.5, 0.3), 0.0),
    "close top two (gap 0.1)": ((0.7, 0.6, 0.4, 0.3, 0.2), 0.0),
    "ten arms (gap 0.15)": ((0.8, 0.65, 0.6, 0.55, 0.5, 0.45, 0.4, 0.3, 0.2, 0.1), 0.0),
    "two near-equal, epsilon 0.05": ((0.7, 0.68, 0.4, 0.3), 0.05),
}
# World-model values of the suite's policies (docs/evaluation.md: the fine-tuned, shipped model).
SUITE_PRIOR = {"bc-0150": 0.50, "bc-0400": 0.65, "bc-1000": 0.75, "bc-3000": 0.75, "bc-3000+noise0.3": 0.75,
               "bc-3000+noise0.6": 0.70, "random": 0.20}  # fmt: skip


def _summary(runs: list[Selection], values: np.ndarray, epsilon: float, seconds: float) -> dict:
    used = np.array([r.rollouts for r in runs])
    right = [values[r.best] >= values.max() - epsilon for r in runs]
    return {
        "correct": float(np.mean(right)),
        "identified": float(np.mean([r.identified for r in runs])),
        "rollouts_mean": float(used.mean()),
        "rollouts_median": float(np.median(used)),
        "rollouts_p90": float(np.quantile(used, 0.9)),
        "rounds_mean_per_arm": [float(x) for x in np.mean([r.rounds for r in runs], axis=0)],
        "uniform_plugin_median": float(np.median([r.uniform_rollouts or np.nan for r in runs])),
        "seconds": round(seconds, 1),
    }


def compare_rules(draw_for_rep, values: np.ndarray, names: tuple[str, ...], cost: int, prior: list[float],
                  epsilon: float, confidence: float, reps: int) -> dict:  # fmt: skip
    """Every rule on the same draws: rep r of every rule sees the same rounds of every arm."""
    variants = {
        "lucb": ("lucb", None),
        "lucb, true prior": ("lucb", prior),
        "lucb, reversed prior": ("lucb", [1 - p for p in prior]),
        "uniform": ("uniform", None),
    }
    out = {}
    for name, (rule, p) in variants.items():
        cfg = SelectConfig(budget=NEVER_BINDS, confidence=confidence, epsilon=epsilon, rule=rule)
        start = time.perf_counter()
        runs = [select_best(SimulatedArms(names, draw_for_rep(r), cost), cfg, p) for r in range(reps)]
        out[name] = _summary(runs, values, epsilon, time.perf_counter() - start)
        print(f"  {name}: {json.dumps(out[name])}", flush=True)
    out["lucb_saving_vs_uniform"] = 1 - out["lucb"]["rollouts_mean"] / out["uniform"]["rollouts_mean"]
    return out


def synthetic(reps: int, confidence: float) -> dict:
    out = {}
    for name, (means, epsilon) in INSTANCES.items():
        print(name, flush=True)
        values = np.array(means)

        def draw_for_rep(r: int, means=means):
            u = np.random.default_rng(r).random((len(means), 200_000))
            return lambda i, j: float(u[i, j] < means[i])

        names = tuple(f"p={m}" for m in means)
        result = compare_rules(draw_for_rep, values, names, 1, list(means), epsilon, confidence, reps)
        out[name] = {"means": list(means), "epsilon": epsilon, **result}
    return out


def suite(reps: int, confidence: float) -> dict:
    truth = json.loads((SUITE_DIR / "truth.json").read_text())["episodes"]
    policies = sorted({e["policy"] for e in truth})
    tasks = sorted({e["task"] for e in truth})
    seeds = sorted({e["index"] for e in truth})
    success = np.zeros((len(policies), len(tasks), len(seeds)))
    for e in truth:
        success[policies.index(e["policy"]), tasks.index(e["task"]), e["index"]] = e["success"]
    rounds = success.mean(axis=1)  # (policy, scene): the round value, pooled over the tasks
    values = rounds.mean(axis=1)
    names, prior = tuple(policies), [SUITE_PRIOR[p] for p in policies]
    cost = len(tasks)

    # What the 8 stored rounds say, as `wpe select` reads them from a store holding the truth.
    stored = SimulatedArms(names, lambda i, j: None, cost, values=[list(r) for r in rounds])
    as_stored = {}
    for level in (confidence, 0.5):
        s = select_best(stored, SelectConfig(budget=rounds.size * cost, confidence=level))
        as_stored[f"confidence {level}"] = {
            "identified": s.identified,
            "leader": s.best_name,
            "confidence_reached": s.confidence_reached,
            "not_ruled_out": [names[j] for j in s.unresolved],
            "bounds": {n: [round(lo, 3), round(hi, 3)] for n, lo, hi in zip(names, s.low, s.high)},
            "paired": asdict(s.paired) if s.paired else None,
            "uniform_plugin": s.uniform_rollouts,
        }
    print("stored rounds:", json.dumps(as_stored, default=str), flush=True)

    def draw_for_rep(r: int):
        scene = np.random.default_rng(r).integers(0, len(seeds), size=200_000)
        return lambda i, j: float(rounds[i, scene[j]])

    out = {"policies": policies, "values": values.tolist(), "prior": prior, "as_stored": as_stored}
    for epsilon in (0.0, 0.1):
        print(f"suite bootstrap world, epsilon {epsilon}", flush=True)
        out[f"bootstrap epsilon {epsilon}"] = compare_rules(
            draw_for_rep, values, names, cost, prior, epsilon, confidence, reps
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=100, help="selections per rule on each synthetic instance")
    parser.add_argument("--suite-reps", type=int, default=30, help="selections per rule in the suite's bootstrap world")
    parser.add_argument("--confidence", type=float, default=0.9)
    args = parser.parse_args()
    start = time.perf_counter()
    result = {
        "confidence": args.confidence,
        "reps": args.reps,
        "suite_reps": args.suite_reps,
        "machine": platform.machine(),
        "synthetic": synthetic(args.reps, args.confidence),
        "suite": suite(args.suite_reps, args.confidence),
    }
    result["seconds"] = round(time.perf_counter() - start, 1)
    write_json(OUT, result)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
