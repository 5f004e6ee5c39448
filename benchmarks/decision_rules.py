"""Which decision rule of one success classifier gives world-model values closest to the truth? (issue 35)

A classifier decides at a threshold on its calibrated probability. This study takes one trained
classifier and several rules for choosing that threshold, each from validation videos only: one
threshold for all tasks or one per task (`wpe.reward.classifier.choose_thresholds`), chosen on
true videos, on world-model replays or on both, at a false-alarm cap or none. It then re-decides the
world-model rollouts of a `wpe demo` store from the probabilities stored with them (nothing is
rolled out or judged again) and measures each rule's agreement with the store's true episodes.
It also gives, per task, the AUROC of the probabilities on each kind of validation video: how well
any threshold could separate them.

The demo's cells are the test set: the rules are compared on them, never chosen by them, so
report every rule, not the best one.

    python benchmarks/decision_rules.py --reward runs/mw5-goal/reward.safetensors \\
        --true-val runs/mw5-goal/reward_val --replay-val runs/mw5-goal/replays/reward_val \\
        --store runs/demo_goal/results.db --out benchmarks/results/goal_render_decision_rules.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import scipy.stats

from machine import machine
from wpe.data.formats import open_datasets
from wpe.evaluation.agreement import agreement
from wpe.evaluation.evaluate import SIM_REWARD
from wpe.evaluation.store import ResultStore
from wpe.io import write_json
from wpe.reward.classifier import ClassifierReward, choose_thresholds, source_episode

# name -> (validation kinds, thresholds: "pooled" for all tasks, "own" per task, "crossfit" per task
# where cross-fitting says it beats the pooled one; false-alarm cap)
RULES = {
    "one threshold for all tasks, true + replays, FPR <= 0.1": (("true", "replays"), "pooled", 0.1),
    "per task, true + replays, FPR <= 0.1": (("true", "replays"), "own", 0.1),
    "per task where cross-fitting favours it, true + replays, FPR <= 0.1 (the recipe's)": (
        ("true", "replays"),
        "crossfit",
        0.1,
    ),
    "per task, true videos, FPR <= 0.1": (("true",), "own", 0.1),
    "per task, replays, FPR <= 0.1": (("replays",), "own", 0.1),
    "per task, replays, FPR <= 0.2": (("replays",), "own", 0.2),
    "per task, true + replays, no cap": (("true", "replays"), "own", 1.0),
}


def scores(reward: ClassifierReward, path: Path) -> tuple[np.ndarray, ...]:
    """(task, label, probability, source episode) of every labelled episode of a dataset."""
    ds = open_datasets([path], match=())
    tasks, labels, probs, groups = [], [], [], []
    for rec in (r for r in ds.records() if r.success is not None):
        ep = ds.load(rec.episode_id)
        (verdict,) = reward.judge_many([ep.frames], [ep.instruction], [ep.task])
        tasks.append(ep.task)
        labels.append(bool(rec.success))
        probs.append(verdict.score)
        groups.append(source_episode(rec.episode_id))
    return np.array(tasks), np.array(labels), np.array(probs), np.array(groups)


def _num(x: float) -> float | None:
    return None if np.isnan(x) else float(x)  # a task whose WPE values are all one: no rank correlation


def auroc(labels: np.ndarray, probs: np.ndarray) -> float | None:
    """The probability that a success scores above a failure (ties half), None without both."""
    pos, neg = probs[labels], probs[~labels]
    if not len(pos) or not len(neg):
        return None
    return float(scipy.stats.mannwhitneyu(pos, neg).statistic / (len(pos) * len(neg)))


def _separation(task: np.ndarray, labels: np.ndarray, probs: np.ndarray) -> dict:
    return {"successes": int(labels[task].sum()), "videos": int(task.sum()), "auroc": auroc(labels[task], probs[task])}


def thresholds(val: dict[str, tuple], kinds: tuple[str, ...], which: str, cap: float, tasks: list[str]):
    """Each task's threshold under one rule, the classifier's own choice (`choose_thresholds`) on
    the validation videos of ``kinds``: its pooled threshold for every task, or each task's own
    (every one, or those cross-fitting favours)."""
    t, y, p, g = (np.concatenate([val[k][i] for k in kinds]) for i in range(4))
    ids = np.array([tasks.index(x) for x in t])
    pooled, own = choose_thresholds(p, y, ids, tasks, cap, list(g) if which == "crossfit" else None)
    return {task: pooled if which == "pooled" else own.get(task, pooled) for task in tasks}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reward", required=True, help="the classifier checkpoint the demo judged with")
    ap.add_argument("--true-val", required=True, help="validation dataset of true videos")
    ap.add_argument("--replay-val", required=True, help="the world model's replays of them")
    ap.add_argument("--store", help="a `wpe demo` store judged by --reward (without: only the AUROC)")
    ap.add_argument("--run-id", default="demo")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    reward = ClassifierReward.load(args.reward, "cpu")
    tasks = list(reward.meta["tasks"])
    val = {"true": scores(reward, Path(args.true_val)), "replays": scores(reward, Path(args.replay_val))}
    separation = {kind: {t: _separation(tk == t, y, p) for t in tasks} for kind, (tk, y, p, _) in val.items()}
    for kind, per_task in separation.items():
        print(
            f"AUROC on {kind}: "
            + ", ".join(f"{t} {v['auroc']:.2f} ({v['successes']}/{v['videos']})" for t, v in per_task.items())
        )
    if args.store is None:
        write_json(Path(args.out), {"machine": machine(), "args": vars(args), "validation_auroc": separation})
        return
    with ResultStore(args.store, readonly=True) as store:
        true = store.outcomes("metaworld", SIM_REWARD, args.run_id)
        rows = [r for r in store.results(run_id=args.run_id, status="ok") if r.key.env != "metaworld"]
    if {r.key.reward for r in rows} != {f"classifier:{Path(args.reward).resolve()}"}:
        raise SystemExit(f"{args.store}: its world-model episodes were not all judged by {args.reward}")
    results = {}
    for name, (kinds, which, cap) in RULES.items():
        cut = thresholds(val, kinds, which, cap, tasks)
        wpe: dict[tuple[str, str], list[float]] = {}
        for r in rows:
            wpe.setdefault((r.key.policy, r.key.task), []).append(float(r.score >= cut[r.key.task]))
        a = agreement(wpe, {c: true[c] for c in wpe}, n_boot=1000)
        policies = sorted({p for p, _ in wpe})
        per_policy = scipy.stats.spearmanr(
            [np.mean([np.mean(wpe[p, t]) for t in tasks]) for p in policies],
            [np.mean([np.mean(true[p, t]) for t in tasks]) for p in policies],
        ).statistic
        results[name] = {
            "thresholds": cut,
            "pooled": {m: a.pooled[m].value for m in ("spearman", "mae", "mmrv", "bias")},
            "per_policy_spearman": float(per_policy),
            "per_task_spearman": {t: _num(a.per_task[t]["spearman"].value) for t in tasks},
        }
        pooled = results[name]["pooled"]
        print(
            f"{name}: pooled Spearman {pooled['spearman']:.3f}, MAE {pooled['mae']:.3f}, MMRV {pooled['mmrv']:.3f}, "
            f"bias {pooled['bias']:+.3f}; per policy {per_policy:.2f}; per task "
            + ", ".join(
                f"{t} {v if v is None else round(v, 2)}" for t, v in results[name]["per_task_spearman"].items()
            ),
            flush=True,
        )
    rollouts = sorted({len(v) for v in wpe.values()})
    write_json(
        Path(args.out),
        {
            "machine": machine(),
            "args": vars(args),
            "world_model_rollouts_per_cell": rollouts,
            "validation_auroc": separation,
            "rules": results,
        },
    )


if __name__ == "__main__":
    main()
