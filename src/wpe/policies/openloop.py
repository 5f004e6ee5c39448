"""Open-loop policies that ignore the observation: replay, single-axis sweeps, uniform random.

Each answers one action per call, so a run is a function of the step count alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from wpe.policies.base import BAD_SPEC, EXHAUSTED, Policy, PolicyError, configure
from wpe.secrets import scrub_spec

_ENDS = ("error", "hold", "zero")
_WAVES = ("square", "sine", "const")


@dataclass
class ReplayConfig:
    """``key`` picks one recording when ctx["actions"] is a mapping; ``end`` says what to do
    past the last recorded action: raise PolicyError, hold the last action, or send zeros."""

    key: str | None = None
    end: str = "error"

    def __post_init__(self) -> None:
        if self.end not in _ENDS:
            raise ValueError(f"replay end must be one of {_ENDS}, got {self.end!r}")


class ReplayPolicy(Policy):
    def __init__(self, actions: np.ndarray, config: ReplayConfig, name: str = "replay"):
        actions = np.asarray(actions, dtype=np.float32)
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise PolicyError(name, BAD_SPEC, f"expected recorded actions of shape (T, A), got {actions.shape}")
        self.actions, self.config, self.name = actions, config, name
        self._t = 0

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self._t = 0

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        t, self._t = self._t, self._t + 1
        if t < len(self.actions):
            return self.actions[t : t + 1].copy()
        if self.config.end == "error":
            raise PolicyError(self.name, EXHAUSTED, f"asked for step {t} of a recording of {len(self.actions)} actions")
        last = self.actions[-1:]
        return last.copy() if self.config.end == "hold" else np.zeros_like(last)


@dataclass
class SweepConfig:
    """Move only dimension ``dim``: a square wave (+amp for half a period, then -amp, so the
    arm goes out and comes back and a gripper dimension opens and closes), a sine, or a
    constant push. Other dimensions stay at ``rest``. Section 5.2 of the paper."""

    dim: int
    amp: float
    action_dim: int
    period: int = 20
    wave: str = "square"
    rest: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.dim < self.action_dim:
            raise ValueError(f"sweep dim must be in [0, {self.action_dim}), got {self.dim}")
        if self.period < 2:
            raise ValueError(f"sweep period must be >= 2 steps, got {self.period}")
        if self.wave not in _WAVES:
            raise ValueError(f"sweep wave must be one of {_WAVES}, got {self.wave!r}")


class SweepPolicy(Policy):
    def __init__(self, config: SweepConfig, name: str = "sweep"):
        self.config, self.name = config, name
        self._t = 0

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self._t = 0

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        c, t = self.config, self._t
        self._t += 1
        if c.wave == "square":
            value = c.amp if (t % c.period) < c.period / 2 else -c.amp
        elif c.wave == "sine":
            value = c.amp * np.sin(2 * np.pi * t / c.period)
        else:
            value = c.amp
        a = np.full((1, c.action_dim), c.rest, dtype=np.float32)
        a[0, c.dim] = value
        return a


@dataclass
class RandomConfig:
    action_dim: int
    low: float = -1.0
    high: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.action_dim < 1 or not self.low <= self.high:
            raise ValueError(f"random needs action_dim >= 1 and low <= high, got {self}")


class UniformRandomPolicy(Policy):
    def __init__(self, config: RandomConfig, name: str = "random"):
        self.config, self.name = config, name
        self._rng = np.random.default_rng(config.seed)

    def reset(self, instruction: str, seed: int | None = None) -> None:
        entropy = self.config.seed if seed is None else [self.config.seed, seed]
        self._rng = np.random.default_rng(entropy)

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        c = self.config
        return self._rng.uniform(c.low, c.high, size=(1, c.action_dim)).astype(np.float32)


def build(scheme: str, spec: str, opts: dict[str, Any], ctx: dict[str, Any]) -> Policy:
    name = scrub_spec(spec)
    if scheme == "replay":
        config = configure(ReplayConfig, opts, spec)
        actions = ctx.get("actions")
        if isinstance(actions, Mapping):
            # Spec values arrive parsed ("3" -> 3) while recordings are often keyed by strings.
            found = [k for k in (config.key, str(config.key)) if k in actions]
            if not found:
                raise PolicyError(spec, BAD_SPEC, f"no recording {config.key!r}; have {sorted(map(str, actions))}")
            actions = actions[found[0]]
        if actions is None:
            raise PolicyError(spec, BAD_SPEC, "replay needs the recorded actions: make_policy(spec, actions=...)")
        return ReplayPolicy(actions, config, name)
    if "action_dim" in ctx:
        opts.setdefault("action_dim", ctx["action_dim"])
    if "action_dim" not in opts:
        raise PolicyError(spec, BAD_SPEC, f"{scheme} needs action_dim (spec option or make_policy(..., action_dim=A))")
    if scheme == "sweep":
        return SweepPolicy(configure(SweepConfig, opts, spec), name)
    opts.setdefault("seed", ctx.get("seed", 0))
    return UniformRandomPolicy(configure(RandomConfig, opts, spec), name)
