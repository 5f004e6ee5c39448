"""Simulators as gymnasium ``VectorEnv`` s, the ground truth that `wpe.rollout.env.WorldModelEnv`
imitates, with the same interface (`wpe.rollout.base`): `MetaWorldVectorEnv`, B Meta-World
episodes, and `GridWorldVectorEnv`, B gridworlds, both a `SimVectorEnv` of B simulators.

Each Meta-World sub-environment is a `MetaWorldSim` (one task per sub-environment, or one for all). One
env step executes a chunk of h*k raw actions (k = ``frame_skip``, the world model's) one raw
step at a time and returns the frame after the last, so observations arrive at world-model
frame rate exactly as the world model's do. Actions are clipped to [-1, 1] (what Meta-World
applies anyway) and counted.

``reset(seed=seeds)`` puts each sub-environment in the configuration of its seed and returns
its first frame; passing those frames to ``WorldModelEnv.reset(options={"frames": obs})``
starts the world model from the same images. Extra info keys: ``success`` (any raw step of
this env step succeeded), ``success_any`` (at any step since reset), ``state`` (B, 39)
simulator states (what scripted experts read; ``state(i)`` gives rollout i's), ``task``. `video` gives the frames at
world-model frame rate; `video(i, raw=True)` every raw step's frame, `states(i)` the state at each
of them; `masks` the segmentation masks where ``masks=True``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from wpe.rollout.base import RolloutError, RolloutVectorEnv
from wpe.sim.gridworld import GridWorld, GridWorldConfig
from wpe.sim.metaworld import DEFAULT_RENDER, MetaWorldConfig, MetaWorldSim

if TYPE_CHECKING:
    from wpe.model.run import RunData, WorldModel


def world_model_render(data: RunData) -> dict[str, Any]:
    """`MetaWorldVectorEnv` arguments that render the frames a world model was trained on: its frame
    skip, resolution (square frames: `MetaWorldVectorEnv.from_world_model` checks), camera and its
    data's render options (`DatasetInfo.render`)."""
    camera = data.camera or "corner2"
    return {"frame_skip": data.frame_skip, "resolution": data.height, "camera": camera, **DEFAULT_RENDER, **data.render}


