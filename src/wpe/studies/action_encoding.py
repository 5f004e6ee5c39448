"""The action-representation study (the paper's Figure 3, Appendix C.1) on the gridworld.

How should actions enter the world model? For each number of squares n, one small pixel-space
world model (identity codec) is trained per action encoding, with the same data, recipe and seed:

- ``linear``: the normalised action vector through a linear embedding (the default model),
- ``bins``: each dim clipped to +-``action_range`` and quantised to ``action_bins`` bins, a
  learned vector per (dim, bin),
- ``digits``: each dim written as a signed decimal string ("+0.52"), a learned vector per
  (character, position, dim): a stand-in for the paper's LLM text embedding of the action.

Data, per n: the gridworld expert at each ``noise`` sigma plus the random policy (so actions
cover their range, and with n > 1 every square moves), ``episodes`` scenes each; every 5th
scene is a test scene. One world-model frame is one gridworld step (frame skip 1).

Scoring: each test episode is generated open-loop from its first ``context`` frames under its
true actions (`wpe.studies.fidelity.fidelity`), and in every generated frame each square's
position is measured from the pixels (`wpe.sim.gridworld.square_positions`) and compared with
the true position (the episode's simulator states): the Euclidean distance in pixels between
measured and true top-left corners. A square whose colour is not found in a generated frame is
a *miss* and counts as the frame diagonal (the largest possible error); the miss rate and the
error over the squares found are reported beside. Means are over squares, frames and episodes;
the standard error is over episodes (of each episode's mean). Two references are scored the same
way: the repeat-first-frame baseline (the last context frame held still: the squares not moving)
and the true frames themselves (the measurement floor: video compression and squares covering
one another).

Every step resumes: the collectors skip committed episodes, and a model that has its steps is
not trained again (a shorter one resumes from its checkpoint).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from wpe.collect import CollectConfig, collect
from wpe.data.episode import Episode
from wpe.errors import WpeError
from wpe.io import atomic_path
from wpe.model.codecs import IdentityCodec
from wpe.model.presets import ACTION_ENCODINGS, DiTConfig
from wpe.model.run import WorldModel, load_world_model
from wpe.rollout.config import SamplerConfig
from wpe.sim.gridworld import PALETTE, GridWorldConfig, square_positions
from wpe.studies.common import jsonable
from wpe.studies.fidelity import FidelityConfig, fidelity, frames_needed
from wpe.studies.heldout import heldout_episodes
from wpe.studies.validation import FidelityValidation
from wpe.training.config import TrainConfig
from wpe.training.world_model import ensure_trained

ERROR = "Euclidean distance (px) between each square's top-left corner measured in the frame and the true one"
MISS = "a square whose colour is not found in a frame counts as the frame diagonal"


class ActionEncodingStudyError(WpeError, ValueError):
    """Settings the action-encoding study cannot run with."""


# Scoring: open loop from one true frame, one generated frame per block.
SCORING = SamplerConfig(context=1, horizon=1)


@dataclass(frozen=True)
class ActionEncodingStudyConfig:
    squares: tuple[int, ...] = (1, 3)
    encodings: tuple[str, ...] = ACTION_ENCODINGS
    # Data, per n: the expert at each noise sigma and the random policy, `episodes` scenes each.
    episodes: int = 40
    max_steps: int = 30
    noise: tuple[float, ...] = (0.3, 1.0)
    resolution: int = 64
    workers: int = 2
    # Model and training, the same for every encoding: 64 px frames, patch 8 -> 64 tokens per frame.
    steps: int = 800
    batch_size: int = 16
    clip_length: int = 4
    dim: int = 128
    depth: int = 2
    num_heads: int = 4
    patch_size: int = 8
    lr: float = 5e-4
    warmup_steps: int = 100
    precision: str = "bf16"  # of training (the CLI's --precision sets the scoring sampler's too)
    action_bins: int = 21
    action_range: float = 3.0
    action_decimals: int = 2
    # Scoring.
    sampler: SamplerConfig = SCORING  # its context: the true frames before the generated ones
    frames: int = 20  # generated open-loop after the context
    test_episodes: int = 16  # at most, per dataset (expert, random) and n
    seed: int = 0

    @property
    def context(self) -> int:
        return self.sampler.context

    def __post_init__(self) -> None:
        if self.sampler.context is None or self.sampler.horizon is None:
            raise ActionEncodingStudyError("the scoring sampler needs an explicit context and horizon")
        bad = [e for e in self.encodings if e not in ACTION_ENCODINGS]
        if not self.encodings or bad:
            raise ActionEncodingStudyError(
                f"encodings must be a non-empty list of {list(ACTION_ENCODINGS)}, got {list(self.encodings)}"
            )
        if not self.squares or not all(1 <= n <= len(PALETTE) for n in self.squares):
            raise ActionEncodingStudyError(
                f"squares must be a non-empty list of ints in [1, {len(PALETTE)}], got {list(self.squares)}"
            )
        if min(self.context, self.frames, self.steps, self.episodes, self.test_episodes) < 1:
            raise ActionEncodingStudyError("context, frames, steps, episodes and test_episodes must be >= 1")
        if self.context + 1 > self.clip_length:
            raise ActionEncodingStudyError(
                f"context {self.context} + 1 generated frame exceeds the training clip of {self.clip_length} frames"
            )
        if self.context + self.frames > self.max_steps + 1:
            raise ActionEncodingStudyError(
                f"context {self.context} + frames {self.frames} exceeds the episodes' "
                f"{self.max_steps + 1} frames (max_steps + 1)"
            )
        # bins, range, decimals, heads, patch: fail before any work
        DiTConfig(in_channels=3, latent_size=self.resolution, **self.model_overrides("linear"))

    def model_overrides(self, encoding: str) -> dict:
        return {
            "dim": self.dim,
            "depth": self.depth,
            "num_heads": self.num_heads,
            "patch_size": self.patch_size,
            "action_encoding": encoding,
            "action_bins": self.action_bins,
            "action_range": self.action_range,
            "action_decimals": self.action_decimals,
        }

    def fidelity_config(self) -> FidelityConfig:
        return FidelityConfig(frames=self.frames, sampler=self.sampler, seed=self.seed)


# --- scoring ---------------------------------------------------------------------------------


def position_errors(
    frames: np.ndarray, true_positions: np.ndarray, grid: GridWorldConfig
) -> tuple[np.ndarray, np.ndarray]:
    """uint8 frames (..., H, W, 3) and true top-left corners (..., n, 2) -> per-square errors (..., n)
    in pixels and misses (..., n); a missed square's error is the frame diagonal."""
    lead = frames.shape[:-3]
    found = np.stack([square_positions(f, grid) for f in frames.reshape(-1, *frames.shape[-3:])])
    found = found.reshape(*lead, grid.n_squares, 2)
    missed = np.isnan(found[..., 0])
    error = np.linalg.norm(found - true_positions, axis=-1)
    return np.where(missed, miss_error(grid), error), missed


