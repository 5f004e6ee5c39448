"""The held-out episodes a world-model run is scored on, checked against the run.

Episodes come from one split, up to ``per_task`` per task, spread over each task's list (the
Meta-World collector's ids run task__policy-noise__index, so the picks span the noise levels),
and only episodes long enough for the rollout are picked.

Segmentation masks come from the episodes (the Meta-World collector stores them) or, for real
data, from ``masks_dir``: one ``<episode id>.npz`` per episode (an id's ``/`` is a subdirectory, as
in native ids ``test/<name>``) holding ``masks``, integers (T, H, W) with the episode's frame
count and resolution, 0 background, 1 robot arm/gripper, 2 task objects. Mask files replace
any masks the episodes carry.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np

from wpe.data import open_dataset
from wpe.data.dataset import Dataset
from wpe.data.episode import MASK_OBJECT, Episode
from wpe.errors import DatasetError
from wpe.model.run import WorldModel
from wpe.studies.fidelity import FidelityError

MASKS_KEY = "masks"


def select_episodes(ds: Dataset, split: str, per_task: int, min_length: int = 1) -> list[str]:
    """Up to ``per_task`` ids per task of ``split`` with at least ``min_length`` frames, spread evenly."""
    if per_task < 1:
        raise FidelityError(f"episodes per task must be >= 1, got {per_task}")
    records = [r for r in ds.records() if r.split == split]
    if not records:
        raise DatasetError(ds.path, f"no episodes in split {split!r}; splits: {sorted(ds.splits())}", "split")
    by_task: dict[str, list[str]] = defaultdict(list)
    for r in records:
        if r.length >= min_length:
            by_task[r.task].append(r.episode_id)
    if not by_task:
        raise FidelityError(
            f"{ds.path}: no episode of split {split!r} has the {min_length} frames the rollout needs "
            f"(longest: {max(r.length for r in records)}); lower --context or --frames"
        )
    return [eid for task in sorted(by_task)
            for eid in by_task[task][:: max(1, len(by_task[task]) // per_task)][:per_task]]  # fmt: skip


def with_mask_file(ep: Episode, masks_dir: str | Path) -> Episode:
    """``ep`` with the masks of ``masks_dir/<episode id>.npz`` (format: module docstring)."""
    path = Path(masks_dir) / f"{ep.episode_id}.npz"
    if not path.is_file():
        raise DatasetError(
            path,
            f"no mask file for episode {ep.episode_id!r}: the masks directory needs one "
            f"<episode id>.npz per scored episode",
        )
    with np.load(path) as z:
        if MASKS_KEY not in z.files:
            raise DatasetError(path, f"no array {MASKS_KEY!r} (found {z.files})", MASKS_KEY)
        masks = z[MASKS_KEY]
    want = (len(ep), *ep.resolution)
    if masks.shape != want:
        raise DatasetError(
            path,
            f"masks of shape {masks.shape}, but episode {ep.episode_id!r} needs {want} (frames, height, width)",
            MASKS_KEY,
        )
    if masks.dtype.kind not in "iub" or masks.min() < 0 or masks.max() > MASK_OBJECT:
        raise DatasetError(
            path,
            f"mask values must be integers 0/1/2 (background/robot/object), got {masks.dtype} "
            f"in [{masks.min()}, {masks.max()}]",
            MASKS_KEY,
        )
    return replace(ep, masks=masks.astype(np.uint8))


def heldout_episodes(
    wm: WorldModel,
    data: str | Path,
    split: str = "test",
    per_task: int = 4,
    min_length: int = 1,
    masks_dir: str | Path | None = None,
) -> list[Episode]:
    """Load the picked episodes of ``data``, after checking its resolution and action dim against the run."""
    ds = open_dataset(data)
    wm.config.data.check(ds.info, data)
    episodes = [ds.load(eid) for eid in select_episodes(ds, split, per_task, min_length)]
    return episodes if masks_dir is None else [with_mask_file(ep, masks_dir) for ep in episodes]