class SimVectorEnv(RolloutVectorEnv):
    """B simulators stepped as one vector env: anything with ``reset(seed) -> Observation``,
    ``step(action) -> (Observation, success)``, ``instruction``, ``fps`` and ``close()``
    (`MetaWorldSim`, `GridWorld`)."""

    name = "SimVectorEnv"

    def __init__(
        self,
        sims: Sequence[Any],
        height: int,
        width: int,
        *,
        frame_skip: int,
        max_steps: int,
        action_low: Sequence[float],
        action_high: Sequence[float],
    ):
        self.sims = list(sims)
        if not self.sims:
            raise RolloutError(self.name, None, "num_envs must be >= 1, got 0")
        self._setup(
            len(self.sims), height, width, len(action_low), frame_skip, max_steps, action_low, action_high,
            fps=self.sims[0].fps,
        )  # fmt: skip
        b = self.num_envs
        self._state: np.ndarray | None = None  # (B, S) once a reset shows S
        self._success = np.zeros(b, bool)
        self._success_any = np.zeros(b, bool)
        self._raw: list[list[np.ndarray]] = [[] for _ in range(b)]
        self._states: list[list[np.ndarray]] = [[] for _ in range(b)]  # per raw step, as _raw
        self._masks: list[list[np.ndarray]] = [[] for _ in range(b)]

    @property
    def succeeded(self) -> np.ndarray:
        """(B,) bool: each rollout's success at any step since its reset (``info["success_any"]``)."""
        return self._success_any.copy()

    def first_frames(self, seeds: Sequence[int]) -> tuple[np.ndarray, list[str]]:
        """The first frame (uint8 (n, H, W, 3)) and instruction of each seed's scene, rendered one by
        one by sub-env 0: the start images of world-model rollouts of these scenes."""
        first = np.arange(self.num_envs) == 0
        starts = [self.reset(seed=[int(s)], options={"reset_mask": first})[0][0] for s in seeds]
        return np.stack(starts), [self._instructions[0]] * len(starts)

    def _start(
        self, indices: list[int], seeds: list[int], options: dict[str, Any]
    ) -> dict[int, tuple[np.ndarray, str]]:
        out = {}
        for i, seed in zip(indices, seeds):
            obs = self.sims[i].reset(seed)
            if self._state is None:
                self._state = np.zeros((self.num_envs, *obs.state.shape), np.float32)
            self._state[i] = obs.state
            self._success[i] = self._success_any[i] = False
            self._raw[i] = [obs.frame]
            self._states[i] = [obs.state]
            self._masks[i] = [] if obs.mask is None else [obs.mask]
            out[i] = (obs.frame, self.sims[i].instruction)
        return out

    def _advance(self, chunks: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        out = {}
        for i, actions in chunks.items():
            sim = self.sims[i]
            for a in actions:
                obs, ok = sim.step(a)
                self._success[i] |= ok
                self._raw[i].append(obs.frame)
                self._states[i].append(obs.state)
                if obs.mask is not None:
                    self._masks[i].append(obs.mask)
            self._state[i] = obs.state
            self._success_any[i] |= self._success[i]
            out[i] = obs.frame
        return out

    def step(self, actions: Any):
        self._success[:] = False
        return super().step(actions)

    def _extra_info(self) -> dict[str, np.ndarray]:
        return {"success": self._success.copy(), "success_any": self._success_any.copy(), "state": self._state.copy()}

    def state(self, index: int) -> np.ndarray:
        """float32 (S,): the simulator state of rollout ``index`` after its last step (Meta-World: its
        39-dim observation vector: hand xyz, gripper opening, object poses, the previous step's copy of
        those, goal)."""
        if self._state is None:
            raise RolloutError(self.name, index, "no state: the sub-env was never reset")
        return self._state[index].copy()

    def video(self, index: int, raw: bool = False) -> np.ndarray:
        """uint8 (T, H, W, 3): frames at world-model frame rate (every k-th raw step), or every
        raw step's frame with ``raw=True``."""
        frames = self._raw[index]
        if not frames:
            raise RolloutError(self.name, index, "no video: the sub-env was never reset")
        return np.stack(frames if raw else frames[:: self.frame_skip])

    def states(self, index: int) -> np.ndarray:
        """float32 (T, S): `state` at every raw step since reset, one per frame of ``video(index, raw=True)``."""
        if not self._states[index]:
            raise RolloutError(self.name, index, "no states: the sub-env was never reset")
        return np.stack(self._states[index])

    def masks(self, index: int, raw: bool = False) -> np.ndarray:
        """uint8 (T, H, W) segmentation masks like `video` (needs ``masks=True``)."""
        if not self._masks[index]:
            raise RolloutError(self.name, index, "no masks: build the env with masks=True and reset it")
        return np.stack(self._masks[index] if raw else self._masks[index][:: self.frame_skip])

    def close_extras(self, **kwargs: Any) -> None:
        for sim in getattr(self, "sims", []):
            sim.close()


class MetaWorldVectorEnv(SimVectorEnv):
    name = "MetaWorldVectorEnv"

    def __init__(
        self,
        num_envs: int = 1,
        task: str | Sequence[str] = "reach-v3",
        *,
        frame_skip: int = 1,
        max_steps: int = 150,
        camera: str = "corner2",
        resolution: int = 64,
        fovy: float | None = 40.0,
        goal_marker: float | None = None,
        masks: bool = False,
        max_episode_steps: int | None = None,
    ):
        tasks = [task] * num_envs if isinstance(task, str) else list(task)
        if len(tasks) != num_envs:
            raise RolloutError(self.name, None, f"expected one task or {num_envs} (one per sub-env), got {len(tasks)}")
        max_steps = max_episode_steps or max_steps
        self.tasks = tasks
        self.sims = []
        try:
            for t in tasks:
                config = MetaWorldConfig(
                    task=t,
                    camera=camera,
                    resolution=resolution,
                    fovy=fovy,
                    max_steps=max_steps,
                    masks=masks,
                    goal_marker=goal_marker,
                )
                self.sims.append(MetaWorldSim(config))
            bound = [1.0] * MetaWorldSim.action_dim
            super().__init__(
                self.sims, resolution, resolution, frame_skip=frame_skip, max_steps=max_steps,
                action_low=[-b for b in bound], action_high=bound,
            )  # fmt: skip
        except Exception:
            self.close_extras()
            raise

    @classmethod
    def from_world_model(
        cls, world_model: WorldModel, num_envs: int = 1, task: str | Sequence[str] = "reach-v3", **kwargs: Any
    ) -> MetaWorldVectorEnv:
        """The simulator a world model was trained on (`world_model_render`); ``kwargs`` override it."""
        data = world_model.config.data
        if data.height != data.width:
            raise RolloutError(
                cls.name, None, f"Meta-World renders square frames; the world model wants {data.height}x{data.width}"
            )
        return cls(num_envs, task, **{**world_model_render(data), **kwargs})

    def _extra_info(self) -> dict[str, np.ndarray]:
        return {**super()._extra_info(), "task": np.array(self.tasks, dtype=object)}


class GridWorldVectorEnv(SimVectorEnv):
    """B `GridWorld` s (one config for all); actions in [-1, 1] per dim, as the gridworld clips them."""

    name = "GridWorldVectorEnv"

    def __init__(self, num_envs: int = 1, config: GridWorldConfig | None = None, *, frame_skip: int = 1,
                 max_steps: int | None = None):  # fmt: skip
        config = config or GridWorldConfig()
        max_steps = max_steps or config.max_steps
        if max_steps > config.max_steps:
            raise RolloutError(self.name, None, f"max_steps={max_steps} is past the gridworld's {config.max_steps}")
        sims = [GridWorld(config) for _ in range(num_envs)]
        bound = [1.0] * 2 * config.n_squares
        super().__init__(
            sims, config.size, config.size, frame_skip=frame_skip, max_steps=max_steps,
            action_low=[-b for b in bound], action_high=bound,
        )  # fmt: skip


def make_env(num_envs: int = 1, **kwargs: Any) -> MetaWorldVectorEnv:
    """Vector entry point for ``gymnasium.make_vec("wpe/MetaWorld-v0", num_envs, task=...)``."""
    return MetaWorldVectorEnv(num_envs, **kwargs)
