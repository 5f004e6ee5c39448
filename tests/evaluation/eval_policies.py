"""Python-import-path policies for the evaluation tests: well-behaved ones and ones that fail
in each way a real policy can."""

from __future__ import annotations

import os
import sqlite3
import time
from pathlib import Path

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


class Press:
    """Pushes straight down with the gripper closed. In handle-press-v3 that presses the handle
    within 24 steps on some scenes only, by where the handle stands: of seeds 990-994, on 990, 992
    and 994, not on 991 and 993. With ``even_only`` it pushes only in episodes reset with an even
    seed (and holds still otherwise), so its outcome depends on the policy's seed as well."""

    def __init__(self, even_only: bool = False):
        self.even_only, self.active = even_only, True

    def reset(self, instruction: str, seed: int | None = None) -> None:
        if self.even_only and seed is None:
            raise ValueError("even_only needs the episode's seed")
        self.active = not self.even_only or seed % 2 == 0

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        return np.array([[0.0, 0.0, -1.0 if self.active else 0.0, -1.0]], np.float32)


def press(even_only: bool = False) -> Press:
    return Press(even_only)


def slow(seconds: float = 0.2):
    """`brightness`, after waiting ``seconds`` per call: batches long enough that the worker
    processes of one evaluation are all running before the first of them could take every batch."""
    inner = brightness()

    def act(frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        time.sleep(seconds)
        return inner(frames, instruction, state)

    return act


def first_process_only(marker: str, seconds: float = 1.0):
    """`slow` in the first process that builds it (the one that creates ``marker``, a file path);
    in any other process building it fails."""
    path = Path(marker)
    try:
        with path.open("x") as f:
            f.write(str(os.getpid()))
    except FileExistsError:
        if path.read_text() != str(os.getpid()):
            raise RuntimeError(f"{marker}: another process holds this policy") from None
    return slow(float(seconds))


STORE_LOCKS: dict[str, sqlite3.Connection] = {}  # the locks `locks_store` took, by store, for the test to release


def locks_store(store: str):
    """Zero actions; the first call in this process takes the write lock of the SQLite file ``store``
    and holds it (in STORE_LOCKS), so the evaluation's next commit there fails as on a full disk."""

    def act(frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        if store not in STORE_LOCKS:
            STORE_LOCKS[store] = sqlite3.connect(store)
            STORE_LOCKS[store].execute("BEGIN IMMEDIATE")
        return np.zeros((1, 4), np.float32)

    return act
