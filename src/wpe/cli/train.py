"""`wpe train-codec`, `wpe train`, `wpe distill`, `wpe export-run` and `wpe model-info`."""

from __future__ import annotations

import argparse
import json

from wpe.cli.args import add_device_arg, config_from_args
from wpe.model.presets import PRESETS, get_preset
from wpe.training.codec import CodecTrainConfig
from wpe.training.config import TrainConfig
from wpe.training.distill import DistillConfig


def register(sub: argparse._SubParsersAction) -> None:
    c = CodecTrainConfig()  # every default is the config's
    p = sub.add_parser("train-codec", help="train the convolutional frame autoencoder")
    p.add_argument("--data", required=True, help="dataset directory")
    p.add_argument("--out", required=True, help="codec directory to write")
    p.add_argument("--downsample", type=int, default=c.downsample, choices=[4, 8])
    p.add_argument("--latent-channels", type=int, default=c.latent_channels)
    p.add_argument("--base-channels", type=int, default=c.base_channels)
    p.add_argument("--steps", type=int, default=c.steps)
    p.add_argument("--batch-size", type=int, default=c.batch_size)
    p.add_argument("--lr", type=float, default=c.lr)
    p.add_argument("--precision", choices=["bf16", "fp32"], default=c.precision)
    p.add_argument("--init-from", help="warm start: a codec directory of the same architecture to start from")
    add_device_arg(p, c.device)
    p.set_defaults(func=run_train_codec)

    t = TrainConfig()
    p = sub.add_parser("train", help="train the world model (torchrun for several processes)")
    p.add_argument("--data", required=True, action="append", help="dataset directory (repeat to train on several)")
    p.add_argument(
        "--codec",
        help="codec directory (from train-codec); --resume uses the run's own, --init-from too unless this is given "
        "(a warm start: the run's weights on this codec's latents of the same shape)",
    )
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--preset", choices=sorted(PRESETS), default=t.preset)
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--steps", type=int, default=t.steps, help="total optimisation steps")
    p.add_argument("--batch-size", type=int, default=t.batch_size)
    p.add_argument(
        "--clip-length", type=int, default=t.clip_length, help="frames per clip (default: the preset's window)"
    )
    p.add_argument(
        "--frame-skip", type=int, default=t.frame_skip, help="dataset steps per world-model frame; actions concatenated"
    )
    p.add_argument("--lr", type=float, default=t.lr)
    p.add_argument("--weight-decay", type=float, default=t.weight_decay)
    p.add_argument("--betas", type=float, nargs=2, default=t.betas)
    p.add_argument("--warmup-steps", type=int, default=t.warmup_steps)
    p.add_argument("--grad-clip", type=float, default=t.grad_clip)
    p.add_argument("--ema-decay", type=float, default=t.ema_decay)
    p.add_argument("--precision", choices=["bf16", "fp32"], default=t.precision)
    p.add_argument(
        "--context-prob", type=float, default=t.context_prob, help="share of clips with a near-clean context prefix"
    )
    p.add_argument(
        "--action-dropout",
        type=float,
        default=t.action_dropout,
        help="probability of withholding a frame's action (enables --action-guidance when sampling)",
    )
    p.add_argument("--val-every", type=int, default=t.val_every)
    p.add_argument("--ckpt-every", type=int, default=t.ckpt_every)
    p.add_argument("--seed", type=int, default=t.seed)
    add_device_arg(p, t.device)
    p.add_argument("--model", default="{}", help="JSON overrides of the preset, e.g. '{\"dim\": 192}'")
    p.add_argument("--no-cache", action="store_true", help="re-encode latents instead of using the cache")
    p.add_argument("--init-from", help="fine-tune: start from this run's weights, architecture and action scaling")
    p.set_defaults(func=run_train)

    d = DistillConfig()
    p = sub.add_parser(
        "distill",
        help="a few-step student of a world-model run, trained on the teacher's own rollouts "
        "(which samples with STEPS where no --ddim-steps are asked)",
    )
    p.add_argument("run", help="the teacher: a world-model run directory")
    p.add_argument("--steps", type=int, default=d.steps, help="the student's denoising steps (divides --teacher-steps)")
    p.add_argument("--out", required=True, help="the student's run directory (resumable)")
    p.add_argument(
        "--data", required=True, help="dataset whose episodes' first frames and actions the teacher rolls out"
    )
    p.add_argument(
        "--teacher-steps", type=int, default=d.teacher_steps, help="the teacher's steps (default: the teacher's own)"
    )
    p.add_argument("--context", type=int, default=d.context, help="c of the blocks distilled for")
    p.add_argument("--horizon", type=int, default=d.horizon, help="h of the blocks distilled for")
    p.add_argument("--episodes", type=int, default=d.episodes, help="teacher rollouts to train on")
    p.add_argument("--frames", type=int, default=d.frames, help="world-model frames per teacher rollout")
    p.add_argument("--split", default=d.split)
    p.add_argument("--train-steps", type=int, default=d.train_steps)
    p.add_argument("--batch-size", type=int, default=d.batch_size, help="windows per update")
    p.add_argument("--lr", type=float, default=d.lr)
    p.add_argument("--ema-decay", type=float, default=d.ema_decay)
    p.add_argument("--precision", choices=["bf16", "fp32"], default=d.precision)
    p.add_argument("--ckpt-every", type=int, default=d.ckpt_every)
    p.add_argument("--seed", type=int, default=d.seed)
    add_device_arg(p)
    p.set_defaults(func=run_distill)

    p = sub.add_parser("export-run", help="a world-model run reduced to its sampling weights, to ship or share")
    p.add_argument("--run", required=True, help="run directory")
    p.add_argument("--out", required=True, help="directory to write")
    p.add_argument("--dtype", choices=["bf16", "fp32"], default="bf16", help="storage type of the weights")
    p.set_defaults(func=run_export)

    p = sub.add_parser("model-info", help="parameter count and per-frame FLOPs of a preset or run (no memory used)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    where.add_argument("--run", help="a run directory: its model's config (e.g. an imported one)")
    p.add_argument("--frames", type=int, default=None, help="temporal window (default: the preset's)")
    p.set_defaults(func=run_model_info)


def run_train_codec(args: argparse.Namespace) -> int:
    from wpe.training.codec import train_codec

    cfg = config_from_args(CodecTrainConfig, args)
    result = train_codec(args.data, args.out, cfg)
    print(f"codec saved to {args.out}: val PSNR {result['val_psnr']:.2f} dB, latents {result['latent_shape']}")
    return 0


def run_train(args: argparse.Namespace) -> int:
    from wpe.studies.validation import FidelityValidation
    from wpe.training.config import TrainingError
    from wpe.training.latents import DEFAULT_CACHE
    from wpe.training.world_model import train

    cfg = config_from_args(TrainConfig, args, betas=tuple(args.betas), model_overrides=json.loads(args.model))
    if not (args.codec or args.resume or args.init_from):
        raise TrainingError("--codec is needed to start a run (with --resume or --init-from the run's codec is used)")
    metrics = train(
        args.data,
        args.codec or "",
        args.out,
        cfg,
        resume=args.resume,
        cache_dir=None if args.no_cache else DEFAULT_CACHE,
        validate=FidelityValidation(args.data),
    )
    print(json.dumps(metrics, indent=2))
    return 0


def run_distill(args: argparse.Namespace) -> int:
    from wpe.training.distill import distill

    summary = distill(args.run, args.data, args.out, config_from_args(DistillConfig, args), device=args.device)
    print(
        f"student of {args.run} at {args.out}: {summary['steps']} updates, loss {summary['loss_first']:.4f} -> "
        f"{summary['loss_last']:.4f}; it samples with {args.steps} steps unless --ddim-steps says otherwise"
    )
    return 0


def run_export(args: argparse.Namespace) -> int:
    from wpe.training.checkpoint import export_run

    out = export_run(args.run, args.out, args.dtype)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"exported {args.run} to {out} ({size / 1e6:.1f} MB, weights {args.dtype})")
    return 0


def run_model_info(args: argparse.Namespace) -> int:
    from wpe.model.info import model_info

    if args.run:
        from wpe.model.run import read_config

        cfg = read_config(args.run).model
    else:
        cfg = get_preset(args.preset)
    info = model_info(cfg, args.frames)
    print(f"run               {args.run}" if args.run else f"preset            {args.preset}")
    print(f"parameters        {info.params:,} ({info.params / 1e6:.1f}M)")
    print(f"layers            {cfg.depth} (spatial + temporal block each), width {cfg.dim}, heads {cfg.num_heads}")
    print(
        f"latents           {cfg.in_channels}x{cfg.latent_size}x{cfg.latent_size}, patch {cfg.patch_size}, "
        f"{info.tokens_per_frame} tokens/frame"
    )
    print(f"forward FLOPs     {info.flops_per_frame / 1e9:.2f} GFLOP per frame (window {info.frames})")
    return 0
