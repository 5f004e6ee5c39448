"""Training throughput (latent tokens/s) of the `cpu` preset, bf16 autocast vs fp32.

Steps of both precisions are interleaved so machine noise hits them alike; medians reported.
Results: benchmarks/results/train_throughput.json.

    python benchmarks/train_throughput.py [--steps 8] [--batch 8] [--frames 8]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from wpe.io import write_json
from wpe.model.diffusion import Diffusion
from wpe.model.dit import DiT
from wpe.model.presets import get_preset

OUT = Path(__file__).parent / "results" / "train_throughput.json"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--preset", default="cpu")
    p.add_argument("--steps", type=int, default=8)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--action-dim", type=int, default=16, help="4-dim actions x frame skip 4")
    args = p.parse_args()
    cfg = replace(get_preset(args.preset), action_dim=args.action_dim, max_frames=args.frames)
    diffusion = Diffusion()
    models = {prec: DiT(cfg) for prec in ("bf16", "fp32")}
    opts = {k: torch.optim.AdamW(m.parameters(), lr=1e-4) for k, m in models.items()}
    x0 = torch.randn(args.batch, args.frames, cfg.in_channels, cfg.latent_size, cfg.latent_size)
    actions = torch.randn(args.batch, args.frames, cfg.action_dim)
    times: dict[str, list[float]] = {k: [] for k in models}
    for i in range(args.steps + 1):
        for prec, model in models.items():
            start = time.perf_counter()
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
                loss = diffusion.training_loss(lambda x, t: model(x, t, actions), x0)  # noqa: B023 (called here)
            opts[prec].zero_grad()
            loss.backward()
            opts[prec].step()
            if i:  # the first step of each warms up kernels
                times[prec].append(time.perf_counter() - start)
    tokens = args.batch * args.frames * cfg.tokens_per_frame
    med = {k: statistics.median(v) for k, v in times.items()}
    result = {
        "preset": args.preset,
        "batch": args.batch,
        "frames": args.frames,
        "tokens_per_step": tokens,
        "threads": torch.get_num_threads(),
        "seconds_per_step_median": med,
        "tokens_per_s_median": {k: tokens / v for k, v in med.items()},
        "bf16_speedup": med["fp32"] / med["bf16"],
        "seconds_per_step_all": times,
    }
    write_json(OUT, result)
    print(json.dumps({k: v for k, v in result.items() if k != "seconds_per_step_all"}, indent=2))


if __name__ == "__main__":
    main()
