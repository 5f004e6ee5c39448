"""Does the shipped suite rank policies it was not built from as well as its own? (issue 35)

The suite's world model and classifier were trained on rollouts of its own seven policies
(`wpe reproduce`'s ``reward_data``, ``failure_data`` and ``reward_bc`` stages). Policies of the same
family that never produced a training frame test whether its values carry over: other noise levels
of bc-3000 and other checkpoints of the same behaviour-cloning run (``artifacts/outside-policies``:
the recipe's BC run, re-trained with two more checkpoints; its 150/400/1000/3000-step checkpoints
are bit-identical to the suite's).

The study is `wpe demo --verify-truth` on a copy of the suite description that lists both sets:
every policy's true values measured again in Meta-World (the suite's 24 scenes per cell, in the
world model's render) and its world-model values from the suite's seeds. It reports the demo's
agreement figures for the suite's own policies, for the outside ones and for all together; the
per-policy table (mean over tasks); bc-3000's noise curve (the paper's Table 4, with the outside
noise levels between the suite's); and whether the re-measured truth of the suite's own cells equals
its shipped ``truth.json`` episode for episode (what ``--verify-truth`` promises).

    python benchmarks/outside_policies.py --out runs/outside [--episodes 4]

Results: benchmarks/results/outside_policies.json (and .md beside it). Resumable: the demo's
store is reused.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import scipy.stats

from machine import machine
from wpe.demo import RUN_ID, run_demo
from wpe.evaluation.agreement import Agreement, agreement, format_table
from wpe.evaluation.evaluate import SIM_REWARD
from wpe.evaluation.store import ResultStore
from wpe.io import write_json
from wpe.policies.suite import SUITE_DIR
from wpe.suite import Suite

REPO = Path(__file__).resolve().parents[1]
OUTSIDE_DIR = REPO / "artifacts" / "outside-policies"
OUT = Path(__file__).with_name("results") / "outside_policies.json"
# name -> spec: noise levels between the suite's, and checkpoints between its training budgets.
OUTSIDE = {
    "bc-0700": f"bc:{OUTSIDE_DIR}/bc-0700.safetensors",
    "bc-2000": f"bc:{OUTSIDE_DIR}/bc-2000.safetensors",
    "bc-3000+noise0.15": "noise(0.15):bc:{root}/policies/bc-3000.safetensors",
    "bc-3000+noise0.45": "noise(0.45):bc:{root}/policies/bc-3000.safetensors",
}
NOISE_CURVE = ("bc-3000", "bc-3000+noise0.15", "bc-3000+noise0.3", "bc-3000+noise0.45", "bc-3000+noise0.6")


def variant_suite(shipped: Path, out: Path) -> Suite:
    """A suite directory at ``out`` that shares the shipped one's world model, classifier and
    policies and lists the outside policies beside its own (no truth: it is measured)."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("world_model", "reward.safetensors", "policies"):
        if not (out / name).exists():
            (out / name).symlink_to((shipped / name).resolve())
    description = json.loads((shipped / "suite.json").read_text())
    description["policies"] = {**description["policies"], **OUTSIDE}
    (out / "suite.json").write_text(json.dumps(description, indent=2))
    return Suite.load(out)


def per_policy(result: Agreement, names: list[str]) -> dict:
    """The agreement's per-policy means over tasks, their Spearman, ties and whether the true best leads."""
    # Rounded, so that equal means summed in another order tie, and a gap of exactly 0.1 is not "more".
    w = np.round([result.wpe_policy[n].value for n in names], 9)
    v = np.round([result.true_policy[n].value for n in names], 9)
    ties = [(a, b) for i, a in enumerate(names) for j, b in enumerate(names)
            if i < j and w[i] == w[j] and abs(v[i] - v[j]) > 0.1]  # fmt: skip
    best = names[int(np.argmax(v))]
    return {
        "values": {n: {"wpe": float(a), "true": float(b)} for n, a, b in zip(names, w, v)},
        "spearman": float(scipy.stats.spearmanr(w, v).statistic),
        "ties_over_0.1": ties,
        "true_best": best,
        "true_best_first_alone": bool(w[names.index(best)] == w.max() and (w == w.max()).sum() == 1),
    }


