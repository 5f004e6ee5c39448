"""`wpe train-policy`: image behaviour-cloning policies, a checkpoint per --save-at step."""

from __future__ import annotations

import argparse

from wpe.cli.args import add_device_arg, comma_list
from wpe.policies.bc import BCConfig, train_bc


def register(sub: argparse._SubParsersAction) -> None:
    d = BCConfig()
    p = sub.add_parser("train-policy", help="train an image behaviour-cloning policy (wpe.policies.bc)")
    p.add_argument("--data", required=True, help="dataset; trains on 'train', held-out action MSE on 'test'")
    p.add_argument("--out", required=True, help="directory for step-NNNNNN.safetensors/.json and final.*")
    p.add_argument("--steps", type=int, default=d.steps)
    p.add_argument(
        "--save-at", type=comma_list(int), default=d.save_at, help="steps that also get a checkpoint, e.g. 100,300"
    )
    p.add_argument("--max-noise", type=float, help="only episodes whose behaviour noise is at most this")
    p.add_argument("--demos-per-task", type=int, help="at most this many training episodes per task (default all)")
    p.add_argument("--chunk", type=int, default=d.chunk, help="raw actions answered per observation")
    p.add_argument("--history", type=int, default=d.history, help="observed frames in, newest last")
    p.add_argument(
        "--frame-stride",
        type=int,
        default=d.frame_stride,
        help="raw steps between observations (the world model's frame skip)",
    )
    p.add_argument("--width", type=int, default=d.width, help="channels of the first conv stage")
    p.add_argument("--batch-size", type=int, default=d.batch_size)
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--schedule", choices=["cosine", "constant"], default=d.schedule)
    p.add_argument("--threads", type=int, default=d.threads, help="torch threads while training (0: torch's choice)")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--bf16", action="store_true", help="bf16 autocast (faster only on CPUs with bf16 units)")
    add_device_arg(p, d.device)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    names = (
        "steps save_at max_noise demos_per_task chunk history frame_stride width batch_size lr schedule "
        "threads seed bf16 device"
    ).split()
    saved = train_bc(args.data, args.out, BCConfig(**{k: getattr(args, k) for k in names}), progress=True)
    last = saved[-1]
    print(
        f"wrote {len(saved)} checkpoint(s) to {args.out}: {last['demos']} demos of {len(last['tasks'])} task(s), "
        f"{last['test_episodes']} test episodes; losses are action MSE in normalised units"
    )
    for m in saved:
        test = "-" if m["test_loss"] is None else f"{m['test_loss']:.4f}"
        print(f"  {m['name'] + '.safetensors':<24} step {m['step']:>7}  train {m['train_loss']:.4f}  test {test}")
    return 0
