"""How faithfully the world model follows actions: open-loop rollouts against the true video.

Every figure (`wpe.studies.metrics`) comes with the repeat-last-frame baseline (the last
context frame held still), which a static scene makes hard to beat on whole-frame error; the
moving region is where a model that ignores its actions cannot hide, and swapping in another
episode's actions measures whether the model listens to them at all.

`FidelityReport.to_json`, `codec_floor`, `plot_error_vs_time` and `format_table` are the
outputs `wpe fidelity` and `benchmarks/world_model_targets.py` share.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from wpe.data.actions import frame_actions
from wpe.data.episode import Episode
from wpe.data.video import write_video
from wpe.errors import WpeError
from wpe.io import atomic_path
from wpe.model.run import WorldModel
from wpe.rollout.config import OPEN_LOOP, SamplerConfig
from wpe.rollout.sampler import WindowSampler
from wpe.studies.common import jsonable, nanmean, ratio
from wpe.studies.metrics import frame_metrics


class FidelityError(WpeError, ValueError):
    """Episodes or settings a fidelity run cannot use."""


@dataclass(frozen=True)
class FidelityConfig:
    frames: int = 32  # frames generated open-loop after the context
    sampler: SamplerConfig = OPEN_LOOP  # its context is the true frames each rollout starts from
    moving_threshold: float = 0.1  # max-channel |true - last context| in [0, 1] that counts as moving
    batch: int = 16
    seed: int = 0
    start: int = 0  # world-model frames skipped before the context (aligns targets across contexts)
    lpips: bool = False  # also LPIPS, from local weights (wpe.studies.lpips)

    def __post_init__(self) -> None:
        if self.sampler.context is None or self.sampler.horizon is None:
            raise FidelityError(
                "fidelity needs an explicit sampler context (the true frames each rollout starts from) and horizon "
                "(frames per block), e.g. wpe.rollout.config.OPEN_LOOP's"
            )
        if self.frames < 1 or self.start < 0:
            raise FidelityError(f"need frames >= 1 and start >= 0, got frames={self.frames}, start={self.start}")

    @property
    def context(self) -> int:
        """World-model frames of true context."""
        return self.sampler.context


def frames_needed(cfg: FidelityConfig, frame_skip: int) -> int:
    """Raw frames an episode needs for ``cfg``'s start, context and generated frames."""
    return (cfg.start + cfg.context + cfg.frames - 1) * frame_skip + 1


@dataclass
class EpisodeView:
    """An episode seen at world-model frame rate: context + generated frames from its start."""

    episode: Episode
    frames: np.ndarray  # uint8 (c + n, H, W, 3)
    masks: np.ndarray | None  # uint8 (c + n, H, W)
    actions: np.ndarray  # (c + n, k*A) normalised frame actions


def episode_view(wm: WorldModel, ep: Episode, cfg: FidelityConfig) -> EpisodeView | None:
    k = wm.frame_skip
    if len(ep) < frames_needed(cfg, k):
        return None
    idx = (cfg.start + np.arange(cfg.context + cfg.frames)) * k
    acts = frame_actions(wm.normalizer(ep.actions), k)[idx]
    return EpisodeView(ep, ep.frames[idx], None if ep.masks is None else ep.masks[idx], acts)


def _sampler(wm: WorldModel, cfg: FidelityConfig) -> WindowSampler:
    try:
        return WindowSampler.for_world_model(wm, cfg.sampler)
    except ValueError as exc:
        raise FidelityError(str(exc)) from None


@torch.no_grad()
def generate(
    wm: WorldModel, sampler: WindowSampler, context: np.ndarray, actions: np.ndarray, cfg: FidelityConfig
) -> np.ndarray:
    """uint8 context (B, c, H, W, 3) and actions (B, c + n, k*A) -> uint8 generated (B, n, H, W, 3)."""
    device = next(wm.model.parameters()).device
    g = torch.Generator(device=device).manual_seed(cfg.seed)
    out = []
    for i in range(0, len(context), cfg.batch):
        z = wm.codec.encode(torch.from_numpy(context[i : i + cfg.batch]).to(device))
        a = torch.from_numpy(actions[i : i + cfg.batch]).to(device)
        gen = sampler.generate(z, a, generator=g)
        out.append(wm.codec.decode(gen.float()).cpu().numpy())
    return np.concatenate(out)


