"""Collection throughput: frames/s with rendering + masks, rendering only, and physics only.

Each mode runs the same expert episodes on the same seeds, interleaved round by round so
machine noise hits all modes alike; we report medians and ratios to the physics-only mode.
Also times `wpe collect` end to end with 1 and 2 workers. Results: benchmarks/results/collect.json.

    python benchmarks/collect.py [--episodes 3] [--rounds 3] [--steps 150]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

from wpe.collect import CollectConfig, collect, run_episode  # noqa: E402
from wpe.io import write_json  # noqa: E402
from wpe.policies.scripted import ExpertPolicy  # noqa: E402
from wpe.sim.metaworld import MetaWorldConfig, MetaWorldSim  # noqa: E402

TASKS = ("reach-v3", "push-v3", "pick-place-v3", "drawer-open-v3", "button-press-v3")
OUT = Path(__file__).parent / "results" / "collect.json"


def physics_only(sim: MetaWorldSim, policy: ExpertPolicy, seed: int, steps: int) -> None:
    """The same episode without any rendering: the floor the renderer adds to."""
    env = sim._env  # benchmark-only access: the adapter always renders
    env.seed(seed)
    state, _ = env.reset()
    policy.reset()
    for _ in range(steps):
        state, *_ = env.step(policy.act(type("O", (), {"state": state})()))


def time_mode(mode: str, sims: dict, episodes: int, steps: int) -> float:
    frames = 0
    start = time.perf_counter()
    for task in TASKS:
        sim = sims[mode == "render+masks"][task]
        for seed in range(episodes):
            policy = ExpertPolicy(task, noise=0.1, seed=seed)
            if mode == "physics":
                physics_only(sim, policy, seed, steps)
            else:
                run_episode(sim, policy, seed, steps)
            frames += steps + 1
    return frames / (time.perf_counter() - start)


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=2, help="episodes per task per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--steps", type=int, default=150)
    args = p.parse_args()
    sims = {
        masks: {t: MetaWorldSim(MetaWorldConfig(task=t, max_steps=args.steps, masks=masks)) for t in TASKS}
        for masks in (True, False)
    }
    modes = ("render+masks", "render", "physics")
    fps: dict[str, list[float]] = {m: [] for m in modes}
    for _ in range(args.rounds):
        for m in modes:
            fps[m].append(time_mode(m, sims, args.episodes, args.steps))
    for group in sims.values():
        for sim in group.values():
            sim.close()

    e2e = {}
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            cfg = CollectConfig(
                env="metaworld", tasks=TASKS, noise=(0.1,), episodes=2, max_steps=args.steps, workers=workers
            )
            r = collect(cfg, d, progress=False)
            e2e[f"workers={workers}"] = r.frames / r.seconds

    med = {m: statistics.median(v) for m, v in fps.items()}
    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "settings": {"resolution": 64, "camera": "corner2", "steps": args.steps, "tasks": TASKS, "rounds": args.rounds},
        "frames_per_s_single_process_median": med,
        "frames_per_s_rounds": fps,
        "ratio_to_physics_only": {m: med[m] / med["physics"] for m in modes},
        "collect_end_to_end_frames_per_s": e2e,
    }
    write_json(OUT, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
