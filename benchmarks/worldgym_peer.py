"""wpe's rollout of an imported WorldGym model against the WorldGym harness's own loop, side by side.

The same random weights run in both: the harness's `WorldModel.generate_chunk` (its KV-cached
loop, the default, and, at ``--uncached-batches``, uncached) on their DiT, and wpe's `Rollouts` on
the import of that DiT (`wpe.model.worldgym`), in one process, interleaved round by round (in
alternating order); medians over rounds.
Each rollout starts from ``--start`` clean latent frames and generates ``--frames`` more one at a
time (h = 1), as their runners do, with wpe's context set to their window - 1 (so both attend to
every frame so far: 8 to 11 context frames with the defaults). Their loop hard-codes CUDA fp16
autocast, which on a CPU is switched off: the harness rows are fp32 there. Their VAE is not used
(decoding is not timed): a stand-in returns the latents.

Also checked, per batch size: one frame generated from the same noise by wpe fp32 (exact cache)
and by each harness loop; wpe agrees with the harness uncached (the same function) to float
rounding, not with its cached loop, whose first step of each frame attends without the causal
mask (a different function).

The harness is not part of wpe: pass a checkout of github.com/world-gymnast/world-model-eval
(``--harness DIR``, the directory holding src/world_model_eval/); it needs ``einops``.

    python benchmarks/worldgym_peer.py --harness ~/world-model-eval            # results/worldgym_peer.json
    python benchmarks/worldgym_peer.py --harness DIR --dim 64 --depth 2 --rounds 1 --out /tmp/p.json  # smoke
"""

from __future__ import annotations

import argparse
import importlib
import json
import statistics
import sys
import time
import types
import warnings
from functools import partial
from pathlib import Path

import torch

from machine import machine
from wpe.io import write_json
from wpe.model.diffusion import Diffusion, ScheduleConfig
from wpe.model.dit import DiT
from wpe.model.worldgym import WorldGymImport, infer_config, to_wpe_state_dict
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler

ROOT = Path(__file__).resolve().parent
OUT = ROOT / "results" / "worldgym_peer.json"
WPE_ROWS = {  # row name -> (precision, rolling cache)
    "wpe fp32 exact": ("fp32", False),
    "wpe bf16 exact": ("bf16", False),
    "wpe bf16 rolling": ("bf16", True),
}


def harness_modules(checkout: Path) -> tuple[types.ModuleType, types.ModuleType, types.ModuleType]:
    """Their model, diffusion and world_model modules, imported from the checkout without their
    package's __init__ (which imports the runners' dependencies: cv2, openai); their vae module (which
    downloads the SD3 VAE when built) is replaced by a stand-in before world_model imports it."""
    src = checkout / "src" if (checkout / "src" / "world_model_eval").is_dir() else checkout
    if not (src / "world_model_eval" / "model.py").is_file():
        sys.exit(f"{checkout}: no world_model_eval/model.py (expected a checkout of world-gymnast/world-model-eval)")
    package = types.ModuleType("world_model_eval")
    package.__path__ = [str(src / "world_model_eval")]
    vae = types.ModuleType("world_model_eval.vae")
    vae.VAE = None
    sys.modules.update({"world_model_eval": package, "world_model_eval.vae": vae})
    names = ("model", "diffusion", "world_model")
    return tuple(importlib.import_module(f"world_model_eval.{n}") for n in names)


class LatentsOut:
    """Stands in for their VAE: `decode` returns the latents (decoding is not what is compared)."""

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return z


def their_dit(model_mod, args: argparse.Namespace) -> torch.nn.Module:
    """Their DiT at the benchmark's shape, every parameter random (their init zeroes the outputs)."""
    rope = {model_mod.AttentionType.SPATIAL: "standard", model_mod.AttentionType.TEMPORAL: "standard"}
    net = model_mod.DiT(
        in_channels=args.channels,
        patch_size=2,
        dim=args.dim,
        num_layers=args.depth,
        num_heads=args.heads,
        action_dim=10,
        max_frames=args.window,
        rope_config={k: model_mod.RotaryType(v) for k, v in rope.items()},
    )
    torch.manual_seed(0)
    with torch.no_grad():
        for p in net.parameters():
            p.normal_(0, 0.02)
    return net.eval()


