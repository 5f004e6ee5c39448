"""`wpe demo`: the main job on the shipped metaworld-5 suite."""

from __future__ import annotations

import argparse

from wpe.cli.args import add_device_arg, add_workers_arg, comma_list
from wpe.torch_utils import PRECISION_CHOICES


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="rank the shipped policy family in the shipped world model; write report.html")
    p.add_argument("--out", default="demo_out", help="output directory (results store, report); resumable")
    p.add_argument("--episodes", type=int, default=4, help="world-model rollouts per (policy, task)")
    p.add_argument("--tasks", type=comma_list(), help="a subset of the suite's tasks (comma-separated)")
    p.add_argument("--policies", type=comma_list(), help="a subset of the suite's policy names (comma-separated)")
    p.add_argument("--batch-size", type=int, default=14, help="world-model rollouts advanced together")
    p.add_argument(
        "--verify-truth",
        action="store_true",
        help="measure the true values in Meta-World instead of reading the shipped ones (use a fresh --out)",
    )
    p.add_argument("--suite", help="suite directory (default: the repository's artifacts/metaworld-5)")
    p.add_argument(
        "--precision",
        choices=PRECISION_CHOICES,
        default="auto",
        help="world-model sampling; auto: bf16, except fp32 on a CPU without native bf16 (AVX2), where bf16 is "
        "emulated and about 6x slower; the documented figures were measured in both (default auto)",
    )
    add_device_arg(p)  # the world model, BC policies and the reward classifier
    add_workers_arg(p, default="auto")
    p.set_defaults(func=run)

    r = sub.add_parser("reproduce", help="rebuild every artifact of the metaworld-5 suite from nothing (resumable)")
    r.add_argument("--work", default="runs/metaworld-5", help="directory for the stages' outputs")
    r.add_argument("--out", default="runs/metaworld-5/suite", help="suite directory to pack (wpe demo --suite)")
    r.add_argument(
        "--stages",
        type=comma_list(),
        help="only these stages, each if incomplete (default: every incomplete stage the suite needs, in order)",
    )
    r.add_argument(
        "--products",
        help="directory that keeps each finished stage's product (codec, world models, policies, classifier, "
        "truth): taken from there instead of rerunning the stage, put there when a stage finishes here; a new "
        "work dir takes its recipe",
    )
    g = r.add_argument_group("settings of a new work dir (fixed by its first call, in its recipe.json)")
    g.add_argument("--fovy", type=float, help="vertical field of view in degrees; smaller zooms in (shipped: 40)")
    g.add_argument(
        "--goal-marker",
        type=float,
        metavar="RADIUS",
        help="draw the goal as a blue sphere of this radius (m), e.g. 0.05",
    )
    g.add_argument(
        "--precision",
        choices=PRECISION_CHOICES,
        default="auto",
        help="of the training stages and world-model replays; auto: bf16 (the shipped suite's), except fp32 on a "
        "CPU without native bf16, where bf16 training ran 30x slower (default auto; a later call keeps the work "
        "dir's)",
    )
    g.add_argument(
        "--warm-start",
        metavar="RUN",
        help="a world-model run (of another render, say) whose codec and weights the codec and world-model stages "
        "start from, with shorter schedules (default: from scratch)",
    )
    r.set_defaults(func=run_reproduce)


def run(args: argparse.Namespace) -> int:
    from wpe.demo import run_demo
    from wpe.policies.suite import SUITE_DIR

    run_demo(
        args.out,
        args.episodes,
        args.tasks,
        list(args.policies) if args.policies else None,
        args.verify_truth,
        args.batch_size,
        args.suite or SUITE_DIR,
        device=args.device,
        workers=args.workers,
        precision=args.precision,
    )
    return 0


def run_reproduce(args: argparse.Namespace) -> int:
    from wpe.policies.suite import SuiteError
    from wpe.reproduce import STAGES, reproduce

    if args.stages and (unknown := sorted(set(args.stages) - set(STAGES))):
        raise SuiteError(f"unknown stages {unknown}; stages are {list(STAGES)}")
    stages = list(args.stages) if args.stages else None
    out = reproduce(
        args.work, args.out, stages, args.fovy, args.goal_marker, args.precision, args.warm_start, args.products
    )
    print(
        f"suite packed in {out}; run `wpe demo --suite {out}`"
        if out
        else f"stages done; the suite is packed once all stages are complete ({', '.join(STAGES)})"
    )
    return 0
