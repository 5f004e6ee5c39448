"""`wpe collect`: labelled episodes from a ground-truth simulator."""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from wpe.cli.args import add_render_args, comma_list
from wpe.cli.data import format_summary
from wpe.collect import CollectConfig, collect
from wpe.policies.scripted import PERTURBATIONS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect", help="collect episodes from Meta-World or the gridworld")
    p.add_argument("--env", choices=["metaworld", "gridworld"], default="metaworld")
    p.add_argument("--tasks", default="reach-v3", help="comma-separated Meta-World tasks (gridworld: any name)")
    p.add_argument(
        "--noise", type=comma_list(float), default=(0.0,), help="comma-separated Gaussian action-noise sigmas"
    )
    p.add_argument("--episodes", type=int, default=10, help="episodes per (task, noise)")
    p.add_argument("--max-steps", type=int, default=150)
    p.add_argument("--policy", choices=["expert", "random"], default="expert")
    p.add_argument(
        "--perturb",
        type=comma_list(),
        default=("none",),
        help="comma-separated ways to make the Meta-World expert fail, each collected at every noise: "
        + "; ".join(f"{k}: {v}" for k, v in PERTURBATIONS.items()),
    )
    p.add_argument("--resolution", type=int, default=64, choices=[64, 128, 256])
    d = CollectConfig(env="metaworld", tasks=())
    add_render_args(p, d.camera, d.fovy, d.goal_marker)
    p.add_argument("--n-squares", type=int, default=1, help="gridworld: number of squares")
    p.add_argument("--test-fraction", type=float, default=0.2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-masks", action="store_true", help="skip segmentation masks")
    p.add_argument("--out", required=True, help="output dataset directory (re-running resumes)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    cfg = CollectConfig(
        env=args.env,
        tasks=tuple(t for t in args.tasks.split(",") if t),
        noise=args.noise,
        episodes=args.episodes,
        max_steps=args.max_steps,
        policy=args.policy,
        perturb=args.perturb,
        resolution=args.resolution,
        camera=args.camera,
        fovy=args.fovy,
        goal_marker=args.goal_marker,
        n_squares=args.n_squares,
        test_fraction=args.test_fraction,
        seed=args.seed,
        workers=args.workers,
        masks=not args.no_masks,
    )
    if threading.current_thread() is threading.main_thread():
        # SIGTERM as an exception, so collect() stops its workers on the way out (as for Ctrl-C).
        previous = signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    try:
        result = collect(cfg, args.out)
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, previous)
    print(
        f"collected {result.collected} episodes ({result.skipped} already present), "
        f"{result.frames} frames in {result.seconds:.1f} s"
    )
    print(format_summary(result.dataset.summary()))
    return 0
