"""A tiny numpy gridworld (after WorldGym, "Evaluating Robot Policies in a World Model", App. C.1).

``n_squares`` coloured squares on a black background, each moved by its own 2-D velocity
action. A white target cell is drawn under the squares; the task is to bring square 0 onto it.

Coordinates are integer pixels ``(x, y)`` = (column, row) of a square's top-left corner.
Per step, square ``i`` moves by ``rint(action[2i:2i+2] * max_speed)`` pixels and is clipped to
the frame. Squares pass over each other; later squares are drawn on top.
Success: square 0 is within ``square // 4`` pixels of the target on both axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wpe.data.episode import MASK_BACKGROUND, MASK_OBJECT, MASK_ROBOT
from wpe.sim.base import Observation, checked_action

# Square colours, pairwise at least 127 apart in some channel so noisy frames still classify.
PALETTE = np.array(
    [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0], [255, 0, 255], [0, 255, 255], [255, 128, 0], [128, 0, 255]],
    dtype=np.uint8,
)
TARGET_COLOUR = np.array([255, 255, 255], dtype=np.uint8)
_COLOUR_TOL = 48  # max per-channel deviation for a pixel to count as a palette colour


@dataclass
class GridWorldConfig:
    n_squares: int = 1
    size: int = 64  # frame height and width, pixels
    square: int = 8  # square side, pixels; the target sits on a grid of cells this size
    max_speed: float = 4.0  # pixels per step at |action| = 1
    max_steps: int = 50
    # A fixed target cell (column, row) instead of one drawn per seed: with (last, last) the constant
    # action (1, 1) is optimal from every start (the frame's edge stops the square on the cell).
    target: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.n_squares <= len(PALETTE):
            raise ValueError(f"n_squares must be in [1, {len(PALETTE)}], got {self.n_squares}")
        if not 0 < self.square < self.size:
            raise ValueError(f"need 0 < square < size, got square={self.square}, size={self.size}")
        if self.max_speed <= 0:
            raise ValueError(f"max_speed must be positive, got {self.max_speed}")
        cells = self.size // self.square
        if self.target is not None and not all(0 <= int(c) < cells for c in self.target):
            raise ValueError(f"target must be a cell (column, row) in [0, {cells}), got {self.target}")


class GridWorld:
    """Deterministic per seed; state = square positions then the target, float32 (2n + 2,)."""

    instruction = "move the red square onto the white cell"
    fps = 10.0

    def __init__(self, config: GridWorldConfig | None = None):
        self.config = config or GridWorldConfig()
        self.action_dim = 2 * self.config.n_squares
        self.action_names = tuple(f"{axis}{i}" for i in range(self.config.n_squares) for axis in ("vx", "vy"))
        self._pos = np.zeros((self.config.n_squares, 2), dtype=np.int64)
        self._target = np.zeros(2, dtype=np.int64)
        self._t: int | None = None

    @property
    def positions(self) -> np.ndarray:
        """Square top-left corners, int (n, 2) as (x, y)."""
        return self._pos.copy()

    @property
    def target(self) -> np.ndarray:
        """Target cell top-left corner, int (2,) as (x, y)."""
        return self._target.copy()

    def reset(self, seed: int) -> Observation:
        c = self.config
        rng = np.random.default_rng(seed)
        cells = c.size // c.square
        self._target = rng.integers(0, cells, size=2) * c.square
        if c.target is not None:
            self._target = np.array(c.target, dtype=np.int64) * c.square
        # Resample until square 0 does not start on the target, so success takes some motion.
        while True:
            self._pos = rng.integers(0, c.size - c.square + 1, size=(c.n_squares, 2))
            if not self._success():
                break
        self._t = 0
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[Observation, bool]:
        a = checked_action(self._t, self.config.max_steps, action, self.action_dim)
        move = np.rint(np.clip(a, -1.0, 1.0).reshape(-1, 2) * self.config.max_speed).astype(np.int64)
        self._pos = np.clip(self._pos + move, 0, self.config.size - self.config.square)
        self._t += 1
        return self._observe(), self._success()

    def close(self) -> None:
        """Nothing to free; here so evaluation loops can treat every simulator alike."""

    def _success(self) -> bool:
        return bool(np.abs(self._pos[0] - self._target).max() <= self.config.square // 4)

    def _observe(self) -> Observation:
        c = self.config
        frame = np.zeros((c.size, c.size, 3), dtype=np.uint8)
        mask = np.full((c.size, c.size), MASK_BACKGROUND, dtype=np.uint8)
        tx, ty = self._target
        frame[ty : ty + c.square, tx : tx + c.square] = TARGET_COLOUR
        mask[ty : ty + c.square, tx : tx + c.square] = MASK_OBJECT
        # The squares are what the actions move directly, so they play the robot's part.
        for i, (x, y) in enumerate(self._pos):
            frame[y : y + c.square, x : x + c.square] = PALETTE[i]
            mask[y : y + c.square, x : x + c.square] = MASK_ROBOT
        state = np.concatenate([self._pos.reshape(-1), self._target]).astype(np.float32)
        return Observation(frame=frame, mask=mask, state=state)


def square_positions(frame: np.ndarray, config: GridWorldConfig) -> np.ndarray:
    """Top-left (x, y) of each square measured from a frame's pixels, float (n, 2).

    Each square is the centroid of the pixels near its palette colour, so the estimate is
    exact on rendered frames where the square is not covered by a later one, and degrades
    gracefully on generated (noisy) frames. A square with no pixels of its colour gives NaN.
    """
    f = np.asarray(frame).astype(np.int16)
    out = np.full((config.n_squares, 2), np.nan)
    offset = (config.square - 1) / 2
    for i in range(config.n_squares):
        near = np.abs(f - PALETTE[i].astype(np.int16)).max(axis=-1) <= _COLOUR_TOL
        ys, xs = np.nonzero(near)
        if xs.size:
            out[i] = xs.mean() - offset, ys.mean() - offset
    return out