def miss_error(grid: GridWorldConfig) -> float:
    return grid.size * math.sqrt(2)


def score(frames: np.ndarray, true_positions: np.ndarray, grid: GridWorldConfig) -> dict:
    """Frames (B, T, H, W, 3) against true positions (B, T, n, 2): mean error with its standard
    error over episodes, the mean per frame, the miss rate and the error over found squares."""
    error, missed = position_errors(frames, true_positions, grid)
    per_episode = error.mean(axis=(1, 2))
    se = per_episode.std(ddof=1) / math.sqrt(len(per_episode)) if len(per_episode) > 1 else float("nan")
    found = error[~missed]
    return {
        "position_error": float(per_episode.mean()),
        "position_error_se": float(se),
        "per_frame": error.mean(axis=(0, 2)).tolist(),
        "miss_rate": float(missed.mean()),
        "found_error": float(found.mean()) if found.size else float("nan"),
    }


def true_positions(episodes: list[Episode], cfg: ActionEncodingStudyConfig, n: int) -> np.ndarray:
    """Square top-left corners (B, T, n, 2) at the generated frames, from the simulator states."""
    idx = cfg.context + np.arange(cfg.frames)
    return np.stack([ep.states[idx, : 2 * n].reshape(len(idx), n, 2) for ep in episodes]).astype(np.float64)


