"""Does a zoomed camera keep every task's motion in frame? (issue 17)

A goal that shows at 64 px needs the camera zoomed in (fovy 25 instead of 40, docs/evaluation.md),
which a suite rebuild would render every task with. This measures what leaves the frame: for every
recorded step of Meta-World episodes with simulator states (`wpe collect`'s), the hand, the task's
object and its goal are projected into the fixed camera at each field of view asked
(`MetaWorldSim.project`; the trajectories do not depend on the render). Reported per task and
field of view: the share of steps at which each point is inside the frame with ``--margin``
pixels to spare, the share of episodes at which it is at every step, and the closest it came to
the frame's edge (pixels, negative outside).

    python benchmarks/zoom_framing.py --data runs/framing/expert --data runs/framing/random \\
        --data runs/framing/bc --fovy 40 --fovy 30 --fovy 25 --fovy 20 --fovy 15   # results/zoom_framing.json

(``wpe collect ... --seed 1000`` makes the first two; ``wpe evaluate --env metaworld ... --record``
the third, policy rollouts with their states.)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from machine import machine
from wpe.data import open_dataset
from wpe.io import write_json
from wpe.sim.metaworld import MetaWorldConfig, MetaWorldSim

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "benchmarks" / "results" / "zoom_framing.json"
# Where Meta-World's 39-dim observation keeps each point (m, world frame).
POINTS = {"hand": slice(0, 3), "object": slice(4, 7), "goal": slice(36, 39)}


def to_edge(pixels: np.ndarray, resolution: int) -> np.ndarray:
    """(N,) pixels from each pixel centre (N, 2) to the nearest frame edge, negative outside (NaN,
    behind the camera, is -inf)."""
    edge = np.minimum(pixels + 0.5, resolution - 0.5 - pixels).min(axis=1)
    return np.where(np.isnan(edge), -np.inf, edge)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, action="append", required=True, help="Meta-World dataset with states")
    p.add_argument("--fovy", type=float, action="append", help="field of view in degrees; repeat (default 40, 25)")
    p.add_argument("--margin", type=float, default=1.0, help="pixels a point must stay inside the frame")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()
    fovys = args.fovy or [40.0, 25.0]

    sims: dict[str, MetaWorldSim] = {}
    # (task, fovy, point) -> per episode, the distance to the frame's edge at each step
    seen: dict[tuple[str, float, str], list[np.ndarray]] = {}
    episodes: dict[str, dict[str, int]] = {}
    for source in args.data:
        ds = open_dataset(source)
        for rec in ds.records():
            ep = ds.load(rec.episode_id)
            if ep.states is None:
                raise SystemExit(f"{source}: episode {rec.episode_id} has no simulator states")
            if ep.task not in sims:
                info = ds.info
                sims[ep.task] = MetaWorldSim(
                    MetaWorldConfig(task=ep.task, camera=info.camera, resolution=info.height, masks=False)
                )
                sims[ep.task].reset(0)  # the camera is fixed: one pose serves every episode
            counts = episodes.setdefault(ep.task, {})
            counts[source.name] = counts.get(source.name, 0) + 1
            for fovy in fovys:
                for name, cols in POINTS.items():
                    pixels = sims[ep.task].project(ep.states[:, cols], fovy=fovy)
                    seen.setdefault((ep.task, fovy, name), []).append(to_edge(pixels, ds.info.height))
    for sim in sims.values():
        sim.close()

    tasks = {}
    for task in sorted(episodes):
        tasks[task] = {"episodes": episodes[task]}
        for fovy in fovys:
            row = {}
            for name in POINTS:
                per_episode = [e >= args.margin for e in seen[task, fovy, name]]
                row[name] = {
                    "steps_in_frame": float(np.concatenate(per_episode).mean()),
                    "episodes_always_in_frame": float(np.mean([e.all() for e in per_episode])),
                    "closest_to_edge_px": float(np.concatenate(seen[task, fovy, name]).min()),
                }
            tasks[task][f"fovy {fovy:g}"] = row
    write_json(
        args.out,
        {
            "machine": machine(),
            "data": [str(d) for d in args.data],
            "margin_px": args.margin,
            "fovy": fovys,
            "tasks": tasks,
        },
    )
    print(f"{'task':<16}{'fovy':>6}" + "".join(f"{n + ' steps / episodes / edge px':>34}" for n in POINTS))
    for task, row in tasks.items():
        for fovy in fovys:
            cells = row[f"fovy {fovy:g}"]
            print(
                f"{task:<16}{fovy:>6g}"
                + "".join(
                    f"{cells[n]['steps_in_frame']:>16.3f} / {cells[n]['episodes_always_in_frame']:.3f}"
                    f" / {cells[n]['closest_to_edge_px']:5.1f}"
                    for n in POINTS
                )
            )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