def scope(wpe: dict, true: dict, names: list[str], tasks: list[str]) -> dict:
    """The demo's agreement figures over the cells of ``names``."""
    cells = {(n, t) for n in names for t in tasks}
    result = agreement({c: wpe[c] for c in cells}, {c: true[c] for c in cells})
    d = result.to_dict()
    return {
        "table": format_table(result),
        "pooled": d["pooled"],
        "per_task": {t: d["per_task"][t]["spearman"] for t in result.tasks},
        "per_policy": per_policy(result, names),
        "rollout_ceiling": d["rollout_ceiling"],
    }


def truth_replicated(shipped: Path, store: ResultStore, specs: dict[str, str]) -> dict:
    """How many of the shipped true episodes the re-measured ones equal (policy, task, seed)."""
    name_of = {s: n for n, s in specs.items()}
    rows = store.results(env="metaworld", reward=SIM_REWARD, run_id=RUN_ID)
    measured = {(name_of[r.key.policy], r.key.task, r.key.seed): r.success for r in rows if r.key.policy in name_of}
    shipped_rows = json.loads((shipped / "truth.json").read_text())["episodes"]
    same = [measured.get((e["policy"], e["task"], e["seed"])) == e["success"] for e in shipped_rows]
    return {"shipped_episodes": len(shipped_rows), "equal": int(sum(same))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="work directory (the variant suite and the demo's store)")
    p.add_argument("--suite", default=str(SUITE_DIR))
    p.add_argument("--episodes", type=int, default=4, help="world-model rollouts per cell (the demo's)")
    p.add_argument("--results", default=str(OUT))
    args = p.parse_args()
    shipped, work = Path(args.suite), Path(args.out)
    suite = variant_suite(shipped, work / "suite")
    start = time.perf_counter()
    demo = run_demo(work / "demo", episodes=args.episodes, verify_truth=True, suite_dir=suite.root)
    seconds = time.perf_counter() - start

    specs = suite.specs()
    name_of = {s: n for n, s in specs.items()}
    with ResultStore(work / "demo" / "results.db") as store:

        def outcomes(env: str, reward: str) -> dict:
            return {(name_of[p], t): x for (p, t), x in store.outcomes(env, reward, RUN_ID).items() if p in name_of}

        wpe, true = outcomes(suite.env, suite.reward), outcomes("metaworld", SIM_REWARD)
        replicated = truth_replicated(shipped, store, specs)
    own = [n for n in suite.policies if n not in OUTSIDE]
    tasks = list(suite.tasks)
    scopes = {
        "own": scope(wpe, true, own, tasks),
        "outside": scope(wpe, true, list(OUTSIDE), tasks),
        "all": scope(wpe, true, list(suite.policies), tasks),
    }
    noise = {n: scopes["all"]["per_policy"]["values"][n] for n in NOISE_CURVE}
    results = {
        "machine": machine(),
        "episodes": args.episodes,
        "true_episodes": suite.true_episodes,
        "seconds": seconds,
        "demo_seconds_world_model": demo["seconds"],
        "outside": OUTSIDE,
        "scopes": scopes,
        "noise_curve": noise,
        "truth_replicated": replicated,
    }
    write_json(args.results, results)
    lines = [f"# Policies the suite was not built from ({args.episodes} world-model rollouts per cell)", ""]
    for name, s in results["scopes"].items():
        pp = s["per_policy"]
        lines += [f"## {name}", "", s["table"], ""]
        lines += [
            f"Per policy (mean over tasks): Spearman {pp['spearman']:.3f}; true best {pp['true_best']}, ranked "
            f"first alone: {pp['true_best_first_alone']}; ties of policies > 0.1 apart: {pp['ties_over_0.1']}",
            "",
        ]
    lines += ["## bc-3000's noise curve (mean over tasks)", "", "| policy | WPE | true |", "|---|---|---|"]
    lines += [f"| {n} | {v['wpe']:.3f} | {v['true']:.3f} |" for n, v in noise.items()]
    lines += ["", f"Re-measured truth equal to the shipped truth.json: {replicated['equal']} of "
              f"{replicated['shipped_episodes']} episodes."]  # fmt: skip
    Path(args.results).with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
