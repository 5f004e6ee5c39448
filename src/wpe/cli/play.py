"""`wpe play`: drive a world model from the browser, or watch a policy act in it (docs/play.md)."""

from __future__ import annotations

import argparse
import sys

from wpe.cli.args import add_device_arg, add_sampler_args, sampler_config
from wpe.play.config import SIMULATORS, PlayConfig

DEFAULTS = PlayConfig(run="")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("play", help="serve a web page to drive a world model with the keyboard or watch a policy in it")
    p.add_argument("--run", required=True, help="world-model run directory")
    start = p.add_mutually_exclusive_group()
    start.add_argument("--data", help="start from this dataset's episodes (default: the run's training data)")
    start.add_argument(
        "--env", choices=SIMULATORS, help="start from simulator scenes and replay every block in the simulator"
    )
    p.add_argument("--task", help="the simulator's task (with --env), e.g. push-v3")
    p.add_argument("--policy", help="a policy spec to hand control to (T on the page), e.g. suite:bc-3000")
    p.add_argument("--seed", type=int, default=DEFAULTS.seed, help="first scene seed, and the noise seed")
    p.add_argument("--magnitude", type=float, default=DEFAULTS.magnitude, help="initial key action magnitude (0, 1]")
    p.add_argument("--max-steps", type=int, default=DEFAULTS.max_steps, help="raw steps per played episode")
    p.add_argument("--out", default=DEFAULTS.out, help="saved episodes: OUT/episodes (native), OUT/videos (WebM)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default loopback; others warn)")
    p.add_argument("--port", type=int, default=8765, help="port to serve on (0: any free one)")
    p.add_argument(
        "--threads", type=int, default=DEFAULTS.threads, help="torch threads while generating (0: torch's choice)"
    )
    add_device_arg(p)
    add_sampler_args(p.add_argument_group("sampling"), base=DEFAULTS.sampler)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import asyncio

    from wpe.play.server import PlayServer, is_loopback

    cfg = PlayConfig(
        run=args.run,
        data=args.data,
        env=args.env,
        task=args.task,
        policy=args.policy,
        sampler=sampler_config(args, DEFAULTS.sampler),
        seed=args.seed,
        magnitude=args.magnitude,
        max_steps=args.max_steps,
        device=args.device,
        threads=args.threads,
        out=args.out,
    )
    if not is_loopback(args.host):
        print(
            f"wpe play: warning: serving on {args.host}, not loopback: anyone who can reach this port can drive "
            f"the world model and save episodes under {cfg.out}; there is no authentication",
            file=sys.stderr,
        )
    server = PlayServer(cfg, args.host, args.port)
    try:
        asyncio.run(server.run(lambda url: print(f"wpe play: open {url} (Ctrl-C stops)", flush=True)))
    except KeyboardInterrupt:
        pass
    finally:
        server.close()
    return 0
