"""`wpe calibrate`: world-model values corrected with a few paired true rollouts (PPI, PPI++),
and cross-policy calibration for policies that have none."""

from __future__ import annotations

import argparse

from wpe.cli.args import write_table_and_json
from wpe.cli.evaluate import add_comparison_args


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser(
        "calibrate", help="world-model values corrected by paired true rollouts (PPI, PPI++), with intervals"
    )
    add_comparison_args(c)
    c.add_argument("--confidence", type=float, default=0.95, help="of the intervals")
    c.add_argument("--out", help="directory for calibration.json and calibration.md")
    c.set_defaults(func=run_calibrate)


def run_calibrate(args: argparse.Namespace) -> int:
    from wpe.evaluation.calibrate import calibrate, format_calibration, paired_cells

    cells = paired_cells(args.stores, (args.wpe_env, args.wpe_reward), (args.true_env, args.true_reward), args.run_id)
    result = calibrate(cells, args.confidence)
    table = format_calibration(result)
    print(table)
    if args.out:
        write_table_and_json(args.out, "calibration", table, result.to_dict())
    return 0
