"""State-based behaviour policies for collecting data: noisy experts and uniform random.

Each owns a numpy Generator, so a (policy, seed) pair replays the same actions on the
same observations; ``reset()`` rewinds it to the seed.
"""

from __future__ import annotations

import warnings

import numpy as np

from wpe.sim.base import Observation
from wpe.sim.gridworld import GridWorldConfig


class ExpertPolicy:
    """Meta-World's scripted expert for ``task`` plus Gaussian action noise, clipped to [-1, 1]."""

    def __init__(self, task: str, noise: float = 0.0, seed: int = 0):
        # Imported here so gridworld users never load mujoco; wpe.sim.metaworld goes first
        # because it sets MUJOCO_GL, which mujoco reads when it is first imported.
        from wpe.sim.metaworld import INSTRUCTIONS, MetaWorldError

        if task not in INSTRUCTIONS:
            valid = ", ".join(sorted(INSTRUCTIONS))
            raise MetaWorldError(f"unknown Meta-World task {task!r}; valid tasks: {valid}")
        if noise < 0:
            raise ValueError(f"noise must be non-negative, got {noise}")
        from metaworld.policies import ENV_POLICY_MAP

        # The experts warn on every step that their gains saturate; the env clips anyway.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

        self.task, self.noise, self.seed = task, noise, seed
        self._expert = ENV_POLICY_MAP[task]()
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, obs: Observation) -> np.ndarray:
        action = np.asarray(self._expert.get_action(obs.state.astype(np.float64)), dtype=np.float64)
        return _noisy(action, self.noise, self._rng)


class RandomPolicy:
    """Actions uniform in [-1, 1]^action_dim, ignoring the observation."""

    def __init__(self, action_dim: int, seed: int = 0):
        self.action_dim, self.seed = action_dim, seed
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, obs: Observation) -> np.ndarray:
        return self._rng.uniform(-1.0, 1.0, size=self.action_dim).astype(np.float32)


class GridExpertPolicy:
    """Drives square 0 straight to the target (read from the state); other squares stay put.

    Noise is Gaussian with std ``noise`` on every action dimension, then clipped to [-1, 1].
    """

    def __init__(self, config: GridWorldConfig, noise: float = 0.0, seed: int = 0):
        if noise < 0:
            raise ValueError(f"noise must be non-negative, got {noise}")
        self.config, self.noise, self.seed = config, noise, seed
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)

    def act(self, obs: Observation) -> np.ndarray:
        # State layout (GridWorld): square positions (2n), then the target (2).
        action = np.zeros(2 * self.config.n_squares)
        action[:2] = (obs.state[-2:] - obs.state[:2]) / self.config.max_speed
        return _noisy(action, self.noise, self._rng)


def _noisy(action: np.ndarray, noise: float, rng: np.random.Generator) -> np.ndarray:
    # Always draw, even at noise 0, so a seed's random stream does not depend on the noise level.
    noisy = action + noise * rng.standard_normal(action.shape)
    return np.clip(noisy, -1.0, 1.0).astype(np.float32)
