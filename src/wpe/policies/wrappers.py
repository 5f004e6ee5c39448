"""Wrappers around another policy: Gaussian action noise and an action-chunk broker."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from wpe.policies.base import BAD_SPEC, Policy, PolicyError, configure, validate_actions
from wpe.secrets import scrub_spec


@dataclass
class NoiseConfig:
    """Add N(0, sigma^2) to every action value, then clip to [low, high] (None: no bound).

    The paper's out-of-distribution policies are noisy experts; Meta-World actions live
    in [-1, 1], hence the default clip.
    """

    sigma: float
    seed: int = 0
    low: float | None = -1.0
    high: float | None = 1.0

    def __post_init__(self) -> None:
        if not self.sigma >= 0:
            raise ValueError(f"noise sigma must be >= 0, got {self.sigma}")
        if self.low is not None and self.high is not None and self.low > self.high:
            raise ValueError(f"noise clip range is empty: low {self.low} > high {self.high}")


class NoisyPolicy(Policy):
    def __init__(self, inner: Policy, config: NoiseConfig, name: str = "noise"):
        self.inner, self.config, self.name = inner, config, name
        self._rng = np.random.default_rng(config.seed)

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.inner.reset(instruction, seed)
        # A stream per (noise seed, episode seed): episodes replay the same noise in any order.
        entropy = self.config.seed if seed is None else [self.config.seed, seed]
        self._rng = np.random.default_rng(entropy)

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        a = validate_actions(self.inner.act(frames, instruction, state), None, self.inner.name)
        # Drawn even at sigma 0 so the random stream does not depend on the noise level.
        noisy = a + self.config.sigma * self._rng.standard_normal(a.shape)
        if self.config.low is not None or self.config.high is not None:
            noisy = np.clip(noisy, self.config.low, self.config.high)
        return noisy.astype(np.float32)

    def close(self) -> None:
        self.inner.close()


@dataclass
class ChunkConfig:
    """Ask the inner policy for a chunk every ``k`` steps and hand out ``serve`` actions per
    call (default ``k``: the whole window at once). An inner chunk shorter than ``k`` makes
    the broker re-plan as soon as it is used up; a longer one is cut to ``k``."""

    k: int
    serve: int | None = None

    def __post_init__(self) -> None:
        if self.k < 1:
            raise ValueError(f"chunk size k must be >= 1, got {self.k}")
        self.serve = self.k if self.serve is None else self.serve
        if not 1 <= self.serve <= self.k:
            raise ValueError(f"chunk serve must be in [1, k={self.k}], got {self.serve}")


class ChunkBroker(Policy):
    def __init__(self, inner: Policy, config: ChunkConfig, name: str = "chunk"):
        self.inner, self.config, self.name = inner, config, name
        self._plan: np.ndarray | None = None
        self._pos = 0

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.inner.reset(instruction, seed)
        self._plan, self._pos = None, 0

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        if self._plan is None or self._pos >= len(self._plan):
            plan = validate_actions(self.inner.act(frames, instruction, state), None, self.inner.name)
            self._plan, self._pos = plan[: self.config.k], 0
        out = self._plan[self._pos : self._pos + self.config.serve]
        self._pos += len(out)
        return out.copy()

    def close(self) -> None:
        self.inner.close()


def build(kind: str, spec: str, args: list[Any], kwargs: dict[str, Any], inner: Policy, ctx: dict[str, Any]) -> Policy:
    if len(args) != 1:
        raise PolicyError(spec, BAD_SPEC, f"{kind}(...) takes exactly one positional value, got {args}")
    name = scrub_spec(spec)
    if kind == "noise":
        kwargs.setdefault("seed", ctx.get("seed", 0))
        return NoisyPolicy(inner, configure(NoiseConfig, {"sigma": args[0], **kwargs}, spec), name)
    return ChunkBroker(inner, configure(ChunkConfig, {"k": args[0], **kwargs}, spec), name)
