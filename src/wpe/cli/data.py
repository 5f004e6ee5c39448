"""`wpe data info` and `wpe data convert`."""

from __future__ import annotations

import argparse
import json

from wpe.data import open_dataset
from wpe.data.native import convert


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="inspect and convert datasets")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="SUBCOMMAND")

    info = dsub.add_parser("info", help="print episodes, frames, resolution, action stats, tasks, success rate")
    info.add_argument("path", help="dataset directory (native, mp4+npz, LeRobot) or HDF5 file")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(func=run_info)

    conv = dsub.add_parser("convert", help="write any supported dataset in the native format")
    conv.add_argument("src", help="source dataset directory or HDF5 file")
    conv.add_argument("dst", help="output directory (re-running resumes)")
    conv.add_argument(
        "--size",
        type=int,
        help="resize frames (and masks) to SIZE x SIZE pixels, e.g. 64 for the cpu world-model preset",
    )
    conv.set_defaults(func=run_convert)


def format_summary(s: dict) -> str:
    lines = [
        f"dataset     {s['path']} ({s['format']})"
        + ("" if s["complete"] else "  INCOMPLETE: collection or conversion was interrupted; re-run it"),
        f"episodes    {s['episodes']}  " + "  ".join(f"{k}: {v}" for k, v in s["splits"].items()),
        f"frames      {s['frames']}",
        f"resolution  {s['resolution'][0]}x{s['resolution'][1]} @ {s['fps']:g} fps"
        + (f", camera {s['camera']}" if s["camera"] else ""),
        f"actions     dim {s['action_dim']}",
    ]
    stats = s["action_stats"]
    if stats:
        names = s["action_names"] or [f"a{i}" for i in range(s["action_dim"])]
        lines.append(f"  {'dim':<14}{'mean':>9}{'std':>9}{'min':>9}{'max':>9}")
        for i, name in enumerate(names):
            vals = [stats[k][i] for k in ("mean", "std", "min", "max")]
            lines.append(f"  {name:<14}" + "".join(f"{v:>9.3f}" for v in vals))
    rate = s["success_rate"]
    lines.append(
        "success     "
        + ("unlabelled" if rate is None else f"{rate:.3f} over {s['labelled_episodes']} labelled episodes")
    )
    lines.append("tasks")
    for task, t in sorted(s["tasks"].items()):
        sr = f"{t['successes'] / t['labelled']:.2f}" if t["labelled"] else "-"
        lines.append(f"  {task:<40} episodes {t['episodes']:>5}  success {sr}")
    return "\n".join(lines)


def run_info(args: argparse.Namespace) -> int:
    summary = open_dataset(args.path).summary()
    print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def run_convert(args: argparse.Namespace) -> int:
    out = convert(open_dataset(args.src), args.dst, progress=True, size=args.size)
    print(format_summary(out.summary()))
    return 0