def harness_rollout(wm_mod, diffusion_mod, net, start, actions, frames: int, cache: bool) -> torch.Tensor:
    """Their generate_chunk loop over ``frames`` new frames from ``start`` (B, n0, H, W, C); the
    noise is drawn by their loop from the global generator (seeded by the caller)."""
    wm = object.__new__(wm_mod.WorldModel)  # their __init__ loads a checkpoint and the SD3 VAE onto CUDA
    wm.device, wm.model, wm.vae = "cpu", net, LatentsOut()
    wm.diffusion = diffusion_mod.Diffusion(timesteps=1000, sampling_timesteps=10, device="cpu")
    wm.chunk_size, wm.cfg, wm.use_kv_cache = 1, 1.0, cache
    wm.batch_size, wm.xs, wm.curr_frame = start.shape[0], start.clone(), start.shape[1]
    wm.actions = actions[:, : start.shape[1]].clone()
    for i in range(frames):
        for _ in wm.generate_chunk(actions[:, start.shape[1] + i]):
            pass
    return wm.xs[:, start.shape[1] :]


def wpe_rollout(model: DiT, start, actions, frames: int, precision: str, rolling: bool, window: int) -> torch.Tensor:
    """wpe's rollouts of the imported model from the same start, one frame per block, context window - 1."""
    config = SamplerConfig(context=window - 1, horizon=1, precision=precision, rolling_cache=rolling)
    sampler = WindowSampler(model, Diffusion(ScheduleConfig(precision="float32")), config)
    b, n0 = start.shape[:2]
    rollouts = Rollouts(sampler, b)
    for i in range(b):
        rollouts.reset(i, start[i].permute(0, 3, 1, 2), actions[i, :n0], seed=i)
    new = rollouts.advance({i: actions[i, n0 : n0 + frames] for i in range(b)}, max_block=1)
    return torch.stack([new[i] for i in range(b)]).permute(0, 1, 3, 4, 2)