def evaluate(wm: WorldModel, episodes: list[Episode], cfg: ActionEncodingStudyConfig, n: int) -> dict:
    """The model's score on ``episodes``, the repeat-first-frame baseline's and the true frames'."""
    grid = GridWorldConfig(n_squares=n, size=cfg.resolution)
    report = fidelity(wm, episodes, cfg.fidelity_config(), swap=False)
    by_id = {ep.episode_id: ep for ep in episodes}
    truth = true_positions([by_id[e] for e in report.episodes], cfg, n)
    held = np.stack([by_id[e].frames[cfg.context - 1] for e in report.episodes])
    return {
        "model": {**score(report.generated, truth, grid), "mse": report.summary()["model/mse"]},
        "baseline": score(np.repeat(held[:, None], cfg.frames, axis=1), truth, grid),
        "true_frames": score(report.true, truth, grid),
        "episodes": report.episodes,
    }


# --- the study -------------------------------------------------------------------------------


def collect_data(cfg: ActionEncodingStudyConfig, n: int, root: Path, progress: bool = True) -> list[Path]:
    """The expert (at each noise sigma) and random-policy datasets for n squares; resumes."""
    paths = []
    for policy, noise in (("expert", cfg.noise), ("random", (0.0,))):
        path = root / f"n{n}-{policy}"
        collect(
            CollectConfig(
                env="gridworld",
                tasks=("grid",),
                noise=noise,
                episodes=cfg.episodes,
                max_steps=cfg.max_steps,
                policy=policy,
                resolution=cfg.resolution,
                n_squares=n,
                seed=cfg.seed,
                workers=cfg.workers,
            ),
            path,
            progress=progress,
        )
        paths.append(path)
    return paths


