"""World-model frames/s of few-step settings against the 10-step sampler, interleaved (issue 37).

`benchmarks/few_step.py` reads each setting's speed from its evaluation's summed ``env_s``: one
pass per setting, minutes apart, on a machine whose speed drifts by 20% between calls. Here every
setting runs the same `WorldModelEnv` episode (`rollout.episode_time`: B rollouts from random start
frames, one world-model frame per env step, decoding included, policies and judge left out) once
per round, the settings in turn, over several rounds; reported are each setting's median frames/s
and its ratio to the 10-step teacher's median, and the per-round ratios' range.

Settings are `few_step.py`'s ``SOLVER[+rolling]:STEPS[:RUN]`` (no run: the teacher).

    python benchmarks/few_step_speed.py --setting ddim:1:artifacts/metaworld-5/world_model --setting ddim:1 \\
        --setting ddim:2    # results/few_step_speed.json
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from few_step import BASELINE, Setting, parse_setting
from machine import machine
from rollout import episode_time
from wpe.io import write_json
from wpe.model.run import load_world_model
from wpe.suite import SHIPPED_TEACHER

OUT = Path(__file__).with_name("results") / "few_step_speed.json"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--teacher", type=Path, default=SHIPPED_TEACHER, help="the 10-step run (default: the shipped one's)")
    p.add_argument(
        "--setting", action="append", type=parse_setting, default=[], help="SOLVER[+rolling]:STEPS[:RUN], repeatable"
    )
    p.add_argument("--batch", type=int, default=14, help="rollouts advanced together (the demo's batch)")
    p.add_argument("--frames", type=int, default=16, help="world-model frames per episode")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--precision", default="bf16")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()
    settings = [BASELINE, *args.setting]
    models = {s.run: load_world_model(s.run or args.teacher, "cpu") for s in settings}
    if any(s.solver != "ddim" for s in settings):  # episode_time samples with DDIM
        raise SystemExit("few_step_speed.py times DDIM settings only")
    seconds: dict[Setting, list[float]] = {s: [] for s in settings}
    for r in range(args.rounds + 1):  # round 0 warms up every setting
        for s in settings:
            wm = models[s.run]
            t = episode_time(wm, args.batch, args.frames * wm.frame_skip, 4, args.precision, s.steps, s.rolling)
            if r:
                seconds[s].append(t["seconds_steps"])
            print(f"round {r} {s.name}: {t['seconds_steps']:.1f} s", flush=True)
    frames = args.batch * args.frames
    base = statistics.median(seconds[BASELINE])
    rows = {}
    for s in settings:
        ratios = [b / x for b, x in zip(seconds[BASELINE], seconds[s])]
        rows[s.name] = {
            "seconds": seconds[s],
            "frames_per_s": frames / statistics.median(seconds[s]),
            "speedup": base / statistics.median(seconds[s]),
            "speedup_per_round": [min(ratios), max(ratios)],
        }
        print(f"{s.name:40s} {rows[s.name]['frames_per_s']:6.1f} frames/s  x{rows[s.name]['speedup']:.2f}")
    write_json(
        args.out,
        {
            "teacher": str(args.teacher.resolve()),
            "batch": args.batch,
            "frames": args.frames,
            "rounds": args.rounds,
            "precision": args.precision,
            "threads": torch.get_num_threads(),
            "settings": rows,
            "machine": machine(),
        },
    )


if __name__ == "__main__":
    main()