@dataclass
class FidelityReport:
    config: FidelityConfig
    episodes: list[str]
    model: dict[str, np.ndarray]  # metric -> (B, T)
    baseline: dict[str, np.ndarray]  # repeat-last-frame
    swapped: dict[str, np.ndarray] = field(default_factory=dict)  # under another episode's actions
    generated: np.ndarray | None = None  # uint8 (B, T, H, W, 3)
    true: np.ndarray | None = None
    swapped_generated: np.ndarray | None = None  # uint8 (P, T, H, W, 3), rows of `paired`
    paired: list[int] = field(default_factory=list)  # episodes with a same-task partner; rows of `swapped`
    partners: list[int] = field(default_factory=list)  # whose actions each of them was rolled out under

    def per_frame(self, which: str, metric: str) -> np.ndarray:
        return nanmean(getattr(self, which)[metric], axis=0)

    def summary(self) -> dict:
        s: dict = {"episodes": len(self.episodes), "context": self.config.context, "frames": self.config.frames}
        for which in ("model", "baseline", "swapped"):
            for metric, v in getattr(self, which).items():
                s[f"{which}/{metric}"] = float(nanmean(v))
        if self.swapped:
            s["swap_pairs"] = len(self.paired)
            own = float(nanmean(self.model["moving_mse"][self.paired]))  # the same episodes, true actions
            s["action_sensitivity"] = ratio(s["swapped/moving_mse"], own)
        s["moving_mse_ratio"] = ratio(s["model/moving_mse"], s["baseline/moving_mse"])
        s["mse_ratio"] = ratio(s["model/mse"], s["baseline/mse"])
        return s

    def to_json(self) -> dict:
        """Episodes, summary and per-frame means ("model/mse": [frame 1, ...]); NaN -> None."""
        per_frame = {
            f"{which}/{m}": self.per_frame(which, m).tolist()
            for which in ("model", "baseline", "swapped")
            for m in getattr(self, which)
        }
        return jsonable({"episodes": self.episodes, "summary": self.summary(), "per_frame": per_frame})

    def write_video(self, path, index: int = 0, fps: float = 10.0) -> None:
        """true | generated | |difference| side by side."""
        true, gen = self.true[index], self.generated[index]
        diff = np.abs(gen.astype(np.int16) - true).astype(np.uint8)
        write_video(path, np.concatenate([true, gen, diff], axis=2), fps=fps)

    def write_videos(self, directory: str | Path, n: int, fps: float) -> list[Path]:
        """The first ``n`` episodes' videos as ``directory/<episode id>.mp4``."""
        paths = [Path(directory) / f"{eid}.mp4" for eid in self.episodes[:n]]
        for i, path in enumerate(paths):
            self.write_video(path, i, fps)
        return paths


def _swap_partners(episodes: list[Episode]) -> list[int | None]:
    """For each episode, the next episode of the same task (cyclically); None if it is alone."""
    partners: list[int | None] = []
    for i, ep in enumerate(episodes):
        same = [j for j, e in enumerate(episodes) if e.task == ep.task and j != i]
        partners.append(next((j for j in same if j > i), same[0]) if same else None)
    return partners


