"""`wpe data info` and `wpe data convert`."""

from __future__ import annotations

import argparse
import json
import sys

from wpe.data import Dataset, open_dataset
from wpe.data.native import convert
from wpe.errors import DatasetError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="inspect and convert datasets")
    dsub = p.add_subparsers(dest="data_command", required=True, metavar="SUBCOMMAND")

    info = dsub.add_parser("info", help="print episodes, frames, resolution, action stats, tasks, success rate")
    info.add_argument("path", help="dataset directory (native, mp4+npz, LeRobot) or HDF5 file")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.add_argument(
        "--check",
        action="store_true",
        help="decode every episode fully (slow) and exit 1 if any is bad; without it only cheap checks run",
    )
    info.set_defaults(func=run_info)

    conv = dsub.add_parser("convert", help="write any supported dataset in the native format")
    conv.add_argument("src", help="source dataset directory or HDF5 file")
    conv.add_argument("dst", help="output directory (re-running resumes)")
    conv.add_argument(
        "--size",
        type=int,
        help="resize frames (and masks) to SIZE x SIZE pixels, e.g. 64 for the cpu world-model preset",
    )
    conv.add_argument(
        "--skip-bad",
        action="store_true",
        help="leave out episodes that cannot be read (listing each and why) instead of stopping at the first",
    )
    conv.set_defaults(func=run_convert)


def format_summary(s: dict) -> str:
    lines = [
        f"dataset     {s['path']} ({s['format']})"
        + ("" if s["complete"] else "  INCOMPLETE: collection or conversion was interrupted; re-run it"),
        f"episodes    {s['episodes']}  " + "  ".join(f"{k}: {v}" for k, v in s["splits"].items()),
        f"frames      {s['frames']}",
        f"resolution  {s['resolution'][0]}x{s['resolution'][1]} @ {s['fps']:g} fps"
        + (f", camera {s['camera']}" if s["camera"] else "")
        + "".join(f", {k.replace('_', ' ')} {v:g}" for k, v in s["render"].items() if v is not None),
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


def _one_line(text: str) -> str:
    return " ".join(text.split())


def find_problems(ds: Dataset, full: bool) -> list[tuple[str, str]]:
    """(episode id, problem) for each bad episode: cheap checks, or with ``full`` a complete load."""
    problems = []
    for eid in ds.episode_ids():
        if full:
            try:
                ds.load(eid)
                problem = None
            except Exception as e:  # any failure to read an episode is what --check reports
                problem = str(e) if isinstance(e, DatasetError) else f"{type(e).__name__}: {e}"
        else:
            problem = ds.quick_check(eid)
        if problem:
            problems.append((eid, _one_line(problem)))
    return problems


def run_info(args: argparse.Namespace) -> int:
    ds = open_dataset(args.path)
    summary = ds.summary()
    problems = find_problems(ds, full=args.check)
    if args.json:
        summary["problems"] = [{"episode_id": e, "problem": p} for e, p in problems]
        print(json.dumps(summary, indent=2))
    else:
        print(format_summary(summary))
    for eid, problem in problems:
        print(f"wpe: warning: episode {eid}: {problem}", file=sys.stderr)
    if not args.check:
        return 0
    if problems:
        print(f"wpe: error: {len(problems)} of {len(ds)} episodes are bad", file=sys.stderr)
        return 1
    if not args.json:
        print(f"checked {len(ds)} episodes: all good")
    return 0


def run_convert(args: argparse.Namespace) -> int:
    skipped: list[tuple[str, str]] | None = [] if args.skip_bad else None
    out = convert(open_dataset(args.src), args.dst, progress=True, size=args.size, skipped=skipped)
    print(format_summary(out.summary()))
    for eid, why in skipped or []:
        print(f"skipped {eid}: {_one_line(why)}")
    if skipped:
        print(f"{len(skipped)} bad episodes left out")
    return 0
