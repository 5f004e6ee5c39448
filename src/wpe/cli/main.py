"""Entry point: `wpe <command> ...`; each command module adds its own subparser."""

from __future__ import annotations

import argparse
import os
import sys

from wpe import __version__
from wpe.cli import (
    calibrate,
    collect,
    data,
    demo,
    evaluate,
    fidelity,
    improve,
    play,
    policy,
    report,
    reward,
    select,
    train,
    worldgym,
)
from wpe.errors import WpeError
from wpe.secrets import scrub_spec

COMMANDS = [
    demo, data, collect, train, worldgym, reward, evaluate, calibrate, select, improve, policy, fidelity, report, play,
]  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wpe", description="World-model Policy Evaluation")
    parser.add_argument("--version", action="version", version=f"wpe {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMANDS:
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except WpeError as e:
        print(f"wpe: error: {scrub_spec(str(e))}", file=sys.stderr)  # errors may quote a spec with credentials
        return 2
    except BrokenPipeError:  # output piped to a reader that stopped early (`| head`): no error to tell
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nor at interpreter exit
        except (OSError, ValueError):
            pass
        return 1
    except OSError as e:  # disk full, a read-only or missing path, ...: one line naming the path
        print(f"wpe: error: {scrub_spec(os_error_message(e))}", file=sys.stderr)
        return 1


def os_error_message(e: OSError) -> str:
    """``FILENAME: STRERROR`` (``FILENAME -> FILENAME2: ...`` for a rename), or the error's text
    when it names no file."""
    text = e.strerror or str(e) or type(e).__name__
    if e.filename is None:
        return text
    names = " -> ".join(os.fsdecode(f) for f in (e.filename, e.filename2) if f is not None)
    return f"{names}: {text}"


if __name__ == "__main__":
    sys.exit(main())
