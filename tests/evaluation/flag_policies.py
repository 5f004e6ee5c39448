"""A policy for the trust-flag tests whose executed actions are known: chunks of 8 raw actions that
count up, the gripper past any valid range (executed clipped to the world model's)."""

from __future__ import annotations

import numpy as np


class Ramp:
    def __init__(self) -> None:
        self.t = 0

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.t = 0

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        t = self.t + np.arange(8)
        self.t += 8
        return np.stack([t / 100, -t / 100, np.zeros(8), np.full(8, 2.0)], axis=1).astype(np.float32)


def ramp() -> Ramp:
    return Ramp()


def expected(n: int, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """The first ``n`` actions a ramp executes where actions are clipped to [low, high]."""
    t = np.arange(n)
    return np.clip(np.stack([t / 100, -t / 100, np.zeros(n), np.full(n, 2.0)], axis=1), low, high).astype(np.float32)
