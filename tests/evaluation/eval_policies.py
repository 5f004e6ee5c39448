"""Python-import-path policies for the evaluation tests: well-behaved ones and ones that fail
in each way a real policy can."""

from __future__ import annotations

import numpy as np


class Faulty:
    """Zero actions for ``after`` calls, then fails: infinite actions, a wrong shape, or an exception."""

    def __init__(self, mode: str, after: int):
        self.mode, self.after, self.calls = mode, after, 0

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.calls = 0

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        self.calls += 1
        if self.calls <= self.after:
            return np.zeros((1, 4), np.float32)
        if self.mode == "nonfinite":
            return np.full((1, 4), np.inf, np.float32)
        if self.mode == "shape":
            return np.zeros((1, 3), np.float32)
        raise RuntimeError("policy crashed")


def faulty(mode: str = "nonfinite", after: int = 2) -> Faulty:
    return Faulty(mode, after)


def brightness(gain: float = 1.0):
    """A closed-loop policy whose actions depend on the frames it sees (so world-model and
    simulator runs differ): push along x by the image's mean brightness."""

    def act(frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        level = float(frames[-1].mean()) / 255.0
        return np.array([[gain * (level - 0.5), 0.5, 0.0, -1.0]] * 4, np.float32)

    return act
