"""Issue targets for a trained world model: open-loop rollouts of held-out episodes.

Per frame, against the repeat-last-frame baseline: whole-frame MSE, PSNR, SSIM, moving-region
MSE (true frame differs from the last context frame, plus the arm mask), and the same rollouts
under another held-out episode's actions (same task) for action sensitivity. Also the codec
floor (encode -> decode of the true frames). Writes benchmarks/results/world_model_targets.json
and a per-frame plot (one per guidance scale, with --action-guidance W ...). The measurement is
`wpe fidelity`'s (wpe.studies.fidelity and .heldout); this script adds the issue's targets.

    python benchmarks/world_model_targets.py --run RUN --data DIR [--episodes-per-task 5]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from wpe.cli.args import add_sampler_args, sampler_config
from wpe.io import write_json
from wpe.model.run import load_world_model
from wpe.rollout.config import OPEN_LOOP
from wpe.studies.fidelity import FidelityConfig, codec_floor, fidelity, frames_needed, plot_error_vs_time
from wpe.studies.heldout import heldout_episodes
from wpe.studies.swap_reference import check_replayable, simulate_report, swap_reference

RESULTS = Path(__file__).parent / "results"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="test")
    p.add_argument("--episodes-per-task", type=int, default=5)
    p.add_argument("--frames", type=int, default=32)
    add_sampler_args(p.add_argument_group("sampling"), OPEN_LOOP, exclude=("action_guidance",))
    p.add_argument("--weights", choices=["ema", "model"], default="ema")
    p.add_argument(
        "--action-guidance",
        type=float,
        nargs="+",
        default=[1.0],
        metavar="W",
        help="guidance scales to score (each a full fidelity run; needs a model trained with action dropout)",
    )
    p.add_argument(
        "--sim-reference",
        action="store_true",
        help="also replay the swaps in Meta-World: what a perfect or a fully following model would score",
    )
    p.add_argument("--out", default=str(RESULTS / "world_model_targets.json"))
    args = p.parse_args()

    wm = load_world_model(args.run, weights=args.weights)
    base = FidelityConfig(frames=args.frames, sampler=sampler_config(args, OPEN_LOOP))
    episodes = heldout_episodes(wm, args.data, args.split, args.episodes_per_task, frames_needed(base, wm.frame_skip))
    if args.sim_reference:
        check_replayable(episodes)
    simulated = None  # the simulator's replay of the swaps: the same for every scale
    result = {"run": str(args.run), "step": wm.step, "weights": args.weights, "data": str(args.data), "guidance": []}
    out = Path(args.out)
    for w in args.action_guidance:  # same episodes and noise seed for every scale
        start = time.perf_counter()
        report = fidelity(wm, episodes, replace(base, sampler=replace(base.sampler, action_guidance=w)), swap=True)
        seconds = time.perf_counter() - start
        scores = report.to_json()
        summary, per_frame = scores["summary"], scores["per_frame"]
        model_mse, base_mse = np.array(per_frame["model/mse"]), np.array(per_frame["baseline/mse"])
        result["episodes"] = report.episodes
        if "codec_floor" not in result:
            result["codec_floor"] = codec_floor(wm, report.true)
        result["guidance"].append(
            {
                "action_guidance": w,
                "summary": summary,
                "targets": {
                    "moving_mse_ratio (<= 0.5)": summary["moving_mse_ratio"],
                    "whole-frame MSE below baseline from frame 16 on": bool((model_mse[15:] < base_mse[15:]).all()),
                    "first frame from which MSE stays below baseline": int(
                        next((i + 1 for i in range(len(model_mse)) if (model_mse[i:] < base_mse[i:]).all()), -1)
                    ),
                    "action_sensitivity (>= 2)": summary.get("action_sensitivity"),
                },
                "per_frame": per_frame,
                "seconds": seconds,
            }
        )
        if args.sim_reference:
            if simulated is None:
                simulated = simulate_report(wm, episodes, report)
            result["guidance"][-1]["swap_reference"] = swap_reference(wm, episodes, report, simulated)
        write_json(out, result)  # after each scale, so a stopped run keeps what it measured
        suffix = "" if len(args.action_guidance) == 1 else f"_w{w:g}"
        plot_error_vs_time(per_frame, out.with_name(out.stem + suffix + ".png"))
        last = result["guidance"][-1]
        reference = {k: v for k, v in last.get("swap_reference", {}).items() if isinstance(v, (int, float))}
        print(json.dumps({"action_guidance": w, **last["targets"], **reference, "seconds": round(seconds, 1)}))
    print(json.dumps({"codec_floor": result["codec_floor"]}))


if __name__ == "__main__":
    main()