def timed(fn) -> tuple[float, torch.Tensor]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--harness", type=Path, required=True, help="checkout of world-gymnast/world-model-eval")
    p.add_argument("--dim", type=int, default=384)
    p.add_argument("--depth", type=int, default=8)
    p.add_argument("--heads", type=int, default=6)
    p.add_argument("--channels", type=int, default=16)
    p.add_argument("--latent", type=int, default=16, help="latent height and width")
    p.add_argument("--window", type=int, default=20)
    p.add_argument("--start", type=int, default=8, help="clean frames each rollout starts from")
    p.add_argument("--frames", type=int, default=4, help="frames generated per rollout")
    p.add_argument("--batches", type=lambda s: [int(v) for v in s.split(",")], default=[1, 8])
    p.add_argument(
        "--uncached-batches",
        type=lambda s: [int(v) for v in s.split(",")],
        default=[1],
        help="batch sizes that also time the harness without its cache (slow: every step re-runs the window)",
    )
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's choice)")
    p.add_argument("--out", type=Path, default=OUT)
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message=".*CUDA is not available.*")  # their autocast("cuda") on a CPU
    model_mod, diffusion_mod, wm_mod = harness_modules(args.harness)

    net = their_dit(model_mod, args)
    state = {k: v.detach() for k, v in net.state_dict().items()}
    config = infer_config(state, WorldGymImport(heads=args.heads, window=args.window), args.latent, "standard")
    ours = DiT(config).eval()
    ours.load_state_dict(to_wpe_state_dict(state, config))

    rows = {
        b: ["harness fp32 cached", *(["harness fp32 uncached"] if b in args.uncached_batches else []), *WPE_ROWS]
        for b in args.batches
    }
    seconds: dict[int, dict[str, list[float]]] = {b: {r: [] for r in rows[b]} for b in args.batches}
    agreement: dict[int, dict[str, float]] = {}
    for rnd in range(args.rounds):
        for b in args.batches:
            g = torch.Generator().manual_seed(b)
            start = torch.randn(b, args.start, args.latent, args.latent, args.channels, generator=g)
            actions = torch.randn(b, args.start + args.frames, 10, generator=g)
            actions[..., -1] = 0  # the last action value is their null flag
            outs = {}
            order = rows[b] if rnd % 2 == 0 else rows[b][::-1]  # interleaved, alternating order
            for row in order:
                if row.startswith("harness"):
                    torch.manual_seed(rnd)
                    cache = row.endswith(" cached")
                    run = partial(harness_rollout, wm_mod, diffusion_mod, net, start, actions, args.frames, cache)
                else:
                    precision, rolling = WPE_ROWS[row]
                    run = partial(wpe_rollout, ours, start, actions, args.frames, precision, rolling, args.window)
                with torch.no_grad():
                    dt, outs[row] = timed(run)
                seconds[b][row].append(dt)
                print(f"round {rnd} B={b} {row}: {b * args.frames / dt:.2f} frames/s", flush=True)
            if rnd == 0:  # the rollouts above draw different noise (theirs: the global generator; wpe: per rollout)
                agreement[b] = same_noise_agreement(wm_mod, diffusion_mod, net, ours, start, actions, args)

    result = {
        "machine": machine(),
        "shape": {k: getattr(args, k) for k in ("dim", "depth", "heads", "channels", "latent", "window")},
        "rollout": {"start_frames": args.start, "new_frames": args.frames, "ddim_steps": 10, "horizon": 1},
        "rounds": args.rounds,
        "frames_per_s": {
            str(b): {r: b * args.frames / statistics.median(s) for r, s in by_row.items()}
            for b, by_row in seconds.items()
        },
        "speedup_vs_harness_cached": {
            str(b): {
                r: statistics.median(by_row["harness fp32 cached"]) / statistics.median(s) for r, s in by_row.items()
            }
            for b, by_row in seconds.items()
        },
        "max_abs_difference": {str(b): v for b, v in agreement.items()},
    }
    write_json(args.out, result)
    print(
        json.dumps(
            {k: result[k] for k in ("frames_per_s", "speedup_vs_harness_cached", "max_abs_difference")}, indent=2
        )
    )


def same_noise_agreement(wm_mod, diffusion_mod, net, ours: DiT, start, actions, args) -> dict[str, float]:
    """Max |difference| of one generated frame between wpe fp32 and each harness loop, all from the same
    noise (their loop's first draw after seeding), 19 context frames at most as theirs."""
    out = {}
    b = start.shape[0]
    torch.manual_seed(123)
    noise = torch.randn(b, 1, *start.shape[2:])
    sampler = WindowSampler(
        ours, Diffusion(ScheduleConfig(precision="float32")), SamplerConfig(context=args.window - 1, precision="fp32")
    )
    n0 = start.shape[1]
    with torch.no_grad():
        mine, _ = sampler.block(
            start.permute(0, 1, 4, 2, 3), actions[:, :n0], actions[:, n0 : n0 + 1], noise.permute(0, 1, 4, 2, 3)
        )
        for cache in (False, True):
            torch.manual_seed(123)
            theirs = harness_rollout(wm_mod, diffusion_mod, net, start, actions, 1, cache)
            name = "cached" if cache else "uncached"
            out[f"one frame, same noise: wpe fp32 vs harness {name}"] = float(
                (mine.permute(0, 1, 3, 4, 2) - theirs).abs().max()
            )
    return out


if __name__ == "__main__":
    main()
