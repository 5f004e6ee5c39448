"""`wpe report`: the HTML report of an evaluation, from its results stores."""

from __future__ import annotations

import argparse

from wpe.cli.evaluate import add_comparison_args


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("report", help="HTML report: WPE vs true values, agreement, rollout videos")
    add_comparison_args(r)
    r.add_argument("--videos-per-task", type=int, default=2, help="world-model | simulator video pairs per task")
    r.add_argument("--title", help="heading of the report")
    r.add_argument("--out", required=True, help="directory for report.html and assets/ (zip it to share)")
    r.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    from wpe.report import write_report

    title = {"title": args.title} if args.title else {}
    path = write_report(
        args.out,
        args.stores,
        args.wpe_env,
        args.wpe_reward,
        args.true_env,
        args.true_reward,
        args.run_id,
        args.videos_per_task,
        n_boot=args.n_boot,
        **title,
    )
    print(f"wrote {path}")
    return 0
