"""State-based behaviour policies for collecting data: noisy experts and uniform random.

Each owns a numpy Generator, so a (policy, seed) pair replays the same actions on the
same observations; ``reset()`` rewinds it to the seed.
"""

from __future__ import annotations

import warnings

import numpy as np

from wpe.sim.base import Observation
from wpe.sim.gridworld import GridWorldConfig

# Ways to make the Meta-World expert fail, so a world model's training data shows what failing
# policies do (misses, stalls, drops, aimless motion). Each is drawn per episode from the policy's
# seed. Meta-World states hold the first object's position at [4:7] and the goal at [-3:].
PERTURBATIONS = {
    "none": "the expert as it is",
    "offset": "the expert aims at the object and the goal shifted 4-10 cm in a random horizontal direction",
    "stall": "the arm stops (zero motion) from a random step for 20 steps to the rest of the episode",
    "drop": "the gripper opens from a random step of the first half on and stays open, dropping what it holds",
    "explore": "segments of 10-40 uniform random actions replace about half of the expert's",
}


class ExpertPolicy:
    """Meta-World's scripted expert for ``task``, optionally perturbed (``PERTURBATIONS``), plus
    Gaussian action noise, clipped to [-1, 1]. ``horizon`` is the episode length the perturbation's
    timing is drawn over; ``offset`` (m) and ``perturbed`` (per step) are what ``reset`` drew."""

    def __init__(self, task: str, noise: float = 0.0, seed: int = 0, perturb: str = "none", horizon: int = 150):
        # Imported here so gridworld users never load mujoco; wpe.sim.metaworld goes first
        # because it sets MUJOCO_GL, which mujoco reads when it is first imported.
        from wpe.sim.metaworld import INSTRUCTIONS, MetaWorldError

        if task not in INSTRUCTIONS:
            valid = ", ".join(sorted(INSTRUCTIONS))
            raise MetaWorldError(f"unknown Meta-World task {task!r}; valid tasks: {valid}")
        if noise < 0:
            raise ValueError(f"noise must be non-negative, got {noise}")
        if perturb not in PERTURBATIONS:
            raise ValueError(f"unknown perturbation {perturb!r}; expected one of {', '.join(PERTURBATIONS)}")
        from metaworld.policies import ENV_POLICY_MAP

        # The experts warn on every step that their gains saturate; the env clips anyway.
        warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")

        self.task, self.noise, self.seed, self.perturb, self.horizon = task, noise, seed, perturb, horizon
        self._expert = ENV_POLICY_MAP[task]()
        self.reset()

    def reset(self) -> None:
        self._rng = np.random.default_rng(self.seed)
        # The perturbation has its own stream, so the Gaussian noise is the same with and without it.
        rng = np.random.default_rng([self.seed, 1])
        self._step = 0
        self.offset = np.zeros(3)
        self.perturbed = np.zeros(self.horizon + 1, dtype=bool)  # the steps it acts on
        if self.perturb == "offset":
            angle, radius = rng.uniform(0, 2 * np.pi), rng.uniform(0.04, 0.10)
            self.offset[:2] = radius * np.cos(angle), radius * np.sin(angle)
        elif self.perturb == "stall":
            start = int(rng.integers(0, self.horizon))
            end = self.horizon + 1 if rng.random() < 0.5 else start + 20
            self.perturbed[start:end] = True
        elif self.perturb == "drop":  # in the first half: later, most experts have already succeeded
            self.perturbed[int(rng.integers(0, self.horizon // 2)) :] = True
        elif self.perturb == "explore":
            t = int(rng.integers(0, 40))
            while t <= self.horizon:
                length = int(rng.integers(10, 41))
                self.perturbed[t : t + length] = True
                t += 2 * length
        self._random = rng.uniform(-1.0, 1.0, size=(self.horizon + 1, 4))

    def act(self, obs: Observation) -> np.ndarray:
        state = obs.state.astype(np.float64)  # a copy
        state[4:7] += self.offset
        state[-3:] += self.offset
        action = np.asarray(self._expert.get_action(state), dtype=np.float64)
        t, self._step = min(self._step, self.horizon), self._step + 1
        if self.perturbed[t]:
            if self.perturb == "stall":
                action[:3] = 0.0
            elif self.perturb == "drop":
                action[3] = -1.0
            else:
                action = self._random[t].copy()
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
