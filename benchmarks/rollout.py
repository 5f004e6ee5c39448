"""Rollout-engine throughput: KV-cached (per block, and rolling across blocks) vs uncached
sampling vs the naive reference algorithm.

For each preset, precision, batch B, context c and horizon h, B rollouts with c frames of
history generate blocks of h frames (`wpe.rollout.sampler.Rollouts`: the exact per-block
cache, the approximate rolling cache, or no cache), or the naive reference re-denoises the
whole c + h window every block (`reference_sampler.reference_block`). Reported
per configuration: generated frames/s, peak memory (CUDA: allocator peak; CPU: peak growth of
the C heap in use, sampled every 2 ms), achieved FLOP/s and its fraction of this machine's
measured matmul peak.
Derived: cached / rolling / uncached / naive speed-ups, batch-scaling efficiency
fps(B) / (B fps(1)), bf16 / fp32 throughput, the fidelity cost of bf16 and of the rolling cache
against fp32 with the exact cache (same noise), `torch.compile` vs eager, and the end-to-end
time of a 150-step `WorldModelEnv` episode (reset, steps with decoding, full video).

The models carry random weights (throughput does not depend on them) and a window stretched
to the largest c + h measured (rotary positions: ``max_frames`` is only a bound). FLOPs are
counted per frame-pass with `torch.utils.flop_counter` (one frame through the network), times
the frame-passes the sampler counts (per block: cached c + h*S + h - 1, rolling the same with
min(h, c) in place of c, uncached (c + h)*R, naive (c + h)*S, with S DDIM steps and
R = S + lag*(h - 1) schedule rows; at h = 1 the exact cache's best possible speed-up is
(c + 1) S / (c + S), 5.0 at c = 8, S = 10, the rolling cache's (c + 1) S / (1 + S), 8.2). Configurations whose
estimated time exceeds ``--max-config-seconds`` are skipped and listed (on CPU the ``small``
preset at large B, c, h takes hours). Pass ``--run`` for a trained world model: the bf16
fidelity figures and the episode then use it instead of random weights.

    python benchmarks/rollout.py                                  # full grid, results/rollout.json + docs
    python benchmarks/rollout.py --quick --out /tmp/r.json --md /tmp/r.md    # smoke run, seconds
    python benchmarks/rollout.py --device cuda --presets small --run runs/wm
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import json
import os
import platform
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from reference_sampler import reference_block
from wpe.data.actions import ActionNormalizer
from wpe.io import write_json
from wpe.model.codecs import ConvAutoencoder
from wpe.model.diffusion import Diffusion
from wpe.model.dit import DiT
from wpe.model.presets import get_preset
from wpe.model.run import RunConfig, RunData, WorldModel, load_world_model
from wpe.rollout.config import SamplerConfig
from wpe.rollout.env import WorldModelEnv
from wpe.rollout.sampler import Rollouts, WindowSampler

ROOT = Path(__file__).resolve().parent
OUT = ROOT / "results" / "rollout.json"
MD = ROOT.parent / "docs" / "rollout-benchmark.md"
METHODS = ("cached", "rolling", "uncached", "naive")


# --- measurement helpers ---------------------------------------------------------------------


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class _MallInfo2(ctypes.Structure):
    _fields_ = [
        (name, ctypes.c_size_t)
        for name in (
            "arena",
            "ordblks",
            "smblks",
            "hblks",
            "hblkhd",
            "usmblks",
            "fsmblks",
            "uordblks",
            "fordblks",
            "keepcost",
        )
    ]


def _heap_reader():
    """Bytes in use on the C heap (glibc mallinfo2: what tensors hold, freed memory excluded), else RSS."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"))
        libc.mallinfo2.restype = _MallInfo2

        def in_use() -> int:
            m = libc.mallinfo2()
            return m.uordblks + m.hblkhd

        in_use()
        return in_use, "heap in use (mallinfo2)"
    except (AttributeError, OSError, TypeError):

        def rss() -> int:
            with open("/proc/self/statm") as fh:
                return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

        return rss, "resident set size"


_IN_USE, CPU_MEMORY = _heap_reader()


