"""`PlayConfig`: what `wpe play` serves, and the key rules the session and the page share."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from wpe.errors import WpeError
from wpe.rollout.config import SamplerConfig

# Key pairs (plus, minus) for action dimensions 0, 1, ...; Meta-World's are dx, dy, dz, gripper
# (+1 closes it). None of them is one of the page's control keys (p, n, t, [, ]).
ACTION_KEYS = (("d", "a"), ("w", "s"), ("e", "q"), ("f", "r"), ("l", "j"), ("i", "k"), ("o", "u"), ("h", "g"))
MAGNITUDE_STEP = 0.1
SIMULATORS = ("metaworld",)


class PlayError(WpeError, ValueError):
    """A play setting or request that cannot be carried out."""


@dataclass(frozen=True)
class PlayConfig:
    run: str
    data: str | None = None  # starts: this dataset's episodes (None and no env: the run's training data)
    env: str | None = None  # "metaworld": starts are simulator scenes, replayed side by side
    task: str | None = None  # the simulator's task
    policy: str | None = None  # a policy spec (`wpe.policies.factory`) to hand control to
    # Horizon None would mean "as many frames as actions given"; a key block needs a number.
    sampler: SamplerConfig = SamplerConfig(horizon=1)
    seed: int = 0  # first scene seed offered, and the world model's and the policy's noise seed
    magnitude: float = 0.5  # fraction of the action range a held key asks for
    history: int = 8  # most recent frames handed to the policy (as `wpe evaluate`'s default)
    max_steps: int = 4000  # raw steps per played episode
    moving_threshold: float = 0.1  # as the fidelity study's: max-channel change that counts as moving
    device: str = "auto"
    # torch threads while generating (0: torch's choice). One: on 2 cores shared with other jobs, two
    # spinning OpenMP threads ran the shipped model 20x slower (0.16 against 3.2 frames/s).
    threads: int = 1
    out: str = "play_out"  # saved episodes: OUT/episodes (native dataset), OUT/videos (WebM)

    def __post_init__(self) -> None:
        if self.data is not None and self.env is not None:
            raise PlayError(f"start from a dataset (data={self.data!r}) or a simulator (env={self.env!r}), not both")
        if self.env is not None and self.env not in SIMULATORS:
            raise PlayError(f"env must be one of {SIMULATORS}, got {self.env!r}")
        if (self.env is None) != (self.task is None):
            raise PlayError(
                f"a simulator needs a task and a task needs a simulator: got env={self.env!r}, task={self.task!r}"
            )
        if not 0 < self.magnitude <= 1:
            raise PlayError(f"magnitude must be in (0, 1], got {self.magnitude}")
        if self.sampler.horizon is None:
            raise PlayError("sampler.horizon must be a number of frames per block, got None")
        if self.seed < 0 or self.history < 1 or self.max_steps < 1 or self.threads < 0:
            raise PlayError(
                f"need seed >= 0, history >= 1, max_steps >= 1 and threads >= 0, got {self.seed}, {self.history}, "
                f"{self.max_steps}, {self.threads}"
            )


def step_magnitude(magnitude: float, steps: int) -> float:
    """``magnitude`` moved by ``steps`` key presses, kept in [MAGNITUDE_STEP, 1]."""
    return float(np.clip(round(magnitude + steps * MAGNITUDE_STEP, 2), MAGNITUDE_STEP, 1.0))
