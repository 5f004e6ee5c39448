"""Actions as the world model sees them: normalised per dimension, k raw steps to a frame.

With frame skip k, world-model frame j is dataset frame s0 + j*k, and its action vector is the
k dataset actions executed since the previous world-model frame, normalised and concatenated
(so nothing is dropped): the action that *caused* the frame. Actions before an episode's start
are zeros (the mean action after normalisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ActionNormalizer:
    """(a - mean) / std per dimension; constant dimensions (std 0) are left centred."""

    mean: tuple[float, ...]
    std: tuple[float, ...]

    @classmethod
    def from_stats(cls, stats: dict[str, list[float]]) -> ActionNormalizer:
        std = [s if s > 1e-6 else 1.0 for s in stats["std"]]
        return cls(tuple(stats["mean"]), tuple(std))

    @classmethod
    def from_json(cls, data: dict) -> ActionNormalizer:
        return cls(tuple(data["mean"]), tuple(data["std"]))

    def __call__(self, actions: np.ndarray) -> np.ndarray:
        return ((actions - np.asarray(self.mean)) / np.asarray(self.std)).astype(np.float32)

    def to_json(self) -> dict:
        return {"mean": list(self.mean), "std": list(self.std)}


def frame_actions(actions: np.ndarray, frame_skip: int) -> np.ndarray:
    """(T, A) normalised per-step actions -> (T, k*A): row s holds actions s-k .. s-1."""
    t, a = actions.shape
    padded = np.concatenate([np.zeros((frame_skip, a), np.float32), actions.astype(np.float32)])
    return np.concatenate([padded[i : i + t] for i in range(frame_skip)], axis=1)
