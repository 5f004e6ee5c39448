"""`wpe train-codec`, `wpe train` and `wpe model-info`."""

from __future__ import annotations

import argparse
import json

from wpe.model.presets import PRESETS, get_preset


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-codec", help="train the convolutional frame autoencoder")
    p.add_argument("--data", required=True, help="dataset directory")
    p.add_argument("--out", required=True, help="codec directory to write")
    p.add_argument("--downsample", type=int, default=4, choices=[4, 8])
    p.add_argument("--latent-channels", type=int, default=8)
    p.add_argument("--base-channels", type=int, default=64)
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    p.set_defaults(func=run_train_codec)

    p = sub.add_parser("train", help="train the world model (torchrun for several processes)")
    p.add_argument("--data", required=True, action="append", help="dataset directory (repeat to train on several)")
    p.add_argument("--codec", help="codec directory (from train-codec); --resume and --init-from use the run's own")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    p.add_argument("--steps", type=int, default=2000, help="total optimisation steps")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--clip-length", type=int, default=None, help="frames per clip (default: the preset's window)")
    p.add_argument("--frame-skip", type=int, default=1,
                   help="dataset steps per world-model frame; actions concatenated")
    p.add_argument("--lr", type=float, default=8e-5)
    p.add_argument("--weight-decay", type=float, default=0.002)
    p.add_argument("--betas", type=float, nargs=2, default=(0.9, 0.99))
    p.add_argument("--warmup-steps", type=int, default=0)
    p.add_argument("--grad-clip", type=float, default=1.0)
    p.add_argument("--ema-decay", type=float, default=0.999)
    p.add_argument("--precision", choices=["bf16", "fp32"], default="bf16")
    p.add_argument("--context-prob", type=float, default=0.5, help="share of clips with a near-clean context prefix")
    p.add_argument("--action-dropout", type=float, default=0.0,
                   help="probability of withholding a frame's action (enables --action-guidance when sampling)")
    p.add_argument("--val-every", type=int, default=500)
    p.add_argument("--ckpt-every", type=int, default=250)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--model", default="{}", help='JSON overrides of the preset, e.g. \'{"dim": 192}\'')
    p.add_argument("--no-cache", action="store_true", help="re-encode latents instead of using the cache")
    p.add_argument("--init-from", help="fine-tune: start from this run's weights, architecture and action scaling")
    p.set_defaults(func=run_train)

    p = sub.add_parser("export-run", help="a world-model run reduced to its sampling weights, to ship or share")
    p.add_argument("--run", required=True, help="run directory")
    p.add_argument("--out", required=True, help="directory to write")
    p.add_argument("--dtype", choices=["bf16", "fp32"], default="bf16", help="storage type of the weights")
    p.set_defaults(func=run_export)

    p = sub.add_parser("model-info", help="parameter count and per-frame FLOPs of a preset (no memory used)")
    p.add_argument("--preset", choices=sorted(PRESETS), default="cpu")
    p.add_argument("--frames", type=int, default=None, help="temporal window (default: the preset's)")
    p.set_defaults(func=run_model_info)


def run_train_codec(args: argparse.Namespace) -> int:
    from wpe.training.codec import CodecTrainConfig, train_codec

    cfg = CodecTrainConfig(downsample=args.downsample, latent_channels=args.latent_channels,
                           base_channels=args.base_channels, steps=args.steps, batch_size=args.batch_size,
                           lr=args.lr, precision=args.precision)
    result = train_codec(args.data, args.out, cfg)
    print(f"codec saved to {args.out}: val PSNR {result['val_psnr']:.2f} dB, latents {result['latent_shape']}")
    return 0


def run_train(args: argparse.Namespace) -> int:
    from wpe.studies.validation import FidelityValidation
    from wpe.training.config import TrainConfig, TrainingError
    from wpe.training.latents import DEFAULT_CACHE
    from wpe.training.world_model import train

    cfg = TrainConfig(
        preset=args.preset, steps=args.steps, batch_size=args.batch_size, clip_length=args.clip_length,
        frame_skip=args.frame_skip, lr=args.lr, weight_decay=args.weight_decay, betas=tuple(args.betas),
        warmup_steps=args.warmup_steps, grad_clip=args.grad_clip, ema_decay=args.ema_decay,
        precision=args.precision, context_prob=args.context_prob,
        action_dropout=args.action_dropout, val_every=args.val_every,
        ckpt_every=args.ckpt_every, seed=args.seed, model_overrides=json.loads(args.model), init_from=args.init_from,
    )
    if not (args.codec or args.resume or args.init_from):
        raise TrainingError("--codec is needed to start a run (with --resume or --init-from the run's codec is used)")
    metrics = train(args.data, args.codec or "", args.out, cfg, resume=args.resume,
                    cache_dir=None if args.no_cache else DEFAULT_CACHE, validate=FidelityValidation(args.data))
    print(json.dumps(metrics, indent=2))
    return 0


def run_export(args: argparse.Namespace) -> int:
    from wpe.training.checkpoint import export_run

    out = export_run(args.run, args.out, args.dtype)
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"exported {args.run} to {out} ({size / 1e6:.1f} MB, weights {args.dtype})")
    return 0


def run_model_info(args: argparse.Namespace) -> int:
    from wpe.model.info import model_info

    cfg = get_preset(args.preset)
    info = model_info(cfg, args.frames)
    print(f"preset            {args.preset}")
    print(f"parameters        {info.params:,} ({info.params / 1e6:.1f}M)")
    print(f"layers            {cfg.depth} (spatial + temporal block each), width {cfg.dim}, heads {cfg.num_heads}")
    print(f"latents           {cfg.in_channels}x{cfg.latent_size}x{cfg.latent_size}, patch {cfg.patch_size}, "
          f"{info.tokens_per_frame} tokens/frame")
    print(f"forward FLOPs     {info.flops_per_frame / 1e9:.2f} GFLOP per frame (window {info.frames})")
    return 0
