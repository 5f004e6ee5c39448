"""Start images for world-model episodes, in the WorldGym harness's task layout.

Under a root, every folder that holds trials is a task, named by its path under the root
('/'-separated; the root itself is "."). A trial is an image ``NAME.png`` with ``NAME.json`` beside
it whose ``"instruction"`` is the task's language instruction and whose optional
``"partial_credit_criteria"`` says what counts as partly done, which a WorldGym judge
(``vlm[worldgym]``) scores 0.5 (absent, null or empty: no partial credit, as the harness reads it;
other keys are allowed and unused). Episode i of a task starts from its trial i mod n, in name
order, so more episodes than trials roll the same starts out again under other world-model noise.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wpe.data.resize import resize_image
from wpe.errors import WpeError


class StartsError(WpeError, ValueError):
    """A start-image directory that cannot be read as tasks of trials."""


@dataclass(frozen=True)
class Trial:
    image: Path
    instruction: str
    partial_criterion: str | None = None


class StartImages:
    """The tasks and trials under ``root`` (read once: file names and instructions; images on use)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise StartsError(f"{self.root}: no such directory of start images")
        self.tasks: dict[str, list[Trial]] = {}
        for png in sorted(self.root.rglob("*.png")):
            task = png.parent.relative_to(self.root).as_posix()
            self.tasks.setdefault(task, []).append(Trial(png, *_meta(png.with_suffix(".json"))))
        if not self.tasks:
            raise StartsError(f"{self.root}: no start images (NAME.png with NAME.json beside it) in any folder")

    def trial(self, task: str, episode: int) -> Trial:
        trials = self.tasks.get(task)
        if trials is None:
            raise StartsError(f"{self.root}: no task {task!r}; its tasks are {sorted(self.tasks)}")
        return trials[episode % len(trials)]

    def criteria(self) -> dict[str, str]:
        """Each trial's partial-credit criterion, by its image's path under the root, where it has one."""
        return {
            t.image.relative_to(self.root).as_posix(): t.partial_criterion
            for trials in self.tasks.values()
            for t in trials
            if t.partial_criterion is not None
        }

    def frame(self, task: str, episode: int, height: int, width: int) -> np.ndarray:
        """Episode ``episode``'s start frame of ``task``, uint8 (height, width, 3)."""
        from PIL import Image, UnidentifiedImageError

        path = self.trial(task, episode).image
        try:
            with Image.open(path) as image:
                rgb = np.array(image.convert("RGB"))
        except (OSError, UnidentifiedImageError) as e:
            raise StartsError(f"{path}: not a readable image ({e})") from None
        return resize_image(rgb, (height, width))


def _meta(path: Path) -> tuple[str, str | None]:
    """A trial's instruction and partial-credit criterion (None where it has none)."""
    if not path.is_file():
        raise StartsError(f"{path}: missing; every start image needs its JSON with an 'instruction' beside it")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StartsError(f"{path}: not JSON ({e})") from None
    text = meta.get("instruction") if isinstance(meta, dict) else None
    if not isinstance(text, str) or not text.strip():
        raise StartsError(f"{path}: expected an object with a non-empty string 'instruction', got {meta!r:.80}")
    criterion = meta.get("partial_credit_criteria") or None
    if criterion is not None and not (isinstance(criterion, str) and criterion.strip()):
        raise StartsError(
            f"{path}: 'partial_credit_criteria' must be a text saying what counts as partly done (or absent), "
            f"got {criterion!r:.80}"
        )
    return text, criterion
