"""The world-model training recipe (`TrainConfig`, recorded whole in a run's config.json), which
training episodes it uses, and the validation a caller may inject into training."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from wpe.errors import WpeError
from wpe.model.run import WorldModel


class TrainingError(WpeError):
    """Training cannot go on (bad data, non-finite loss, mismatched checkpoint)."""


@dataclass
class TrainConfig:
    preset: str = "cpu"
    steps: int = 2000
    batch_size: int = 8
    clip_length: int | None = None  # world-model frames per clip; default: the preset's window
    frame_skip: int = 1
    lr: float = 8e-5
    weight_decay: float = 0.002
    betas: tuple[float, float] = (0.9, 0.99)
    warmup_steps: int = 0
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    precision: str = "bf16"  # or "fp32"
    context_prob: float = 0.5
    context_max_t: int = 50  # near-clean context frames get timesteps in [0, context_max_t)
    # Each frame's action is withheld (zero embedding) with this probability, so the model also
    # learns action-free predictions and sampling can use action guidance (SamplerConfig).
    action_dropout: float = 0.0
    train_split: str = "train"
    train_fraction: float = 1.0  # train on this share of each task's training episodes (data-size studies)
    val_split: str = "test"
    val_every: int = 500
    val_episodes: int = 4
    val_context: int = 4
    val_frames: int = 8
    ckpt_every: int = 250
    log_every: int = 10
    seed: int = 0
    # auto|cpu|cuda|cuda:N (`wpe.torch_utils.resolve_device`). A run's config.json records the type
    # it resolved to, cpu or cuda, which a resume must match: the two draw different noise from one seed.
    device: str = "auto"
    model_overrides: dict = field(default_factory=dict)  # e.g. {"dim": 192, "depth": 3}
    # Fine-tune: start from this run's newest weights (raw and EMA), architecture and action
    # normalisation, on possibly other data; the optimiser and step count start afresh.
    init_from: str | None = None

    def __post_init__(self) -> None:
        if self.precision not in ("bf16", "fp32"):
            raise TrainingError(f"precision must be 'bf16' or 'fp32', got {self.precision!r}")
        if self.frame_skip < 1:
            raise TrainingError(f"frame_skip must be >= 1, got {self.frame_skip}")
        if not 0 <= self.action_dropout < 1:
            raise TrainingError(f"action_dropout must be in [0, 1), got {self.action_dropout}")
        if not 0 < self.train_fraction <= 1:
            raise TrainingError(f"train_fraction must be in (0, 1], got {self.train_fraction}")
        if self.clip_length is not None and self.clip_length < 2:
            raise TrainingError(f"clip_length must be >= 2 (context and a frame to predict), got {self.clip_length}")
        fixed = {"in_channels", "latent_size", "action_dim", "max_frames"} & set(self.model_overrides)
        if fixed:
            raise TrainingError(f"model overrides {sorted(fixed)} are set by the codec, data and clip length")
        self.betas = tuple(self.betas)


def subset_episodes(dataset, ids: list[str], fraction: float, seed: int) -> list[str]:
    """``fraction`` of each task's episodes among ``ids`` (at least one per task), drawn with
    ``seed``; for one seed the subsets are nested, so a smaller fraction's episodes are all in a
    larger one's. Keeps the order of ``ids``."""
    if fraction >= 1:
        return ids
    wanted = set(ids)
    by_task: dict[str, list[str]] = {}
    for r in dataset.records():
        if r.episode_id in wanted:
            by_task.setdefault(r.task, []).append(r.episode_id)
    rng = np.random.default_rng(seed)
    keep: set[str] = set()
    for task in sorted(by_task):
        members = by_task[task]
        order = rng.permutation(len(members))
        keep.update(members[i] for i in order[: max(1, round(fraction * len(members)))])
    return [i for i in ids if i in keep]


class Validation(Protocol):
    """Scores a run during training: called on rank 0 with the EMA weights as a `WorldModel` (its
    config holds the recipe in force), the step and the run directory, every ``val_every`` steps
    and at the last. Returns the scalars to log beside the training ones (TensorBoard, the bar),
    none if it had nothing to score. Injected, so training depends on no evaluation code."""

    def __call__(self, wm: WorldModel, step: int, run: Path) -> dict[str, float]: ...
