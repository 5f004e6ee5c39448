"""`wpe improve`: RL fine-tuning of a BC policy in a world model (or the true simulator), its true
lift and exploitability measured beside it (`wpe.improve`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from wpe.cli.args import add_device_arg, add_render_args, add_sampler_args, config_from_args, sampler_config
from wpe.evaluation.evaluate import SIM_REWARD
from wpe.improve.loop import ImproveConfig


def register(sub: argparse._SubParsersAction) -> None:
    d = ImproveConfig(task="-")
    p = sub.add_parser(
        "improve",
        help="fine-tune a BC policy by RL (GRPO) in a world model or a simulator; true lift and exploitability "
        "measured on held-out scenes (resumable)",
    )
    p.add_argument("--policy", required=True, help="the starting policy: bc:PATH (a `wpe train-policy` checkpoint)")
    p.add_argument("--env", required=True, help="where it trains: worldmodel:RUN, metaworld or gridworld")
    p.add_argument("--task", required=True, help="the task it trains on, e.g. button-press-v3")
    p.add_argument("--reward", default=SIM_REWARD, help="classifier:PATH, a VLM judge spec, or 'sim' (simulators only)")
    p.add_argument("--out", required=True, help="run directory (resumed when it holds a run)")
    p.add_argument("--no-truth", action="store_true", help="do not evaluate the points in the true simulator")
    p.add_argument("--partial", action="store_true", help="reward the judge's score (probability, partial credit)")
    g = p.add_argument_group("training (GRPO)")
    for name, help_text in [
        ("updates", "policy updates"), ("starts", "training scenes per update"), ("group", "rollouts per scene"),
        ("epochs", "passes over an update's decisions"), ("minibatch", "decisions per optimiser step"),
        ("lr", "learning rate"), ("init_std", "starting scale of the Gaussian, normalised action units"),
        ("clip", "PPO ratio clip"), ("kl", "weight of the KL to the starting policy"),
        ("eval_every", "updates between evaluation points"), ("eval_episodes", "held-out scenes per point"),
        ("eval_seed", "first held-out scene seed"), ("train_seed", "first training scene seed"),
        ("calibration_rollouts", "true rollouts per point the early-stopping rule reads"),
        ("patience", "points without a better calibrated value before the rule stops"), ("seed", "random seed"),
    ]:  # fmt: skip
        default = getattr(d, name)
        g.add_argument(f"--{name.replace('_', '-')}", type=type(default), default=default,
                       help=f"{help_text} (default {default})")  # fmt: skip
    g.add_argument("--fixed-std", dest="learn_std", action="store_false", help="keep the Gaussian's scale fixed")
    g.add_argument("--early-stop", action="store_true", help="stop training when the early-stopping rule says so")
    s = p.add_argument_group("simulator (a world model's data settings take precedence)")
    s.add_argument("--resolution", type=int, default=64)
    add_render_args(s, "corner2", 40.0, None)
    s.add_argument("--frame-skip", type=int, default=4, help="raw steps per observation")
    s.add_argument("--max-steps", type=int, default=150, help="raw simulator steps per episode")
    s.add_argument("--batch-size", type=int, default=16, help="evaluation rollouts advanced together")
    add_sampler_args(p.add_argument_group("world model"))
    add_device_arg(p)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run_improve)


def run_improve(args: argparse.Namespace) -> int:
    from torch.utils.tensorboard import SummaryWriter

    from wpe.improve.curves import plot
    from wpe.improve.loop import CURVES, improve
    from wpe.improve.specs import Setting, build

    cfg = config_from_args(ImproveConfig, args)
    render = {k: getattr(args, k) for k in ("resolution", "camera", "fovy", "goal_marker", "frame_skip")}
    setting = Setting(
        args.policy, args.env, args.task, args.reward, not args.no_truth, args.max_steps, render,
        sampler_config(args), args.device, args.partial, args.batch_size,
    )  # fmt: skip
    out = Path(args.out)
    policy, arena, evaluate = build(setting, cfg.init_std, cfg.learn_std, out)
    writer = SummaryWriter(str(out / "tensorboard"))
    try:
        curves = improve(policy, arena, evaluate, cfg, out, progress=not args.no_progress, log=writer.add_scalar)
    finally:
        writer.close()
        arena.close()
    plot(curves, out / "curves.png")
    print(format_curves(curves))
    print(f"curves: {out / CURVES}, {out / 'curves.png'}; tensorboard --logdir {out / 'tensorboard'}", file=sys.stderr)
    return 0


def _v(x: dict | None) -> str:
    return "-" if not x else f"{x['value']:.3f} [{x['low']:.2f}, {x['high']:.2f}]"


def format_curves(curves: dict) -> str:
    columns = ["update", "episodes", "train value", "true value", "lift", "exploitability", "calibrated"]
    lines = ["| " + " | ".join([*columns, "flagged: margin / distance"]) + " |", "|" + "---|" * 8]
    for i, r in enumerate(curves["points"]):
        mark = " (chosen)" if i == curves["chosen"] else ""
        cells = [_v(r[k]) for k in ("train", "true", "lift", "exploitability", "calibrated")]
        flags = " / ".join("-" if r["flags"].get(f) is None else f"{r['flags'][f]:.2f}" for f in ("margin", "distance"))
        lines.append(f"| {r['update']}{mark} | {r['episodes']} | " + " | ".join(cells) + f" | {flags} |")
    reg = curves["regret"]
    lines.append(f"\nearly-stopping rule: update {curves['chosen_update']}"
                 + (f", regret {reg:.3f} against the best true value reached" if reg is not None else ""))  # fmt: skip
    return "\n".join(lines)
