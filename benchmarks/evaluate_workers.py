"""The demo's world-model evaluation in one process against several worker processes, side by side.

Each round evaluates the same cells (default: every policy of the shipped suite on one task, the
demo's 4 episodes per cell and batch of 14, so 2 batches) into a fresh store once per worker count,
the order alternating round by round so machine noise hits all counts alike. Reported per count:
the median wall time (`Summary.seconds`: planning, worker start-up, rollouts, judging), and per
round the ratio to one process, with the median of those ratios; also how many verdicts and
stored videos differ from one process's (worker processes run on fewer threads each, and some
small-batch kernels round differently with the thread count).

    python benchmarks/evaluate_workers.py                       # results/evaluate_workers.json
    python benchmarks/evaluate_workers.py --rounds 1 --tasks reach-v3 --policies random --out /tmp/w.json
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from machine import machine
from wpe.cli.args import comma_list
from wpe.demo import demo_configs
from wpe.evaluation.evaluate import evaluate
from wpe.evaluation.store import ResultStore
from wpe.io import write_json
from wpe.policies.suite import SUITE_DIR
from wpe.suite import Suite

ROOT = Path(__file__).resolve().parent
REPO = ROOT.parent
OUT = ROOT / "results" / "evaluate_workers.json"


def run_once(suite: Suite, specs: dict[str, str], args: argparse.Namespace, workers: int) -> dict:
    """One evaluation into a fresh store: its wall time, verdicts and video bytes by episode."""
    _, cfg = demo_configs(suite, specs, args.tasks, args.episodes, args.batch_size, "cpu", workers)
    with tempfile.TemporaryDirectory() as tmp:
        store_path = Path(tmp) / "results.db"
        summary = evaluate(cfg, store_path, progress=False)
        with ResultStore(store_path) as store:
            rows = store.results(env=cfg.env, reward=cfg.reward)
            verdicts = {f"{r.key.policy}|{r.key.task}|{r.key.seed}": r.success for r in rows}
            videos = {f"{r.key.policy}|{r.key.task}|{r.key.seed}": (Path(tmp) / r.video).read_bytes() for r in rows}
    return {
        "seconds": summary.seconds,
        "ran": summary.ran,
        "workers_used": summary.workers,
        "verdicts": verdicts,
        "videos": videos,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--suite", type=Path, default=SUITE_DIR)
    p.add_argument("--tasks", type=comma_list(), default=("reach-v3",))
    p.add_argument("--policies", type=comma_list(), help="suite policy names (default all)")
    p.add_argument("--episodes", type=int, default=4, help="rollouts per (policy, task)")
    p.add_argument("--batch-size", type=int, default=14)
    p.add_argument("--workers", type=comma_list(int), default=(1, 2), help="worker counts; the first is the baseline")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()

    suite = Suite.load(args.suite)
    specs = suite.specs(list(args.policies) if args.policies else None)
    base = args.workers[0]
    seconds: dict[int, list[float]] = {w: [] for w in args.workers}
    ratios: dict[int, list[float]] = {w: [] for w in args.workers[1:]}
    first: dict[int, dict] = {}
    for r in range(args.rounds):
        this = {}
        for w in args.workers[:: 1 if r % 2 == 0 else -1]:
            this[w] = run_once(suite, specs, args, w)
            seconds[w].append(this[w]["seconds"])
            print(f"round {r + 1}: {w} worker(s) {this[w]['seconds']:.1f} s ({this[w]['ran']} episodes)", flush=True)
        for w in ratios:
            ratios[w].append(this[base]["seconds"] / this[w]["seconds"])
        first = first or this
    ref = first[base]
    rows = []
    for w in args.workers:
        run = first[w]
        row = {
            "workers": w,
            "workers_used": run["workers_used"],
            "seconds": seconds[w],
            "median_s": statistics.median(seconds[w]),
            "episodes": run["ran"],
            "verdicts_differing": sum(run["verdicts"][k] != v for k, v in ref["verdicts"].items()),
            "videos_differing": sum(run["videos"][k] != v for k, v in ref["videos"].items()),
        }
        if w in ratios:
            row["speedup_per_round"] = ratios[w]
            row["speedup_median"] = statistics.median(ratios[w])
        rows.append(row)
        print(
            f"{w} worker(s): median {row['median_s']:.1f} s"
            + (f", {row['speedup_median']:.2f}x one process (rounds {ratios[w]})" if w in ratios else "")
            + f"; verdicts differing from {base}: {row['verdicts_differing']}/{row['episodes']}, "
            f"videos {row['videos_differing']}",
            flush=True,
        )
    write_json(
        args.out,
        {
            "machine": machine(),
            "suite": str(args.suite.relative_to(REPO) if args.suite.resolve().is_relative_to(REPO) else args.suite),
            "tasks": list(args.tasks),
            "policies": list(specs),
            "episodes": args.episodes,
            "batch_size": args.batch_size,
            "rounds": args.rounds,
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
