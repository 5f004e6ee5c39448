"""Wrappers around another policy: Gaussian action noise, an action-chunk broker, and the
adapter of 7-dim Bridge (WidowX) actions to the WorldGym world model's 10-dim ones."""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from wpe.policies.base import BAD_SPEC, WRONG_SHAPE, Policy, PolicyError, configure, validate_actions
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


BRIDGE_DIM = 7  # x, y, z, roll, pitch, yaw deltas and the gripper


@dataclass
class BridgeConfig:
    """Map 7-dim Bridge (WidowX) actions onto the world model of WorldGym (world-gymnast/
    world-model-eval), as its ``rescale_bridge_action`` (``src/world_model_eval/utils.py``) does:
    x, y, z linearly from [xyz_low, xyz_high] onto [-xyz_out, xyz_out] and clamped there; roll,
    pitch, yaw from [rot_low, rot_high] onto [-rot_out, rot_out], clamped; the gripper to -1 where
    it is above ``gripper_threshold``, else +1; then zeros up to ``pad`` values.

    The defaults are theirs, for actions in Bridge units (metres and radians per step, the gripper
    in [0, 1] with 1 open: OpenVLA's ``unnorm_key=bridge_orig``); their Octo, SpatialVLA and RT-1
    runners first normalise xyz and rotations to [-1, 1] and pass ``xyz_low=-1,xyz_high=1,
    rot_low=-1,rot_high=1``. The world model was trained on 10 values (xyz, rotations, gripper
    with -1 open and +1 closed, then 3 base-motion values that are 0 for Bridge) and reads a
    10th value of 1 as its null (unconditioned) action, so real actions keep the padding 0.
    """

    xyz_low: float = -0.05
    xyz_high: float = 0.05
    xyz_out: float = 1.75
    rot_low: float = -0.25
    rot_high: float = 0.25
    rot_out: float = 1.4
    gripper_threshold: float = 0.8
    pad: int = 10

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            number = int if f.name == "pad" else (int, float)
            if isinstance(value, bool) or not isinstance(value, number) or not math.isfinite(value):
                kind = "an integer" if f.name == "pad" else "a finite number"
                raise ValueError(f"bridge {f.name} must be {kind}, got {value!r}")
        for part in ("xyz", "rot"):
            low, high, out = (getattr(self, f"{part}_{end}") for end in ("low", "high", "out"))
            if not low < high:
                raise ValueError(f"bridge {part} input range is empty: {part}_low {low} >= {part}_high {high}")
            if not out > 0:
                raise ValueError(f"bridge {part}_out must be > 0, got {out}")
        if self.pad < BRIDGE_DIM:
            raise ValueError(f"bridge pad must be >= {BRIDGE_DIM} (the Bridge action dim), got {self.pad}")


def bridge_to_world_model(actions: np.ndarray, config: BridgeConfig) -> np.ndarray:
    """Finite Bridge actions (k, 7) -> world-model actions (k, pad), float32 (``BridgeConfig``).

    The gripper is compared with the threshold in float32, as torch compares a float32 tensor
    with a Python float, so float32(0.8) is not above 0.8; the rest is computed in float64.
    """
    grip = np.asarray(actions, np.float32)[:, 6]
    a = np.asarray(actions, np.float64)
    c = config

    def rescale(x: np.ndarray, low: float, high: float, out: float) -> np.ndarray:
        return np.clip((x - low) / (high - low) * (2 * out) - out, -out, out)

    wm = np.zeros((len(a), c.pad))
    wm[:, 0:3] = rescale(a[:, 0:3], c.xyz_low, c.xyz_high, c.xyz_out)
    wm[:, 3:6] = rescale(a[:, 3:6], c.rot_low, c.rot_high, c.rot_out)
    wm[:, 6] = np.where(grip > np.float32(c.gripper_threshold), -1.0, 1.0)
    return wm.astype(np.float32)


class BridgeAdapter(Policy):
    def __init__(self, inner: Policy, config: BridgeConfig, name: str = "bridge"):
        self.inner, self.config, self.name = inner, config, name

    def reset(self, instruction: str, seed: int | None = None) -> None:
        self.inner.reset(instruction, seed)

    def act(self, frames: np.ndarray, instruction: str, state: np.ndarray | None = None) -> np.ndarray:
        raw = self.inner.act(frames, instruction, state)
        a = validate_actions(raw, None, self.inner.name)
        if a.shape[1] != BRIDGE_DIM:
            raise PolicyError(
                self.name,
                WRONG_SHAPE,
                f"bridge(...) takes {BRIDGE_DIM}-dim Bridge actions (x, y, z, roll, pitch, yaw, gripper) of "
                f"shape ({BRIDGE_DIM},) or (k, {BRIDGE_DIM}); {self.inner.name} gave shape {np.shape(raw)}",
            )
        return bridge_to_world_model(a, self.config)

    def close(self) -> None:
        self.inner.close()


# The config field each wrapper's one positional value sets (None: the wrapper takes none).
_POSITIONAL = {"noise": "sigma", "chunk": "k", "bridge": None}


def inner_context(kind: str, ctx: dict[str, Any]) -> dict[str, Any]:
    """The ``make_policy`` context of the policy ``kind`` wraps: the Bridge adapter's inner
    policy answers Bridge actions, whatever the action dim of the world model."""
    return {**ctx, "action_dim": BRIDGE_DIM} if kind == "bridge" else ctx


def build(kind: str, spec: str, args: list[Any], kwargs: dict[str, Any], inner: Policy, ctx: dict[str, Any]) -> Policy:
    field = _POSITIONAL[kind]
    if field is None and args:
        raise PolicyError(spec, BAD_SPEC, f"{kind}(...) takes no positional values, only key=value options, got {args}")
    if field is not None and len(args) != 1:
        raise PolicyError(spec, BAD_SPEC, f"{kind}(...) takes exactly one positional value ({field}), got {args}")
    name = scrub_spec(spec)
    if kind == "noise":
        kwargs.setdefault("seed", ctx.get("seed", 0))
        return NoisyPolicy(inner, configure(NoiseConfig, {"sigma": args[0], **kwargs}, spec), name)
    if kind == "chunk":
        return ChunkBroker(inner, configure(ChunkConfig, {"k": args[0], **kwargs}, spec), name)
    config = configure(BridgeConfig, kwargs, spec)
    if (want := ctx.get("action_dim")) is not None and want != config.pad:
        raise PolicyError(
            spec, BAD_SPEC, f"bridge(...) gives {config.pad}-dim actions (pad={config.pad}), but action_dim is {want}"
        )
    return BridgeAdapter(inner, config, name)