def train_config(cfg: ActionEncodingStudyConfig, encoding: str) -> TrainConfig:
    """The study's recipe, the same for every encoding but the encoding."""
    return TrainConfig(
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        clip_length=cfg.clip_length,
        frame_skip=1,
        lr=cfg.lr,
        warmup_steps=cfg.warmup_steps,
        precision=cfg.precision,
        model_overrides=cfg.model_overrides(encoding),
        val_every=cfg.steps,
        val_episodes=2,
        val_context=cfg.context,
        val_frames=min(8, cfg.frames),
        ckpt_every=max(50, cfg.steps // 4),
        log_every=max(1, min(50, cfg.steps)),
        seed=cfg.seed,
    )


def action_encoding_study(
    cfg: ActionEncodingStudyConfig, out: str | Path, device: str | torch.device = "cpu", progress: bool = True
) -> dict:
    """Collect, train every (n, encoding) model, score them; writes nothing but the data and runs
    under ``out`` (`wpe.studies.common.write_study` writes the report files)."""
    out = Path(out)
    codec = out / "codec"
    if not (codec / "codec.json").is_file():
        IdentityCodec().save(codec)
    squares = []
    for n in cfg.squares:
        data = collect_data(cfg, n, out / "data", progress)
        entry: dict = {"n_squares": n, "data": [str(p) for p in data], "encodings": {}}
        episodes = None
        for encoding in cfg.encodings:
            run = out / "runs" / f"n{n}-{encoding}"
            trained = ensure_trained(
                data,
                codec,
                run,
                replace(train_config(cfg, encoding), device=str(device)),
                out / "cache",
                progress,
                validate=FidelityValidation(data),
            )
            wm = load_world_model(run, device=device)
            if episodes is None:
                need = frames_needed(cfg.fidelity_config(), wm.frame_skip)
                episodes = [ep for d in data for ep in heldout_episodes(wm, d, "test", cfg.test_episodes, need)]
            start = time.perf_counter()
            scored = evaluate(wm, episodes, cfg, n)
            entry["encodings"][encoding] = {
                **scored["model"],
                "train_steps": trained["steps"],
                "train_seconds": trained["seconds"],
                "eval_seconds": time.perf_counter() - start,
                "params": sum(p.numel() for p in wm.model.parameters()),
                "run": str(run),
            }
            # The references do not depend on the model: the same episodes and frames for every encoding.
            entry.update(
                baseline=scored["baseline"], true_frames=scored["true_frames"], test_episodes=scored["episodes"]
            )
        squares.append(entry)
    return jsonable(
        {
            "study": "action-encoding",
            "config": asdict(cfg),
            "error": ERROR,
            "miss": MISS,
            "miss_error_px": miss_error(GridWorldConfig(size=cfg.resolution)),
            "squares": squares,
        }
    )


# --- outputs ---------------------------------------------------------------------------------


def _num(v: float | None, digits: int = 3) -> str:
    return "-" if v is None else f"{v:.{digits}g}"


def format_table(result: dict) -> str:
    """Markdown: per n, each encoding's position error (with SE), miss rate, error over found squares,
    whole-frame MSE, parameters and training; then the repeat-first-frame baseline and the true frames."""
    cfg = result["config"]
    lines = [
        f"Square-position error over {cfg['frames']} frames generated open-loop from {cfg['sampler']['context']} "
        f"context frame(s) under the true actions. Error: {result['error']}; {result['miss']} "
        f"({result['miss_error_px']:.1f} px). Mean over squares, frames and episodes, +- standard error over "
        "episodes.",
        "",
        "| n | encoding | position error (px) | miss rate | error of found squares (px) | mse | params | "
        "steps | train s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for entry in result["squares"]:
        n = entry["n_squares"]
        for encoding, x in entry["encodings"].items():
            lines.append(
                f"| {n} | {encoding} | {_num(x['position_error'])} +- {_num(x['position_error_se'], 2)} | "
                f"{x['miss_rate']:.1%} | {_num(x['found_error'])} | {_num(x['mse'])} | {x['params']:,} | "
                f"{x['train_steps']} | {x['train_seconds']:.0f} |"
            )
        for name, key in (("repeat first frame", "baseline"), ("true frames (floor)", "true_frames")):
            x = entry[key]
            lines.append(
                f"| {n} | {name} | {_num(x['position_error'])} +- {_num(x['position_error_se'], 2)} | "
                f"{x['miss_rate']:.1%} | {_num(x['found_error'])} | | | | |"
            )
    episodes = ", ".join(f"n={e['n_squares']}: {len(e['test_episodes'])}" for e in result["squares"])
    lines += ["", f"test episodes: {episodes}"]
    return "\n".join(lines) + "\n"


def plot(result: dict, path: str | Path) -> None:
    """PNG: position error against the generated frame, per encoding and the baseline; a panel per n."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    entries = result["squares"]
    fig = Figure(figsize=(4.8 * len(entries), 3.8), dpi=100)
    for i, entry in enumerate(entries):
        ax = fig.add_subplot(1, len(entries), i + 1)
        curves = [(enc, "-", x["per_frame"]) for enc, x in entry["encodings"].items()]
        curves.append(("repeat first frame", "--", entry["baseline"]["per_frame"]))
        for label, style, ys in curves:
            ax.plot(np.arange(1, len(ys) + 1), [np.nan if y is None else y for y in ys], style, label=label)
        ax.set(
            title=f"n = {entry['n_squares']} square{'s' if entry['n_squares'] > 1 else ''}",
            xlabel="generated frame",
            ylabel="square-position error (px)",
        )
        ax.legend(fontsize="small")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