def fidelity(wm: WorldModel, episodes: list[Episode], cfg: FidelityConfig, swap: bool = True) -> FidelityReport:
    sampler = _sampler(wm, cfg)  # before loading anything, so bad sampling settings fail at once
    perceptual = None
    if cfg.lpips:  # before generating, so missing weights fail at once
        from wpe.studies.lpips import LPIPS

        perceptual = LPIPS.load()
    views = [v for v in (episode_view(wm, ep, cfg) for ep in episodes) if v is not None]
    if not views:
        longest = max((len(ep) for ep in episodes), default=0)
        raise FidelityError(
            f"no episode has the {frames_needed(cfg, wm.frame_skip)} frames that {cfg.start}+"
            f"{cfg.context}+{cfg.frames} world-model frames at frame skip {wm.frame_skip} need "
            f"({len(episodes)} episodes, longest {longest} frames)"
        )
    c = cfg.context
    frames = np.stack([v.frames for v in views])
    masks = None if any(v.masks is None for v in views) else np.stack([v.masks for v in views])
    actions = np.stack([v.actions for v in views])
    true, last = frames[:, c:], frames[:, c - 1]
    tm = None if masks is None else masks[:, c:]
    gen = generate(wm, sampler, frames[:, :c], actions, cfg)
    report = FidelityReport(
        cfg,
        [v.episode.episode_id for v in views],
        model=frame_metrics(gen, true, last, tm, cfg.moving_threshold, perceptual),
        baseline=frame_metrics(
            np.repeat(last[:, None], cfg.frames, axis=1), true, last, tm, cfg.moving_threshold, perceptual
        ),
        generated=gen,
        true=true,
    )
    partners = _swap_partners([v.episode for v in views]) if swap else []
    paired = [i for i, j in enumerate(partners) if j is not None]
    if paired:  # only episodes with a same-task partner: swapping with itself would change nothing
        swapped = actions.copy()
        swapped[paired, c:] = actions[[partners[i] for i in paired], c:]
        sub = None if tm is None else tm[paired]
        # All rows, as for the true actions, so each paired row gets the same sampling noise and
        # its two rollouts differ only by the actions (the unpaired rows repeat their own).
        report.swapped_generated = generate(wm, sampler, frames[:, :c], swapped, cfg)[paired]
        report.swapped = frame_metrics(
            report.swapped_generated, true[paired], last[paired], sub, cfg.moving_threshold, perceptual
        )
        report.paired, report.partners = paired, [partners[i] for i in paired]
    return report


# --- outputs shared by `wpe fidelity` and the benchmark ------------------------------------


@torch.no_grad()
def reconstruct(wm: WorldModel, frames: np.ndarray, batch: int = 16) -> np.ndarray:
    """uint8 frames (B, T, H, W, 3) through the run's codec, encode -> decode."""
    device = next(wm.model.parameters()).device
    return np.concatenate(
        [
            wm.codec.decode(wm.codec.encode(torch.from_numpy(frames[i : i + batch]).to(device))).cpu().numpy()
            for i in range(0, len(frames), batch)
        ]
    )


def codec_floor(wm: WorldModel, frames: np.ndarray, batch: int = 16) -> dict[str, float]:
    """MSE and PSNR of uint8 frames (B, T, H, W, 3) through encode -> decode: the best any rollout can do."""
    mse = float((((reconstruct(wm, frames, batch).astype(np.float32) - frames) / 255) ** 2).mean())
    return {"mse": mse, "psnr": float(10 * np.log10(1.0 / max(mse, 1e-10)))}


ERROR_PLOTS = ("mse", "moving_mse", "arm_mse", "ssim")
TABLE_METRICS = ("mse", "psnr", "ssim", "moving_mse", "arm_mse", "object_mse", "lpips")


def plot_error_vs_time(per_frame: dict[str, list], path: str | Path) -> None:
    """PNG of each metric against the generated frame: model, repeat-last baseline, swapped actions."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    metrics = [m for m in ERROR_PLOTS if f"model/{m}" in per_frame]
    fig = Figure(figsize=(4.5 * len(metrics), 3.6), dpi=100)
    for i, metric in enumerate(metrics):
        ax = fig.add_subplot(1, len(metrics), i + 1)
        for which, style, label in (
            ("model", "-", "model"),
            ("baseline", "--", "repeat last frame"),
            ("swapped", ":", "model, swapped actions"),
        ):
            ys = per_frame.get(f"{which}/{metric}")
            if ys is not None:
                ax.plot(np.arange(1, len(ys) + 1), [np.nan if y is None else y for y in ys], style, label=label)
        ax.set(title=metric, xlabel="generated frame")
        ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")


def format_table(summary: dict) -> str:
    """Markdown: each metric's mean for the model, the repeat-last baseline and swapped actions."""

    def cell(key: str) -> str:
        v = summary.get(key)
        return "-" if v is None else f"{v:.4g}"

    lines = ["| metric | model | repeat last | swapped actions |", "|---|---|---|---|"]
    lines += [
        f"| {m} | {cell(f'model/{m}')} | {cell(f'baseline/{m}')} | {cell(f'swapped/{m}')} |"
        for m in TABLE_METRICS
        if f"model/{m}" in summary
    ]
    ratios = ("mse_ratio", "moving_mse_ratio", "action_sensitivity")
    lines.append("  ".join(f"{r} {cell(r)}" for r in ratios if r in summary))
    return "\n".join(lines)
