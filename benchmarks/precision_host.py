"""bf16 against fp32 on this host's CPU: matmul peaks and rollouts of the shipped student's 10-step teacher.

bf16 autocast is 1.6x faster than fp32 on a CPU with oneDNN's bf16 kernels (AVX512-BF16, AMX) and
much slower on one without them, where torch emulates it. The machines this project runs on are
not all of one kind, so a figure in seconds says little without this file beside it. Reported: the
CPU, torch's CPU capability and whether it has native bf16 (`wpe.torch_utils.native_cpu_bf16`), the
best n x n matmul FLOP/s in each precision, and generated frames/s of the shipped student's 10-step
teacher (the same network) at c = 4, h = 1, 10 DDIM steps, B rollouts from random frames, the two
precisions interleaved over rounds, medians.

    python benchmarks/precision_host.py          # results/precision_host_<capability>.json
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

import torch

from machine import cpu_model, machine
from network_vs_revision import DEFAULT_RUN, rollout
from rollout import matmul_peak
from wpe.io import write_json
from wpe.model.run import load_world_model
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import WindowSampler
from wpe.torch_utils import native_cpu_bf16

RESULTS = Path(__file__).resolve().parent / "results"
PRECISIONS = {"fp32": torch.float32, "bf16": torch.bfloat16}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", type=Path, default=DEFAULT_RUN, help="world model to roll out")
    p.add_argument("--batch", type=int, default=14, help="rollouts advanced together (the demo's)")
    p.add_argument("--blocks", type=int, default=6, help="timed one-frame blocks per round")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--matmul", type=int, default=512, help="n of the n x n x n matmuls")
    p.add_argument("--out", type=Path, help="results file (default results/precision_host_<capability>.json)")
    args = p.parse_args()

    capability = torch.backends.cpu.get_cpu_capability()
    cpu = torch.device("cpu")
    peaks = {name: matmul_peak(cpu, dtype, args.matmul) / 1e9 for name, dtype in PRECISIONS.items()}
    print(f"{cpu_model()}, {capability}, native bf16 {native_cpu_bf16()}; matmul GFLOP/s {peaks}", flush=True)
    wm = load_world_model(args.run, "cpu")
    samplers = {
        name: WindowSampler(wm.model, wm.diffusion, SamplerConfig(context=4, horizon=1, precision=name))
        for name in PRECISIONS
    }
    for s in samplers.values():  # warm-up: weight casts, allocator, first-call paths
        rollout(s, args.batch, 1)
    fps: dict[str, list[float]] = {name: [] for name in samplers}
    for r in range(args.rounds):
        for name in list(samplers)[:: 1 if r % 2 == 0 else -1]:
            seconds, _ = rollout(samplers[name], args.batch, args.blocks)
            fps[name].append(args.batch * args.blocks / seconds)
        print(f"round {r + 1}: " + ", ".join(f"{n} {v[-1]:.2f} frames/s" for n, v in fps.items()), flush=True)
    med = {name: statistics.median(v) for name, v in fps.items()}
    result = {
        "machine": machine(),
        "native_bf16": native_cpu_bf16(),
        "matmul_gflops": {"n": args.matmul, **peaks},
        "rollout": {
            "batch": args.batch,
            "blocks": args.blocks,
            "frames_per_s": med,
            "bf16_over_fp32": med["bf16"] / med["fp32"],
            "rounds": fps,
        },
    }
    out = args.out or RESULTS / f"precision_host_{capability.lower()}.json"
    write_json(out, result)
    print(f"bf16 / fp32 rollout throughput {result['rollout']['bf16_over_fp32']:.2f}x; wrote {out}")


if __name__ == "__main__":
    main()
