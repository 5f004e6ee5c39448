"""What every simulator shares: the observation it returns and the guards on its step inputs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Observation:
    """What a simulator shows after a reset or step."""

    frame: np.ndarray  # uint8 (H, W, 3)
    mask: np.ndarray | None  # uint8 (H, W) of wpe.data.episode.MASK_* labels
    state: np.ndarray  # float32 (S,) simulator state, what scripted experts read


def checked_action(t: int | None, max_steps: int, action: np.ndarray, action_dim: int) -> np.ndarray:
    """The step guards every simulator shares: reset first, no step past the end, a finite action."""
    if t is None:
        raise RuntimeError("call reset() before step()")
    if t >= max_steps:
        raise RuntimeError(f"episode is over after max_steps={max_steps}; call reset()")
    a = np.asarray(action, dtype=np.float64)
    if a.shape != (action_dim,) or not np.isfinite(a).all():
        raise ValueError(f"expected a finite action of shape ({action_dim},), got {a}")
    return a
