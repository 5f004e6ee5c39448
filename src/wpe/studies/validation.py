"""Validation while a world model trains, as `wpe fidelity` scores it: short open-loop rollouts of
held-out episodes under their true actions, from the EMA weights.

`FidelityValidation` is the `wpe.training.config.Validation` that `wpe train`, the reproduce
recipe and the studies inject; training itself depends on no evaluation code.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from wpe.data.episode import Episode
from wpe.data.formats import open_datasets
from wpe.model.run import WorldModel
from wpe.rollout.config import OPEN_LOOP
from wpe.studies.fidelity import FidelityConfig, fidelity, frames_needed
from wpe.training.config import TrainConfig


class FidelityValidation:
    """Scores the first ``val_episodes`` episodes of ``val_split`` of ``data`` (the training data)
    that are long enough, with the run's recipe (`TrainConfig`: ``val_context`` frames of true
    context, within the window, then ``val_frames`` generated at its precision). Writes
    RUN/samples/step-N.mp4 of the first episode; returns val/mse, val/mse_repeat_last (the
    repeat-last-frame baseline), val/mse_ratio and val/moving_mse_ratio."""

    def __init__(self, data: str | Path | Sequence[str | Path]):
        self.paths = [Path(data)] if isinstance(data, (str, Path)) else [Path(d) for d in data]
        self._episodes: list[Episode] | None = None  # loaded at the first call, on the rank that validates
        self._fps: float | None = None

    def __call__(self, wm: WorldModel, step: int, run: Path) -> dict[str, float]:
        cfg = TrainConfig(**wm.config.train)  # the recipe in force: a resumed run's own
        context = min(cfg.val_context, wm.model.config.max_frames - 1)
        val_cfg = FidelityConfig(
            frames=cfg.val_frames, sampler=replace(OPEN_LOOP, context=context, precision=cfg.precision)
        )
        if self._episodes is None:
            dataset = open_datasets(self.paths)
            need = frames_needed(val_cfg, cfg.frame_skip)
            loaded = (dataset.load(i) for i in dataset.episode_ids(cfg.val_split)[: cfg.val_episodes])
            self._episodes, self._fps = [e for e in loaded if len(e) >= need], dataset.info.fps
        if not self._episodes:
            return {}
        report = fidelity(wm, self._episodes, val_cfg, swap=False)
        report.write_video(run / "samples" / f"step-{step:08d}.mp4", fps=self._fps / cfg.frame_skip)
        s = report.summary()
        return {
            "val/mse": s["model/mse"],
            "val/mse_repeat_last": s["baseline/mse"],
            "val/mse_ratio": s["mse_ratio"],
            "val/moving_mse_ratio": s["moving_mse_ratio"],
        }
