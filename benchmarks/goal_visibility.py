"""Can the success classifier see a reach succeed once the goal is drawn so that it shows? (issue 17)

At 64 px Meta-World's reach goal is a 2 cm red dot beside the red arm, and the shipped classifier
found none of its reach validation successes (docs/evaluation.md). This study re-renders recorded
Meta-World episodes of one task twice, replaying each one's actions from its seed (the physics does
not depend on how a site is drawn): once with Meta-World's own marker, once with
``MetaWorldConfig(goal_marker=R)``. It trains the success classifier with one recipe on each
render's training episodes (validation: the classifier's own hold-out of them) and judges each
render's test episodes with its own classifier. Reported per render: the test episodes' TPR and
FPR at the classifier's threshold, and the AUROC of its scores (threshold-free, so a few test
successes still compare), with how many replays reproduced their recorded outcome.

    python benchmarks/goal_visibility.py --train runs/repro/data --train runs/repro/failure_data \\
        --train runs/repro/reward_data --train runs/repro/reward_val --train runs/repro/heldout_rollouts \\
        --test runs/goal_visibility/bc5000        # results/goal_visibility.json
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import scipy.stats

from machine import machine
from wpe.data import open_dataset
from wpe.data.dataset import DatasetInfo
from wpe.data.native import NativeWriter
from wpe.io import write_json
from wpe.reward.classifier import ClassifierConfig, ClassifierReward, train_classifier
from wpe.reward.validate import validate_reward
from wpe.sim.metaworld import MetaWorldConfig, MetaWorldSim

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "results" / "goal_visibility.json"


def parse_render(text: str) -> dict[str, float]:
    """``default`` or comma-separated ``goal_marker=R`` and ``fovy=DEGREES``: MetaWorldConfig fields."""
    if text == "default":
        return {}
    fields = dict(part.split("=", 1) for part in text.split(","))
    if unknown := set(fields) - {"goal_marker", "fovy"}:
        raise SystemExit(f"--render {text!r}: unknown fields {sorted(unknown)} (goal_marker, fovy)")
    return {k: float(v) for k, v in fields.items()}


def rerender(sources: list[Path], task: str, render: dict[str, float], out: Path) -> dict[str, int]:
    """The labelled episodes of ``task`` in ``sources`` (every split), replayed in Meta-World under
    ``render`` into one dataset at ``out``; counts of episodes and of outcomes that differ. A
    dataset written to the end is not rendered again: its counts, saved beside it, are returned (the
    study resumes)."""
    if (counts := out / "counts.json").is_file():
        return json.loads(counts.read_text())
    sim = MetaWorldSim(MetaWorldConfig(task=task, masks=False, **render))
    writer = NativeWriter(out, DatasetInfo(fps=sim.fps, height=64, width=64, action_dim=4))
    episodes = successes = differ = 0
    for source in sources:
        ds = open_dataset(source)
        for rec in ds.records():
            if rec.task != task or rec.success is None:
                continue
            ep = ds.load(rec.episode_id)
            frames, success = [sim.reset(int(ep.seed)).frame], False
            for action in ep.actions[: sim.config.max_steps]:  # expert data records one action past the limit
                obs, succeeded = sim.step(action)
                frames.append(obs.frame)
                success |= succeeded
            differ += success != ep.success
            episodes, successes = episodes + 1, successes + success
            name = f"train/{source.name}__{rec.episode_id.replace('/', '_')}"
            writer.add(name, replace(ep, frames=np.stack(frames[: len(ep.frames)]), success=success, masks=None))
    writer.finalize()
    sim.close()
    result = {"episodes": episodes, "successes": successes, "outcomes_differing_from_the_recording": differ}
    write_json(out / "counts.json", result)
    return result


def auroc(scores: list[float], labels: list[bool]) -> float | None:
    pos = [s for s, y in zip(scores, labels, strict=True) if y]
    neg = [s for s, y in zip(scores, labels, strict=True) if not y]
    if not pos or not neg:
        return None
    return float(scipy.stats.mannwhitneyu(pos, neg).statistic / (len(pos) * len(neg)))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train", type=Path, action="append", required=True, help="recorded Meta-World dataset")
    p.add_argument("--test", type=Path, action="append", required=True, help="recorded Meta-World dataset")
    p.add_argument("--task", default="reach-v3")
    p.add_argument(
        "--render",
        action="append",
        help="default, or MetaWorldConfig fields such as goal_marker=0.05 (reach's success distance) "
        "and fovy=25 (zoom); repeat (default: default, goal_marker=0.05, goal_marker=0.05,fovy=25)",
    )
    p.add_argument("--work", type=Path, default=REPO / "runs" / "goal_visibility")
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()

    cfg = ClassifierConfig(steps=args.steps, bf16=True, seed=args.seed)  # the shipped recipe's settings
    renders: dict[str, dict] = {}
    for name in args.render or ["default", "goal_marker=0.05", "goal_marker=0.05,fovy=25"]:
        render = parse_render(name)
        work = args.work / name.replace("=", "").replace(",", "_")
        train = rerender(args.train, args.task, render, work / "train")
        test = rerender(args.test, args.task, render, work / "test")
        ckpt = work / "reward.safetensors"
        meta = ClassifierReward.load(ckpt).meta if ckpt.is_file() else train_classifier(work / "train", ckpt, cfg)
        col = validate_reward(ClassifierReward.load(ckpt), [work / "test"], split="*")["columns"][0]
        scores, labels = [v["score"] for v in col["verdicts"]], [v["label"] for v in col["verdicts"]]
        renders[name] = {
            "render": render,
            "train": train,
            "test": test,
            "validation": {k: meta["validation"][k] for k in ("episodes", "positives", "tpr", "fpr", "best_step")},
            "test_rates": {**col["confusion"], "tpr": col["tpr"]["value"], "fpr": col["fpr"]["value"]},
            "test_auroc": auroc(scores, labels),
        }
        print(name, renders[name], flush=True)
    write_json(
        args.out,
        {
            "machine": machine(),
            "task": args.task,
            "train": [str(d) for d in args.train],
            "test": [str(d) for d in args.test],
            "classifier": {"steps": cfg.steps, "seed": cfg.seed, "frames": cfg.frames, "shift": cfg.shift},
            "renders": renders,
        },
    )


if __name__ == "__main__":
    main()