class PeakMemory:
    """Peak memory growth inside the block, in MiB: CUDA allocator peak, or the C heap in use
    (sampled every 2 ms) on CPU."""

    def __init__(self, device: torch.device):
        self.device, self.peak_mib = device, 0.0

    def __enter__(self) -> PeakMemory:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            self._base = torch.cuda.memory_allocated(self.device)
            return self
        self._base = self._peak = _IN_USE()
        self._stop = threading.Event()

        def sample() -> None:
            while not self._stop.wait(0.002):
                self._peak = max(self._peak, _IN_USE())

        self._thread = threading.Thread(target=sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            peak = torch.cuda.max_memory_allocated(self.device)
        else:
            self._stop.set()
            self._thread.join()
            peak = max(self._peak, _IN_USE())
        self.peak_mib = max(peak - self._base, 0) / 2**20


def matmul_peak(device: torch.device, dtype: torch.dtype, n: int, seconds: float = 1.0) -> float:
    """Best FLOP/s of an n x n x n matmul on this machine (the roofline the rollouts are measured against)."""
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    a @ b
    best, start = 0.0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        sync(device)
        t = time.perf_counter()
        a @ b
        sync(device)
        best = max(best, 2 * n**3 / (time.perf_counter() - t))
    return best


def build_model(preset: str, max_frames: int, device: torch.device, seed: int = 0) -> DiT:
    torch.manual_seed(seed)
    model = DiT(replace(get_preset(preset), max_frames=max_frames))
    with torch.no_grad():
        for p in model.parameters():  # random weights everywhere (adaLN-Zero would zero the output)
            p.normal_(0, 0.02)
    return model.to(device).eval()


def frame_flops(model: DiT, device: torch.device) -> float:
    """FLOPs of one frame through the network (matmuls, convolutions and attention)."""
    cfg = model.config
    x = torch.randn(1, 1, cfg.in_channels, cfg.latent_size, cfg.latent_size, device=device)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(x, torch.zeros(1, 1, dtype=torch.long, device=device), torch.zeros(1, 1, cfg.action_dim, device=device))
    return float(counter.get_total_flops())


def frame_passes(method: str, c: int, h: int, steps: int, lag: int) -> int:
    """Frames through the network per block of h frames after c context frames (for estimates;
    the rows report the sampler's own count)."""
    rows = steps + lag * (h - 1)
    new = h * steps + (h - 1 if lag else 0)
    return {"cached": c + new, "rolling": min(h, c) + new, "uncached": (c + h) * rows, "naive": (c + h) * steps}[method]


def time_blocks(
    sampler: WindowSampler, method: str, b: int, c: int, h: int, blocks: int, device: torch.device, seed: int = 0
) -> tuple[float, float, int]:
    """Seconds for ``blocks`` blocks of B x h frames (after one untimed warm-up block, which also
    fills the rolling cache), peak MiB, and the frames the network processed."""
    cfg = sampler.model.config
    g = torch.Generator(device="cpu").manual_seed(seed)
    lat = (cfg.in_channels, cfg.latent_size, cfg.latent_size)
    hist = torch.randn(b, c, *lat, generator=g).to(device)
    hist_a = torch.randn(b, c, cfg.action_dim, generator=g).to(device)
    acts = torch.randn(b, h, cfg.action_dim, generator=g).to(device)
    if method == "naive":

        def run_block() -> None:
            reference_block(sampler, hist, hist_a, acts)
    else:
        rollouts = Rollouts(sampler, b)
        for i in range(b):
            rollouts.reset(i, hist[i], hist_a[i], seed=seed + i)

        def run_block() -> None:
            rollouts.advance({i: acts[i] for i in range(b)}, max_block=h)

    run_block()
    sync(device)
    passes = sampler.frame_passes
    with PeakMemory(device) as mem:
        start = time.perf_counter()
        for _ in range(blocks):
            run_block()
        sync(device)
        seconds = time.perf_counter() - start
    return seconds, mem.peak_mib, sampler.frame_passes - passes


# --- the parts of the report ------------------------------------------------------------------


def throughput_grid(args: argparse.Namespace, device: torch.device, peaks: dict[str, float]) -> tuple[list, list]:
    rows, skipped = [], []
    max_frames = max(args.contexts) + max(args.horizons)
    for preset in args.presets:
        model = build_model(preset, max_frames, device)
        flops = frame_flops(model, device)
        diffusion = Diffusion()
        for precision in args.precisions:
            # seconds per frame-pass, from a batch of 8 frames, to skip configurations that would take hours
            probe = WindowSampler(model, diffusion, SamplerConfig(context=1, horizon=1, precision=precision))
            sec, _, _ = time_blocks(replace_cfg(probe, ddim_steps=1, use_cache=False), "uncached", 4, 1, 1, 1, device)
            t_pass = sec / (4 * 2)
            for method in args.methods:
                sampler = WindowSampler(
                    model,
                    diffusion,
                    SamplerConfig(
                        context=max(args.contexts),
                        horizon=1,
                        ddim_steps=args.ddim_steps,
                        lag=args.lag,
                        use_cache=method != "uncached",
                        rolling_cache=method == "rolling",
                        precision=precision,
                    ),
                )
                for b in args.batches:
                    for c in args.contexts:
                        for h in args.horizons:
                            sampler = replace_cfg(sampler, context=c)
                            passes = frame_passes(method, c, h, args.ddim_steps, args.lag)
                            est = t_pass * passes * b * (args.blocks + 1)
                            key = dict(preset=preset, precision=precision, method=method, B=b, c=c, h=h)
                            if est > args.max_config_seconds:
                                skipped.append({**key, "estimated_s": round(est, 1)})
                                continue
                            seconds, mib, done = time_blocks(sampler, method, b, c, h, args.blocks, device)
                            achieved = flops * done / seconds
                            rows.append(
                                {
                                    **key,
                                    "frames_per_s": b * h * args.blocks / seconds,
                                    "seconds": seconds,
                                    "peak_mib": mib,
                                    "passes_per_frame": done / (b * h * args.blocks),
                                    "gflop_per_frame": flops * done / (b * h * args.blocks) / 1e9,
                                    "achieved_tflops": achieved / 1e12,
                                    "fraction_of_matmul_peak": achieved / peaks[precision],
                                }
                            )
                            print(
                                f"{preset} {precision} {method:8s} B={b:2d} c={c} h={h}: "
                                f"{rows[-1]['frames_per_s']:9.2f} frames/s, {mib:7.1f} MiB, "
                                f"{rows[-1]['fraction_of_matmul_peak']:.1%} of peak",
                                flush=True,
                            )
    return rows, skipped


def replace_cfg(sampler: WindowSampler, **changes) -> WindowSampler:
    """The same model under another sampler configuration (no re-compilation of the window check)."""
    cfg = replace(sampler.config, **changes)
    out = WindowSampler.__new__(WindowSampler)
    out.model, out.diffusion, out.config, out._net = sampler.model, sampler.diffusion, cfg, sampler._net
    out.frame_passes = 0
    return out


def derived(rows: list[dict], steps: int, lag: int) -> dict:
    """Speed-ups of the cache, batch scaling, and bf16 gains, from the grid rows."""
    by = {(r["preset"], r["precision"], r["method"], r["B"], r["c"], r["h"]): r["frames_per_s"] for r in rows}
    ratios = [("cached", "uncached"), ("cached", "naive"), ("rolling", "uncached"), ("rolling", "cached")]
    out: dict = {f"{a}_over_{b}": {} for a, b in ratios}
    out.update(batch_efficiency={}, bf16_over_fp32={})
    for (p, prec, m, b, c, h), fps in by.items():
        tag = f"{p}/{prec}/B={b}/c={c}/h={h}"
        for method, other in ratios:
            if m == method and (p, prec, other, b, c, h) in by:
                out[f"{method}_over_{other}"][tag] = fps / by[(p, prec, other, b, c, h)]
        if (p, prec, m, 1, c, h) in by and b > 1:
            out["batch_efficiency"][f"{p}/{prec}/{m}/B={b}/c={c}/h={h}"] = fps / (b * by[(p, prec, m, 1, c, h)])
        if prec == "bf16" and (p, "fp32", m, b, c, h) in by:
            out["bf16_over_fp32"][f"{p}/{m}/B={b}/c={c}/h={h}"] = fps / by[(p, "fp32", m, b, c, h)]
    targets = {}
    # The exact cache cannot skip the c context passes of a block, so in frame-passes its best
    # possible ratio is (c + h) R / (c + h R): 5.0 at c=8, h=1 with 10 DDIM steps; the rolling
    # cache computes one context frame per block instead of c.
    for method in ("cached", "rolling"):
        ceiling = frame_passes("uncached", 8, 1, steps, lag) / frame_passes(method, 8, 1, steps, lag)
        for tag, ratio in out[f"{method}_over_uncached"].items():
            if "/c=8/h=1" in tag:
                targets[f"{method}/{tag}"] = {
                    "over_uncached": ratio,
                    "frame_pass_ceiling": ceiling,
                    "meets_5x": ratio >= 5,
                }
    out["target_c8_h1_5x"] = targets
    return out


def sampler_fidelity(
    model: DiT, diffusion: Diffusion, codec, device: torch.device, frames: int, c: int, steps: int, **variant
) -> dict:
    """A sampler ``variant`` (e.g. precision="bf16", rolling_cache=True) against fp32 with the exact
    cache, on the same noise: open-loop latents (and decoded frames where a codec is given)."""
    cfg = model.config
    g = torch.Generator().manual_seed(0)
    ctx = torch.randn(2, c, cfg.in_channels, cfg.latent_size, cfg.latent_size, generator=g).to(device)
    acts = torch.randn(2, c + frames, cfg.action_dim, generator=g).to(device)
    out = {}
    for name, changes in (("reference", {}), ("variant", variant)):
        base = SamplerConfig(context=c, horizon=1, ddim_steps=steps, precision="fp32")
        sampler = WindowSampler(model, diffusion, replace(base, **changes))
        out[name] = sampler.generate(ctx, acts, generator=torch.Generator(device=device).manual_seed(1))
    ref, var = out["reference"], out["variant"]
    err = (var - ref).flatten(2).norm(dim=-1) / ref.flatten(2).norm(dim=-1).clamp(min=1e-8)
    res = {
        "variant": variant,
        "frames": frames,
        "context": c,
        "latent_rel_error_mean": float(err.mean()),
        "latent_rel_error_first_frame": float(err[:, 0].mean()),
        "latent_rel_error_last_frame": float(err[:, -1].mean()),
    }
    if codec is not None:
        a = codec.decode(ref).float() / 255
        b = codec.decode(var).float() / 255
        mse = ((a - b) ** 2).mean().clamp(min=1e-12)
        res["decoded_psnr_db_vs_reference"] = float(10 * torch.log10(1 / mse))
    return res


def stand_in_world_model(preset: str, device: torch.device, max_frames: int) -> WorldModel:
    """A random-weight world model of the preset's shape with a random conv codec (decoding costs)."""
    cfg = get_preset(preset)
    size = 64 if preset == "cpu" else 256
    down = size // cfg.latent_size
    codec = ConvAutoencoder(downsample=down, latent_channels=cfg.in_channels, base_channels=32)
    model = build_model(preset, max_frames, device)
    a = cfg.action_dim
    data = RunData(
        height=size,
        width=size,
        action_dim=a,
        frame_skip=1,
        action_norm=ActionNormalizer((0.0,) * a, (1.0,) * a),
        fps=80.0,
        action_names=tuple(f"a{i}" for i in range(a)),
        action_low=(-1.0,) * a,
        action_high=(1.0,) * a,
        camera="",
    )
    return WorldModel(
        model=model,
        codec=codec.to(device).eval(),
        diffusion=Diffusion(),
        config=RunConfig(model=model.config, data=data),
        step=0,
    )


def episode_time(
    wm: WorldModel, b: int, steps: int, c: int, precision: str, ddim_steps: int, rolling_cache: bool = False
) -> dict:
    """Wall time of one ``steps``-raw-step episode per rollout in WorldModelEnv, one WM frame per env step."""
    env = WorldModelEnv(
        wm,
        b,
        max_steps=steps,
        sampler=SamplerConfig(
            context=min(c, wm.model.config.max_frames - 1),
            precision=precision,
            ddim_steps=ddim_steps,
            rolling_cache=rolling_cache,
        ),
    )
    data = wm.config.data
    rng = np.random.default_rng(0)
    first = rng.integers(0, 256, (b, data.height, data.width, 3), dtype=np.uint8)
    low, high = env.action_low, env.action_high
    start = time.perf_counter()
    env.reset(seed=0, options={"frames": first})
    n = 0
    while not env.done.all():
        env.step(rng.uniform(low, high, (b, env.frame_skip, env.action_dim)).astype(np.float32))
        n += 1
    stepped = time.perf_counter() - start
    videos = env.videos()
    total = time.perf_counter() - start
    return {
        "B": b,
        "raw_steps": steps,
        "env_steps": n,
        "context": env.sampler.config.context,
        "precision": precision,
        "rolling_cache": rolling_cache,
        "seconds_steps": stepped,
        "seconds_with_video": total,
        "ms_per_env_step": 1000 * stepped / n,
        "video_frames": len(videos[0]),
    }


def compile_check(args: argparse.Namespace, device: torch.device) -> dict:
    """torch.compile (inductor) against eager on the cpu preset, cached, B=8, c=4, h=1."""
    model = build_model("cpu", 9, device)
    res = {"config": "cpu preset, cached, B=8, c=4, h=1"}
    for precision in args.precisions:
        for compiled in (False, True):
            sampler = WindowSampler(
                model,
                Diffusion(),
                SamplerConfig(context=4, horizon=1, ddim_steps=args.ddim_steps, precision=precision, compile=compiled),
            )
            t = time.perf_counter()
            try:
                time_blocks(sampler, "cached", 8, 4, 1, 1, device)  # includes the compilation
            except Exception as exc:  # inductor needs a C++ toolchain; report instead of failing the benchmark
                res[f"{precision}/compiled"] = {"error": f"{type(exc).__name__}: {exc}"[:500]}
                continue
            first = time.perf_counter() - t
            seconds, _, _ = time_blocks(sampler, "cached", 8, 4, 1, args.blocks, device)
            res[f"{precision}/{'compiled' if compiled else 'eager'}"] = {
                "frames_per_s": 8 * args.blocks / seconds,
                "first_call_s": first,
            }
        e, c = res.get(f"{precision}/eager", {}), res.get(f"{precision}/compiled", {})
        if "frames_per_s" in e and "frames_per_s" in c:
            res[f"{precision}/speedup"] = c["frames_per_s"] / e["frames_per_s"]
    res["pays"] = any(v > 1.1 for k, v in res.items() if k.endswith("/speedup"))
    return res


def markdown(result: dict) -> str:
    lines = [
        "# Rollout benchmark",
        "",
        f"Machine: {result['machine']}; device {result['device']}; "
        f"{result['threads']} threads; DDIM steps {result['settings']['ddim_steps']}, lag {result['settings']['lag']}.",
        "",
        "Matmul peak (TFLOP/s): " + ", ".join(f"{k} {v / 1e12:.3f}" for k, v in result["matmul_peak"].items()),
        "",
        "| preset | precision | method | B | c | h | frames/s | peak MiB | % of matmul peak |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['preset']} | {r['precision']} | {r['method']} | {r['B']} | {r['c']} | {r['h']} | "
            f"{r['frames_per_s']:.2f} | {r['peak_mib']:.1f} | {100 * r['fraction_of_matmul_peak']:.1f} |"
        )
    d = result["derived"]
    for name in ("cached_over_uncached", "rolling_over_uncached", "rolling_over_cached"):
        lines += ["", f"## {name.replace('_', ' ').capitalize()}", ""] + [
            f"- {k}: {v:.2f}x" for k, v in d[name].items()
        ]
    lines += ["", "## Batch efficiency fps(B) / (B fps(1))", ""] + [
        f"- {k}: {v:.2f}" for k, v in d["batch_efficiency"].items()
    ]
    lines += ["", "## Target: cached over uncached at c=8, h=1 (>= 5x)", ""] + [
        f"- {k}: {v['over_uncached']:.2f}x (frame-pass ceiling {v['frame_pass_ceiling']:.2f}x)"
        for k, v in d["target_c8_h1_5x"].items()
    ]
    lines += ["", "## bf16 over fp32 throughput", ""] + [f"- {k}: {v:.2f}x" for k, v in d["bf16_over_fp32"].items()]
    for name in ("bf16_fidelity", "rolling_cache_fidelity", "compile", "episode"):
        if result.get(name):
            lines += ["", f"## {name}", "", "```json", json.dumps(result[name], indent=2), "```"]
    if result["skipped"]:
        lines += ["", f"## Skipped ({len(result['skipped'])} configurations over the time limit)", ""]
        lines += [
            f"- {s['preset']}/{s['precision']}/{s['method']} B={s['B']} c={s['c']} h={s['h']}: ~{s['estimated_s']} s"
            for s in result["skipped"]
        ]
    return "\n".join(lines) + "\n"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ints = lambda s: [int(x) for x in s.split(",")]  # noqa: E731
    words = lambda s: s.split(",")  # noqa: E731
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--presets", type=words, default=["cpu", "small"])
    p.add_argument("--precisions", type=words, default=["fp32", "bf16"])
    p.add_argument("--methods", type=words, default=list(METHODS))
    p.add_argument("--batches", type=ints, default=[1, 8, 32])
    p.add_argument("--contexts", type=ints, default=[1, 4, 8])
    p.add_argument("--horizons", type=ints, default=[1, 4, 8])
    p.add_argument("--ddim-steps", type=int, default=10)
    p.add_argument("--lag", type=int, default=1)
    p.add_argument("--blocks", type=int, default=3, help="timed blocks per configuration (after one warm-up)")
    p.add_argument("--max-config-seconds", type=float, default=120.0)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--run", default=None, help="a trained world-model run for the fidelity and episode figures")
    p.add_argument("--episode-steps", type=int, default=150)
    p.add_argument("--episode-batches", type=ints, default=[1, 8])
    p.add_argument("--no-compile", action="store_true")
    p.add_argument("--quick", action="store_true", help="smoke settings: seconds, not hours")
    p.add_argument("--out", type=Path, default=OUT)
    p.add_argument("--md", type=Path, default=MD)
    args = p.parse_args()
    if args.quick:
        args.presets, args.batches, args.contexts, args.horizons = ["cpu"], [1, 2], [1, 4], [1, 2]
        args.ddim_steps, args.blocks, args.episode_steps, args.episode_batches = 2, 1, 4, [1]
        args.max_config_seconds, args.no_compile = 10.0, True
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    big = 4096 if device.type == "cuda" else 2048
    peaks = {"fp32": matmul_peak(device, torch.float32, big), "bf16": matmul_peak(device, torch.bfloat16, big)}
    print("matmul peak TFLOP/s:", {k: round(v / 1e12, 3) for k, v in peaks.items()}, flush=True)

    rows, skipped = throughput_grid(args, device, peaks)
    if args.run:
        wm = load_world_model(args.run, device)
        fid_model, codec, source = wm.model, wm.codec, args.run
    else:
        wm = stand_in_world_model(args.presets[0], device, max(args.contexts) + 1)
        fid_model, codec, source = wm.model, wm.codec, f"random weights ({args.presets[0]} preset)"
    c_fid = min(4, fid_model.config.max_frames - 1)
    n_fid = 4 if args.quick else 16
    fidelity = {
        "model": source,
        **sampler_fidelity(fid_model, wm.diffusion, codec, device, n_fid, c_fid, args.ddim_steps, precision="bf16"),
    }
    rolling = {
        "model": source,
        "runs": [
            sampler_fidelity(fid_model, wm.diffusion, codec, device, n_fid, c, args.ddim_steps, rolling_cache=True)
            for c in sorted({c_fid, fid_model.config.max_frames - 1})
        ],
    }
    episodes = [
        episode_time(wm, b, args.episode_steps, 4, prec, args.ddim_steps, rolling)
        for b in args.episode_batches
        for prec in args.precisions
        for rolling in (False, True)
    ]
    compiled = None if args.no_compile else compile_check(args, device)

    result = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "device": str(device) if device.type == "cpu" else torch.cuda.get_device_name(device),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "memory": "CUDA allocator peak" if device.type == "cuda" else CPU_MEMORY,
        "settings": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
        "matmul_peak": peaks,
        "rows": rows,
        "skipped": skipped,
        "derived": derived(rows, args.ddim_steps, args.lag),
        "bf16_fidelity": fidelity,
        "rolling_cache_fidelity": rolling,
        "episode": {"model": source, "runs": episodes},
        "compile": compiled,
    }
    write_json(args.out, result)
    args.md.parent.mkdir(parents=True, exist_ok=True)
    args.md.write_text(markdown(result))
    print(
        json.dumps(
            {k: result[k] for k in ("derived", "bf16_fidelity", "rolling_cache_fidelity", "episode", "compile")},
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
