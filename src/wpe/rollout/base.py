"""The interactive contract the world-model and the Meta-World vector environments share.

Both are gymnasium ``VectorEnv`` s of B rollouts with the same observation and action
interface, so an evaluation loop cannot tell which one it runs in:

Actions are RAW per-step actions, in the units of the dataset and simulator (Meta-World: dx, dy,
dz, gripper in [-1, 1]): a policy is the same in both environments.

Frame skip. A world-model frame covers k = ``frame_skip`` raw steps (the world model's; its
action vector is those k raw actions, normalised and concatenated, as in training). One env
step advances a rollout by h >= 1 world-model frames and takes a chunk of m = h*k raw
actions: an array (B, m, A), a sequence of B arrays (m_i, A) (chunk sizes may differ between
rollouts), or (B, A) when k = 1. The world model generates the h frames (one block when its
window allows, so h follows the policy's chunk size); Meta-World executes the m raw steps.
A chunk whose length is not a multiple of k is refused.

Observations are the frame after the chunk's last raw step: uint8 (B, H, W, 3). Frames in
between are not decoded for the observation but kept: ``video(i)`` gives rollout i's whole
video at world-model frame rate (first observation, then one frame per k raw steps), for
reward models and reports.

Episodes last ``max_steps`` raw steps, i.e. ``max_steps // k`` world-model frames after the
first observation; a chunk running past the end is cut there (its extra actions are ignored)
and the rollout is truncated. Done flags are sticky (autoreset is disabled): a done rollout stays
truncated until it is reset, costs no compute, and its actions are ignored (not even checked),
so ``while not (terminated | truncated).all(): step(...)`` runs every episode to its end.
Rewards are zeros: success is judged on the video by a reward model, or read from
``info["success"]`` in the simulator.

Reset: ``seed`` an int (rollout i gets seed + i, as gymnasium's vector envs do) or a list of B
ints; ``options["reset_mask"]`` (B,) bool resets only those rollouts (per-rollout options then
have B rows, or one row per reset rollout).

Info (arrays of length B): ``instruction`` (object), ``seed``, ``step`` (raw steps executed),
``frame`` (world-model frames after the first observation), ``clipped`` (action values
clipped to the valid range in this step), ``clipped_total`` (since reset), ``active`` (the
rollout advanced in this step or was reset by this call). Each environment may add its own keys
(Meta-World: ``success``, ``success_any``, ``state``, ``task``; world model: ``episode_id``).
``state(i)`` gives rollout i's current proprioceptive state where the environment has one (Meta-World:
its 39-dim observation vector), else None (the world model), so a loop passes it to policies alike.

Bad input raises `RolloutError` naming the environment and the rollout: wrong action shape,
NaN/inf actions, a chunk that is not a multiple of k, step before reset, reset without
initial frames. Out-of-range actions are clipped to ``action_low``/``action_high`` (world
model: the training data's range; Meta-World: [-1, 1]) and counted.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from wpe.data.episode import first_non_finite
from wpe.errors import WpeError


class RolloutError(WpeError, ValueError):
    """Bad input to a rollout environment; names the environment and, where known, the rollout."""

    def __init__(self, env: str, rollout: int | Sequence[int] | None, message: str):
        self.env, self.rollout, self.message = env, rollout, message
        if rollout is None:
            where = env
        elif isinstance(rollout, (int, np.integer)):
            where = f"{env} rollout {int(rollout)}"
        else:
            where = f"{env} rollouts {list(map(int, rollout))}"
        super().__init__(f"{where}: {message}")

    def __reduce__(self) -> tuple:
        return type(self), (self.env, self.rollout, self.message)


def per_rollout(value: Any, indices: Sequence[int], num_envs: int, env: str, what: str) -> list[Any]:
    """Rows of ``value`` for the rollouts in ``indices``: a scalar/str for all, else B rows or one row
    per index."""
    if value is None or isinstance(value, (str, int, float, np.integer, np.floating)):
        return [value] * len(indices)
    n = len(value)
    if n == num_envs:
        return [value[i] for i in indices]
    if n == len(indices):
        return list(value)
    raise RolloutError(
        env,
        None,
        f"{what}: expected {num_envs} rows (one per rollout) or {len(indices)} (one per rollout being reset), got {n}",
    )


class RolloutVectorEnv(VectorEnv):
    """Bookkeeping common to both environments: spaces, seeds, action checks, clipping,
    truncation and info. Subclasses implement `_start` and `_advance`."""

    metadata: dict[str, Any] = {"autoreset_mode": AutoresetMode.DISABLED, "render_modes": []}
    name = "RolloutVectorEnv"

    def _setup(
        self,
        num_envs: int,
        height: int,
        width: int,
        action_dim: int,
        frame_skip: int,
        max_steps: int,
        action_low: Sequence[float] | None,
        action_high: Sequence[float] | None,
        fps: float,
    ) -> None:
        if num_envs < 1:
            raise RolloutError(self.name, None, f"num_envs must be >= 1, got {num_envs}")
        if frame_skip < 1:
            raise RolloutError(self.name, None, f"frame_skip must be >= 1, got {frame_skip}")
        if max_steps < frame_skip:
            raise RolloutError(
                self.name,
                None,
                f"max_steps={max_steps} is shorter than one world-model frame (frame skip {frame_skip})",
            )
        self.num_envs, self.frame_skip, self.max_steps = int(num_envs), int(frame_skip), int(max_steps)
        self.height, self.width, self.action_dim = int(height), int(width), int(action_dim)
        self.max_frames = self.max_steps // self.frame_skip
        low = np.full(action_dim, -np.inf) if action_low is None else np.asarray(action_low, np.float64)
        high = np.full(action_dim, np.inf) if action_high is None else np.asarray(action_high, np.float64)
        if low.shape != (action_dim,) or high.shape != (action_dim,) or (low > high).any():
            raise RolloutError(
                self.name,
                None,
                f"action range must be two ({action_dim},) bounds with low <= high, got {low} and {high}",
            )
        self.action_low, self.action_high = low.astype(np.float32), high.astype(np.float32)
        self.metadata = {**type(self).metadata, "render_fps": fps / self.frame_skip}
        self.render_mode = None
        self.single_observation_space = spaces.Box(0, 255, (self.height, self.width, 3), np.uint8)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        k_low = np.tile(self.action_low, (self.frame_skip, 1))
        k_high = np.tile(self.action_high, (self.frame_skip, 1))
        self.single_action_space = spaces.Box(k_low, k_high, (self.frame_skip, action_dim), np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        b = self.num_envs
        self._started = np.zeros(b, bool)
        self._done = np.zeros(b, bool)
        self._steps = np.zeros(b, np.int64)
        self._frames = np.zeros(b, np.int64)
        self._clipped = np.zeros(b, np.int64)
        self._clipped_total = np.zeros(b, np.int64)
        self._instructions: list[str] = [""] * b
        self._seeds: list[int | None] = [None] * b
        self._obs = np.zeros((b, self.height, self.width, 3), np.uint8)

    # --- hooks -----------------------------------------------------------------------------

    def _start(
        self, indices: list[int], seeds: list[int], options: dict[str, Any]
    ) -> dict[int, tuple[np.ndarray, str]]:
        """Start the given rollouts; return index -> (first observation (H, W, 3), instruction)."""
        raise NotImplementedError

    def _advance(self, chunks: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        """Run clipped raw actions (h*k, A) per rollout; return index -> the frame after the last."""
        raise NotImplementedError

    def _extra_info(self) -> dict[str, np.ndarray]:
        return {}

    def state(self, index: int) -> np.ndarray | None:
        """float32 (S,): rollout ``index``'s current proprioceptive state, for policies that read one
        (``Policy.act(..., state)``), or None where the environment has none (the world model)."""
        return None

    def video(self, index: int) -> np.ndarray:
        """uint8 (T, H, W, 3): rollout ``index`` at world-model frame rate, first observation first."""
        raise NotImplementedError

    def videos(self) -> list[np.ndarray]:
        return [
            self.video(i) if self._started[i] else np.zeros((0, self.height, self.width, 3), np.uint8)
            for i in range(self.num_envs)
        ]

    # --- gymnasium API ---------------------------------------------------------------------

    @property
    def done(self) -> np.ndarray:
        """(B,) bool: rollouts whose episode has ended (or that were never reset)."""
        return self._done | ~self._started

    def stop(self, indices: Sequence[int]) -> None:
        """End rollouts early (their policy failed, say): they count as done until reset and
        cost no more compute."""
        self._done[list(indices)] = True

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict[str, Any] | None = None):
        if isinstance(seed, (int, np.integer)):
            super().reset(seed=int(seed))
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(self.num_envs, bool)
        mask = np.asarray(mask)
        if mask.shape != (self.num_envs,) or mask.dtype != np.bool_ or not mask.any():
            raise RolloutError(
                self.name,
                None,
                f"options['reset_mask'] must be a ({self.num_envs},) bool array "
                f"with at least one True, got {mask.dtype} {mask.shape}",
            )
        indices = [int(i) for i in np.flatnonzero(mask)]
        seeds = self._reset_seeds(seed, indices)
        started = self._start(indices, seeds, options)
        for i in indices:
            frame, instruction = started[i]
            self._obs[i] = frame
            self._instructions[i] = instruction
            self._seeds[i] = seeds[indices.index(i)]
        self._started[mask] = True
        self._done[mask] = False
        self._steps[mask] = 0
        self._frames[mask] = 0
        self._clipped[:] = 0
        self._clipped_total[mask] = 0
        return self._obs.copy(), self._info(mask)

    def _reset_seeds(self, seed: int | Sequence[int] | None, indices: list[int]) -> list[int]:
        if seed is None:
            return [int(s) for s in self.np_random.integers(0, 2**31 - 1, size=len(indices))]
        if isinstance(seed, (int, np.integer)):
            return [int(seed) + i for i in indices]
        seeds = per_rollout(list(seed), indices, self.num_envs, self.name, "seed")
        for i, s in zip(indices, seeds):
            if not isinstance(s, (int, np.integer)) or s < 0:
                raise RolloutError(self.name, i, f"seed must be a non-negative int, got {s!r}")
        return [int(s) for s in seeds]

    def step(self, actions: Any):
        if not self._started.all():
            raise RolloutError(
                self.name,
                [int(i) for i in np.flatnonzero(~self._started)],
                "step() before reset(): reset every rollout first",
            )
        active = [int(i) for i in np.flatnonzero(~self._done)]
        chunks = self._check_actions(actions, active)
        self._clipped[:] = 0
        for i, a in chunks.items():
            n = min(len(a) // self.frame_skip, self.max_frames - int(self._frames[i]))
            a = a[: n * self.frame_skip]  # actions past the episode's end are ignored
            clipped = np.clip(a, self.action_low, self.action_high)
            self._clipped[i] = int((clipped != a).sum())
            chunks[i] = clipped
        self._clipped_total += self._clipped
        if chunks:
            for i, frame in self._advance(chunks).items():
                self._obs[i] = frame
        advanced = np.zeros(self.num_envs, bool)
        for i, a in chunks.items():
            advanced[i] = True
            self._steps[i] += len(a)
            self._frames[i] += len(a) // self.frame_skip
        self._done |= self._frames >= self.max_frames
        rewards = np.zeros(self.num_envs, np.float32)
        terminated = np.zeros(self.num_envs, bool)
        return self._obs.copy(), rewards, terminated, self._done.copy(), self._info(advanced)

    def _check_actions(self, actions: Any, active: list[int]) -> dict[int, np.ndarray]:
        """Per active rollout, its raw actions as float32 (m, A), m a positive multiple of k."""
        b, k, a_dim = self.num_envs, self.frame_skip, self.action_dim
        want = f"(m, {a_dim}) with m a positive multiple of the frame skip {k}" + (" (or one action)" if k == 1 else "")
        if isinstance(actions, (list, tuple)):
            rows = actions
        else:
            try:
                arr = np.asarray(actions)
            except ValueError as exc:  # ragged nesting
                raise RolloutError(
                    self.name,
                    None,
                    f"actions are not an array ({exc}); pass a list of B arrays for chunks of different lengths",
                ) from None
            if arr.ndim == 2 and k == 1 and arr.shape[1] == a_dim:
                arr = arr[:, None]
            if arr.ndim != 3:
                raise RolloutError(
                    self.name,
                    None,
                    f"expected actions (B={b}, m, {a_dim}) or a list of B arrays {want}, got shape {arr.shape}",
                )
            rows = arr
        if len(rows) != b:
            raise RolloutError(self.name, None, f"expected actions for {b} rollouts, got {len(rows)}")
        out: dict[int, np.ndarray] = {}
        for i in active:
            try:
                r = np.asarray(rows[i])
            except ValueError as exc:
                raise RolloutError(self.name, i, f"actions are not an array ({exc})") from None
            if r.dtype.kind not in "fiub":
                raise RolloutError(self.name, i, f"expected numeric actions, got dtype {r.dtype}")
            if r.ndim == 1 and k == 1 and r.shape == (a_dim,):
                r = r[None]
            if r.ndim != 2 or r.shape[1] != a_dim or r.shape[0] == 0 or r.shape[0] % k:
                raise RolloutError(self.name, i, f"expected raw actions of shape {want}, got {r.shape}")
            r = r.astype(np.float32)
            if (bad := first_non_finite(r)) is not None:
                t, d = bad
                raise RolloutError(self.name, i, f"non-finite action {r[t, d]} at chunk step {t}, dim {d}")
            out[i] = r
        return out

    def _info(self, active: np.ndarray) -> dict[str, Any]:
        return {
            "instruction": np.array(self._instructions, dtype=object),
            "seed": np.array([-1 if s is None else s for s in self._seeds], dtype=np.int64),
            "step": self._steps.copy(),
            "frame": self._frames.copy(),
            "clipped": self._clipped.copy(),
            "clipped_total": self._clipped_total.copy(),
            "active": active.copy(),
            **self._extra_info(),
        }
