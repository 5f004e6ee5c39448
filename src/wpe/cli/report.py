"""`wpe report`: the HTML report of an evaluation, from its results stores."""

from __future__ import annotations

import argparse

from wpe.evaluation.evaluate import SIM_REWARD


def register(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser("report", help="HTML report: WPE vs true values, agreement, rollout videos")
    r.add_argument("--store", required=True, action="append", dest="stores", help="results store(s) to read")
    r.add_argument("--wpe-env", required=True, help="env of the estimates, e.g. worldmodel:RUN")
    r.add_argument("--wpe-reward", required=True, help="reward source of the estimates, e.g. classifier:PATH")
    r.add_argument("--true-env", default="metaworld")
    r.add_argument("--true-reward", default=SIM_REWARD)
    r.add_argument("--run-id", help="only this evaluation run (default: all in the stores)")
    r.add_argument("--videos-per-task", type=int, default=2, help="world-model | simulator video pairs per task")
    r.add_argument("--n-boot", type=int, default=1000, help="bootstrap resamples of the intervals")
    r.add_argument("--title", help="heading of the report")
    r.add_argument("--out", required=True, help="directory for report.html and assets/ (zip it to share)")
    r.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    from wpe.report import write_report

    title = {"title": args.title} if args.title else {}
    path = write_report(args.out, args.stores, args.wpe_env, args.wpe_reward, args.true_env, args.true_reward,
                        args.run_id, args.videos_per_task, n_boot=args.n_boot, **title)
    print(f"wrote {path}")
    return 0
