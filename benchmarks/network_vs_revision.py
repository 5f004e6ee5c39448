"""The DiT of this tree against the DiT of an earlier revision: same weights, same sampler, one process.

Speed changes to `wpe/model/dit.py` are a few percent each, below this machine's run-to-run noise
(runs of one tree differ by 10-20%), so two runs one after the other cannot tell them apart. Here
both networks live in one process: the revision's ``src/wpe/model/dit.py`` (read with ``git show``)
is imported as a module of its own, loaded with this tree's weights, and both drive this tree's
`WindowSampler`/`Rollouts` (so the comparison is of the network alone, and the revision's dit.py
must fit this tree's sampler and KV cache). Rounds alternate which network runs first; per round
each one rolls out B rollouts for ``--blocks`` blocks from the same seeds. Reported per
configuration: medians of generated frames/s, their ratio (this tree / the revision), and the
largest difference of the final latents (fp32: float rounding, a check that both compute the same
function; bf16 rollouts drift apart as rounding compounds over blocks).

    python benchmarks/network_vs_revision.py --rev 9029680        # results/network_vs_revision.json
    python benchmarks/network_vs_revision.py --rev HEAD --batches 1 --rounds 1 --blocks 1 --out /tmp/n.json
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from machine import machine
from wpe.io import write_json
from wpe.model.run import load_world_model
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler
from wpe.suite import SHIPPED_TEACHER

ROOT = Path(__file__).resolve().parent
REPO = ROOT.parent
OUT = ROOT / "results" / "network_vs_revision.json"
DEFAULT_RUN = SHIPPED_TEACHER  # the shipped student's network, as these benchmarks time it: 10 DDIM steps


def dit_at(rev: str):
    """The module ``src/wpe/model/dit.py`` as it was at git revision ``rev``."""
    source = subprocess.run(
        ["git", "-C", str(REPO), "show", f"{rev}:src/wpe/model/dit.py"], capture_output=True, text=True
    )
    if source.returncode:
        sys.exit(f"git show {rev}:src/wpe/model/dit.py failed: {source.stderr.strip()}")
    path = Path(tempfile.mkdtemp()) / "dit_at_revision.py"
    path.write_text(source.stdout)
    spec = importlib.util.spec_from_file_location("dit_at_revision", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def rollout(sampler: WindowSampler, batch: int, blocks: int, seed: int = 0) -> tuple[float, torch.Tensor]:
    """Seconds for ``blocks`` one-frame blocks of ``batch`` rollouts from one random frame each, and
    their latents."""
    cfg = sampler.model.config
    g = torch.Generator().manual_seed(seed)
    rollouts = Rollouts(sampler, batch)
    for i in range(batch):
        frame = torch.randn(1, cfg.in_channels, cfg.latent_size, cfg.latent_size, generator=g)
        rollouts.reset(i, frame, torch.randn(1, cfg.action_dim, generator=g), seed=seed + i)
    actions = torch.randn(blocks, batch, 1, cfg.action_dim, generator=g)
    start = time.perf_counter()
    for a in actions:
        rollouts.advance({i: a[i] for i in range(batch)})
    return time.perf_counter() - start, torch.stack([rollouts.latents(i) for i in range(batch)])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rev", required=True, help="git revision whose dit.py is the baseline")
    p.add_argument("--run", type=Path, default=DEFAULT_RUN, help="world model whose weights both networks load")
    p.add_argument("--batches", type=lambda s: [int(v) for v in s.split(",")], default=[1, 14])
    p.add_argument("--precisions", type=lambda s: s.split(","), default=["bf16", "fp32"])
    p.add_argument("--context", type=int, default=4)
    p.add_argument("--blocks", type=int, default=10, help="timed one-frame blocks per round")
    p.add_argument("--rounds", type=int, default=7)
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()

    wm = load_world_model(args.run, "cpu")
    baseline = dit_at(args.rev).DiT(wm.model.config).eval()
    baseline.load_state_dict(wm.model.state_dict())
    networks = {"revision": baseline, "tree": wm.model}
    rows = []
    for precision in args.precisions:
        cfg = SamplerConfig(context=args.context, horizon=1, precision=precision)
        samplers = {name: WindowSampler(net, wm.diffusion, cfg) for name, net in networks.items()}
        for batch in args.batches:
            for s in samplers.values():  # warm-up: weight casts, allocator, first-call paths
                rollout(s, batch, 2)
            fps: dict[str, list[float]] = {name: [] for name in samplers}
            for r in range(args.rounds):
                latents = {}
                for name in list(samplers)[:: 1 if r % 2 == 0 else -1]:
                    seconds, latents[name] = rollout(samplers[name], batch, args.blocks)
                    fps[name].append(batch * args.blocks / seconds)
            med = {name: statistics.median(v) for name, v in fps.items()}
            row = {
                "precision": precision,
                "batch": batch,
                "frames_per_s": med,
                "ratio": med["tree"] / med["revision"],
                "max_abs_difference": (latents["tree"] - latents["revision"]).abs().max().item(),
                "rounds": fps,
            }
            rows.append(row)
            print(
                f"{precision} B={batch}: revision {med['revision']:.2f}, tree {med['tree']:.2f} frames/s, "
                f"{row['ratio']:.3f}x, max |d latents| {row['max_abs_difference']:.1e}",
                flush=True,
            )
    write_json(
        args.out,
        {
            "machine": machine(),
            "revision": subprocess.run(
                ["git", "-C", str(REPO), "rev-parse", args.rev], capture_output=True, text=True
            ).stdout.strip(),
            "run": str(args.run.relative_to(REPO) if args.run.is_relative_to(REPO) else args.run),
            "context": args.context,
            "horizon": 1,
            "blocks": args.blocks,
            "rounds": args.rounds,
            "rows": rows,
        },
    )


if __name__ == "__main__":
    main()
