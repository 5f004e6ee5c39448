"""Start images for world-model episodes, in the WorldGym harness's task layout.

Under a root, every folder that holds trials is a task, named by its path under the root
('/'-separated; the root itself is "."). A trial is an image ``NAME.png`` with ``NAME.json`` beside
it whose ``"instruction"`` is the task's language instruction (other keys, such as the harness's
``"partial_credit_criteria"``, are allowed and unused). Episode i of a task starts from its trial
i mod n, in name order, so more episodes than trials roll the same starts out again under other
world-model noise.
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


class StartImages:
    """The tasks and trials under ``root`` (read once: file names and instructions; images on use)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise StartsError(f"{self.root}: no such directory of start images")
        self.tasks: dict[str, list[Trial]] = {}
        for png in sorted(self.root.rglob("*.png")):
            task = png.parent.relative_to(self.root).as_posix()
            self.tasks.setdefault(task, []).append(Trial(png, _instruction(png.with_suffix(".json"))))
        if not self.tasks:
            raise StartsError(f"{self.root}: no start images (NAME.png with NAME.json beside it) in any folder")

    def trial(self, task: str, episode: int) -> Trial:
        trials = self.tasks.get(task)
        if trials is None:
            raise StartsError(f"{self.root}: no task {task!r}; its tasks are {sorted(self.tasks)}")
        return trials[episode % len(trials)]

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


def _instruction(path: Path) -> str:
    if not path.is_file():
        raise StartsError(f"{path}: missing; every start image needs its JSON with an 'instruction' beside it")
    try:
        meta = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise StartsError(f"{path}: not JSON ({e})") from None
    text = meta.get("instruction") if isinstance(meta, dict) else None
    if not isinstance(text, str) or not text.strip():
        raise StartsError(f"{path}: expected an object with a non-empty string 'instruction', got {meta!r:.80}")
    return text
