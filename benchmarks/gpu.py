"""GPU figures in one short run (under 5 minutes on one H100): training, rollouts, an episode.

- Training, paper preset (608M parameters, 256 tokens per frame, 20-frame clips): latent
  tokens/s and model FLOPs utilisation of one bf16 step as `wpe train` takes it (noise drawn on
  the device, fused AdamW, foreach EMA), the SDPA backend the step actually ran (read from the
  profiler's aten ops), peak memory. MFU counts 3x the forward FLOPs of `wpe.model.info` (forward
  plus a backward of twice the cost) against the card's dense bf16 peak where its name is known,
  and against the bf16 matmul peak measured here in any case. A batch that does not fit is halved.
- Rollouts, paper preset, bf16, context 4, one frame per block (as policies step): generated
  frames/s and peak memory at B = 1, 8, 32, 128 with the exact KV cache, the rolling cache and no
  cache (`benchmarks/rollout.py`'s `time_blocks`; random weights, which do not change the cost).
  At B = 128 temporal attention has 128 x 256 sequences x 16 heads: it runs split (`SDPA_MAX_ROWS`).
- One 150-step `WorldModelEnv` episode end to end at B = 1 (reset, steps with decoding, video),
  with a random conv codec of the paper's 8x downsampling.

    python benchmarks/gpu.py                       # a CUDA machine: benchmarks/results/gpu.json
    python benchmarks/gpu.py --dry-run             # anywhere: tiny shapes on the CPU, to check the script

On a machine without CUDA it exits with a message unless ``--dry-run`` is given; a dry run
writes nothing unless ``--out`` is given.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path

import torch
from torch.profiler import ProfilerActivity, profile

from rollout import PeakMemory, episode_time, matmul_peak, stand_in_world_model, sync, time_blocks
from wpe.io import write_json
from wpe.model.diffusion import Diffusion
from wpe.model.dit import SDPA_MAX_ROWS, DiT
from wpe.model.ema import EMA
from wpe.model.info import forward_flops_per_frame
from wpe.model.presets import get_preset
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import WindowSampler
from wpe.torch_utils import resolve_device
from wpe.train_loop import TrainLoop

OUT = Path(__file__).resolve().parent / "results" / "gpu.json"
# Dense bf16 tensor-core peaks from the vendors' data sheets (SXM parts; PCIe/NVL ones are lower).
BF16_PEAK = {"H200": 989e12, "H100": 989e12, "A100": 312e12, "L40S": 362e12, "A10G": 70e12}
METHODS = {"cached": {}, "rolling": {"rolling_cache": True}, "uncached": {"use_cache": False}}
SDPA_OPS = {
    "aten::_scaled_dot_product_flash_attention": "flash",
    "aten::_scaled_dot_product_efficient_attention": "memory-efficient",
    "aten::_scaled_dot_product_cudnn_attention": "cudnn",
    "aten::_scaled_dot_product_flash_attention_for_cpu": "flash (CPU)",
    "aten::_scaled_dot_product_attention_math": "math",
}


def nominal_peak(device: torch.device) -> tuple[str, float | None]:
    if device.type != "cuda":
        return platform.processor() or "cpu", None
    name = torch.cuda.get_device_name(device)
    return name, next((peak for key, peak in BF16_PEAK.items() if key in name), None)


def build(preset: str, device: torch.device, overrides: dict) -> DiT:
    """A random-weight DiT of ``preset``, built on the device (608M parameters initialise in
    seconds there, in minutes on the host)."""
    with torch.device(device):
        model = DiT(replace(get_preset(preset), **overrides))
        with torch.no_grad():
            for p in model.parameters():  # no adaLN-Zero: every block does work
                p.normal_(0, 0.02)
    return model


def train_step_figures(
    model: DiT, batch: int, steps: int, device: torch.device, peaks: tuple[float | None, float]
) -> dict:
    """Timed bf16 training steps (after two untimed ones) and the SDPA backends of one step."""
    cfg, diffusion = model.config, Diffusion()
    model.train()
    ema = EMA(model)
    loop = TrainLoop(model, steps + 3, lr=1e-4, weight_decay=0.0, grad_clip=1.0, bf16=True, progress=False)
    g = torch.Generator(device=device).manual_seed(0)
    shape = (batch, cfg.max_frames, cfg.in_channels, cfg.latent_size, cfg.latent_size)
    x0 = torch.randn(shape, device=device, generator=g)
    actions = torch.randn(batch, cfg.max_frames, cfg.action_dim, device=device, generator=g)

    def step() -> None:
        t = torch.randint(0, diffusion.num_timesteps, shape[:2], device=device, generator=g)
        noise = torch.randn(shape, device=device, generator=g)
        with loop.forward():
            loss = diffusion.training_loss(lambda x, tt: model(x, tt, actions), x0, t, noise)
        loop.update(loss)
        ema.update(model)

    for _ in range(2):
        step()
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        step()
    backends = Counter({SDPA_OPS[e.key]: e.count for e in prof.key_averages() if e.key in SDPA_OPS})
    sync(device)
    with PeakMemory(device) as mem:
        start = time.perf_counter()
        for _ in range(steps):
            step()
        sync(device)
        seconds = (time.perf_counter() - start) / steps
    tokens = batch * cfg.max_frames * cfg.tokens_per_frame
    flops = 3 * forward_flops_per_frame(cfg) * batch * cfg.max_frames
    nominal, measured = peaks
    return {
        "batch": batch,
        "frames": cfg.max_frames,
        "tokens_per_step": tokens,
        "seconds_per_step": seconds,
        "tokens_per_s": tokens / seconds,
        "model_tflop_per_s": flops / seconds / 1e12,
        "mfu_vs_nominal_bf16_peak": None if nominal is None else flops / seconds / nominal,
        "mfu_vs_measured_matmul_peak": flops / seconds / measured,
        "sdpa_backends": dict(backends),  # forward calls per step, by kernel
        "peak_memory_mib": mem.peak_mib,
    }


def training(args: argparse.Namespace, device: torch.device, peaks: tuple[float | None, float]) -> dict:
    """`train_step_figures` at the largest batch, from ``--train-batch`` down by halves, that fits."""
    batch = args.train_batch
    while True:
        model = build(args.preset, device, args.overrides)
        try:
            return train_step_figures(model, batch, args.train_steps, device, peaks)
        except torch.cuda.OutOfMemoryError:
            if batch == 1:
                raise
            batch //= 2
            print(f"training: out of memory, batch {batch} now", flush=True)
        finally:
            del model
            if device.type == "cuda":
                torch.cuda.empty_cache()


def rollouts(args: argparse.Namespace, device: torch.device) -> list[dict]:
    model = build(args.preset, device, args.overrides).eval()
    diffusion, rows = Diffusion(), []
    c, h = min(4, model.config.max_frames - 1), 1
    for method, settings in METHODS.items():
        sampler = WindowSampler(model, diffusion, SamplerConfig(context=c, horizon=h, precision="bf16", **settings))
        for b in args.batches:
            seconds, peak, passes = time_blocks(sampler, method, b, c, h, args.blocks, device)
            rows.append(
                {
                    "method": method,
                    "B": b,
                    "context": c,
                    "horizon": h,
                    "frames_per_s": b * h * args.blocks / seconds,
                    "peak_memory_mib": peak,
                    "frame_passes_per_block": passes / args.blocks,
                    "sdpa_calls_split": b * model.config.tokens_per_frame * model.config.num_heads > SDPA_MAX_ROWS,
                }
            )
            print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda", help="a CUDA device (auto|cuda|cuda:N)")
    p.add_argument("--train-batch", type=int, default=8, help="clips per training step (halved until it fits)")
    p.add_argument("--train-steps", type=int, default=10, help="timed training steps")
    p.add_argument("--batches", type=lambda s: [int(x) for x in s.split(",")], default=[1, 8, 32, 128])
    p.add_argument("--blocks", type=int, default=3, help="timed rollout blocks per configuration")
    p.add_argument("--episode-steps", type=int, default=150)
    p.add_argument("--out", type=Path, default=None, help=f"results file (default {OUT}; a dry run writes none)")
    p.add_argument("--dry-run", action="store_true", help="tiny shapes on the CPU: checks the script, not a GPU")
    args = p.parse_args()
    args.preset, args.overrides = "paper", {}
    if args.dry_run:
        args.device, args.preset, args.overrides = "cpu", "cpu", {"depth": 1, "dim": 64, "num_heads": 2}
        args.train_batch, args.train_steps, args.batches, args.blocks, args.episode_steps = 2, 1, [1, 2], 1, 3
    elif not torch.cuda.is_available():
        print(
            "benchmarks/gpu.py measures a CUDA GPU and this machine has none (torch "
            f"{torch.__version__}); run it where one is, or --dry-run to check the script here",
            file=sys.stderr,
        )
        return 2
    device = resolve_device(args.device)
    name, nominal = nominal_peak(device)
    measured = matmul_peak(device, torch.bfloat16, 8192 if device.type == "cuda" else 512)
    start = time.perf_counter()
    result: dict = {
        "device": name,
        "torch": torch.__version__,
        "cuda": torch.version.cuda,
        "preset": args.preset,
        "dry_run": args.dry_run,
        "bf16_peak_tflop_per_s": {"nominal": None if nominal is None else nominal / 1e12, "measured": measured / 1e12},
    }
    print(json.dumps(result), flush=True)
    result["training"] = training(args, device, (nominal, measured))
    print(json.dumps({"training": result["training"]}), flush=True)
    result["rollouts"] = rollouts(args, device)
    wm = stand_in_world_model(args.preset, device, max_frames=5)
    if args.overrides:
        wm.model = build(args.preset, device, {**args.overrides, "max_frames": 5}).eval()
    result["episode"] = episode_time(wm, 1, args.episode_steps, c=4, precision="bf16", ddim_steps=10)
    result["seconds"] = time.perf_counter() - start
    print(json.dumps({"episode": result["episode"], "seconds": result["seconds"]}), flush=True)
    out = args.out or (None if args.dry_run else OUT)
    if out:
        write_json(out, result)
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
