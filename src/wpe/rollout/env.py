"""`WorldModelEnv`: B policy rollouts inside a trained world model, as a gymnasium ``VectorEnv``.

The interface (raw action units, frame skip, chunks, truncation, info keys, errors) is the one
`wpe.rollout.base` describes, shared with `wpe.sim.vector.MetaWorldVectorEnv`. Here:

- Initial frames: ``reset(options={"frames": ...})`` with uint8 frames per rollout, (B, H, W, 3)
  or (B, n0, H, W, 3) for n0 context frames (optionally ``"context_actions"``: the n0*k raw
  actions that led to them, else the mean action, as training pads an episode's start), or
  ``options={"episodes": [ids]}`` with dataset episode ids (``"start"``: the raw frame index
  to start from, default 0; up to ``context`` earlier world-model frames and their recorded
  actions come along). Reset without either is an error. The first observation is the given
  frame itself, not its codec reconstruction, so it equals the simulator's.
- Each step's raw actions are clipped to the training data's range (``config.data.action_low``
  / ``action_high``), normalised with the run's normaliser and concatenated k at
  a time into world-model frame actions; the sliding-window sampler generates the frames with
  the KV cache, one block per chunk where the trained window allows (``horizon`` caps it),
  for all active rollouts in one batch; finished rollouts are left out of the batch.
- Only each rollout's newest frame is decoded per step (the observation); `video` decodes
  the rest on demand. Noise comes from each rollout's generator, seeded by its reset seed,
  so a rollout does not depend on the others in its batch.
- ``info["episode_id"]``: the dataset episode a rollout started from ("" for images).

To start world-model rollouts exactly where the simulator starts::

    sim = MetaWorldVectorEnv.from_world_model(wm, num_envs=B, task="push-v3")
    obs, info = sim.reset(seed=seeds)
    env = WorldModelEnv(wm, num_envs=B)
    env.reset(seed=seeds, options={"frames": obs, "instruction": info["instruction"]})
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from wpe.data.actions import frame_actions
from wpe.errors import DatasetError
from wpe.model.run import WorldModel, load_world_model
from wpe.rollout.base import RolloutError, RolloutVectorEnv, per_rollout
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler


class WorldModelEnv(RolloutVectorEnv):
    name = "WorldModelEnv"

    def __init__(
        self,
        world_model: WorldModel | str | Path,
        num_envs: int = 1,
        *,
        max_steps: int = 150,
        sampler: SamplerConfig = SamplerConfig(),
        device: str | torch.device | None = None,
        dataset: Any = None,
        instruction: str = "",
        max_episode_steps: int | None = None,
    ):
        """``world_model``: a loaded `WorldModel` or a run directory. ``max_steps`` raw steps per
        episode (``max_episode_steps``, gymnasium's name, overrides it). ``sampler``: how frames
        are generated (its horizon caps a block; by default a block is the policy's chunk, up to
        the window). ``dataset``: a `Dataset` or path for
        episode-id resets (default: the run's training data). ``instruction``: the default for
        resets from images."""
        if isinstance(world_model, (str, Path)):
            world_model = load_world_model(world_model, device or "cpu")
        elif device is not None:
            world_model.model.to(device)
            world_model.codec.to(device)
        self.wm = world_model
        self.device = next(world_model.model.parameters()).device
        data = world_model.config.data
        try:
            self.sampler = WindowSampler.for_world_model(world_model, sampler)
        except ValueError as exc:
            raise RolloutError(self.name, None, str(exc)) from None
        self._setup(
            num_envs,
            data.height,
            data.width,
            data.action_dim,
            data.frame_skip,
            max_episode_steps or max_steps,
            data.action_low,
            data.action_high,
            float(data.fps or 10.0),
        )
        self.rollouts = Rollouts(self.sampler, self.num_envs)
        self.default_instruction = instruction
        self._dataset = dataset
        self._episode_ids = [""] * self.num_envs
        self._video: list[list[np.ndarray | None]] = [[] for _ in range(self.num_envs)]

    # --- reset -----------------------------------------------------------------------------

    @property
    def dataset(self):
        """The dataset episode-id resets read (opened on first use)."""
        if self._dataset is None:
            path = self.wm.config.data.path
            if not path:
                raise RolloutError(self.name, None, "no dataset for episode-id resets: pass dataset=")
            self._dataset = path
        if isinstance(self._dataset, (str, Path)):
            from wpe.data import open_dataset

            self._dataset = open_dataset(self._dataset)
        return self._dataset

    def _normalise(self, raw: np.ndarray) -> np.ndarray:
        """Raw (n*k, A) -> world-model frame actions (n, k*A), chronological within a frame."""
        return self.wm.normalizer(raw).reshape(-1, self.frame_skip * self.action_dim)

    def _from_frames(self, i: int, frames: Any, raw_actions: Any) -> tuple[np.ndarray, np.ndarray]:
        f = np.asarray(frames)
        if f.ndim == 3:
            f = f[None]
        hw = (self.height, self.width, 3)
        if f.dtype != np.uint8 or f.ndim != 4 or f.shape[1:] != hw or f.shape[0] < 1:
            raise RolloutError(
                self.name, i, f"expected initial frames uint8 {hw} or (n0, *{hw}), got {f.dtype} {f.shape}"
            )
        n0, d = f.shape[0], self.frame_skip * self.action_dim
        if raw_actions is None:
            return f, np.zeros((n0, d), np.float32)
        a = np.asarray(raw_actions, dtype=np.float32)
        if a.shape != (n0 * self.frame_skip, self.action_dim) or not np.isfinite(a).all():
            raise RolloutError(
                self.name,
                i,
                f"context_actions: expected {n0 * self.frame_skip} finite raw actions "
                f"({n0} frames x frame skip {self.frame_skip}, {self.action_dim} dims), "
                f"got {a.shape}",
            )
        return f, self._normalise(np.clip(a, self.action_low, self.action_high))

    def _from_episode(self, i: int, episode_id: str, start: int) -> tuple[np.ndarray, np.ndarray, str]:
        try:
            ep = self.dataset.load(episode_id)
        except (KeyError, FileNotFoundError, DatasetError) as exc:
            raise RolloutError(self.name, i, f"cannot load episode {episode_id!r}: {exc}") from None
        k = self.frame_skip
        if not 0 <= start < len(ep):
            raise RolloutError(self.name, i, f"start {start} is outside episode {episode_id!r} of {len(ep)} frames")
        if ep.resolution != (self.height, self.width) or ep.action_dim != self.action_dim:
            raise RolloutError(
                self.name,
                i,
                f"episode {episode_id!r} has {ep.resolution} frames and "
                f"{ep.action_dim}-dim actions; the world model wants "
                f"{(self.height, self.width)} and {self.action_dim}",
            )
        n0 = min(self.sampler.config.context, start // k + 1)
        idx = start - k * np.arange(n0 - 1, -1, -1)
        acts = frame_actions(self.wm.normalizer(ep.actions), k)[idx]
        return ep.frames[idx], acts, ep.instruction

    def _start(
        self, indices: list[int], seeds: list[int], options: dict[str, Any]
    ) -> dict[int, tuple[np.ndarray, str]]:
        frames, episodes = options.get("frames"), options.get("episodes")
        if frames is None and episodes is None:
            raise RolloutError(
                self.name,
                indices,
                "reset needs initial frames: pass options={'frames': uint8 "
                "(B, H, W, 3)} (e.g. the simulator's first observations) or "
                "options={'episodes': [dataset episode ids]}",
            )
        if frames is not None and episodes is not None:
            raise RolloutError(self.name, None, "pass options 'frames' or 'episodes', not both")
        instructions = per_rollout(options.get("instruction"), indices, self.num_envs, self.name, "instruction")
        starts: list[tuple[np.ndarray, np.ndarray, str, str]] = []
        if frames is not None:
            rows = per_rollout(frames, indices, self.num_envs, self.name, "frames")
            acts = per_rollout(options.get("context_actions"), indices, self.num_envs, self.name, "context_actions")
            for i, f, a, text in zip(indices, rows, acts, instructions):
                f, za = self._from_frames(i, f, a)
                starts.append((f, za, self.default_instruction if text is None else str(text), ""))
        else:
            ids = per_rollout(
                list(episodes) if not isinstance(episodes, str) else episodes,
                indices,
                self.num_envs,
                self.name,
                "episodes",
            )
            first = per_rollout(options.get("start", 0), indices, self.num_envs, self.name, "start")
            for i, eid, s, text in zip(indices, ids, first, instructions):
                f, za, ep_text = self._from_episode(i, str(eid), int(s))
                starts.append((f, za, ep_text if text is None else str(text), str(eid)))
        out = {}
        for i, seed, (f, za, text, eid) in zip(indices, seeds, starts):
            z = self.wm.codec.encode(torch.from_numpy(np.ascontiguousarray(f[None])).to(self.device))[0]
            self.rollouts.reset(i, z.float(), torch.from_numpy(za).to(self.device), seed)
            self._video[i] = list(f)
            self._episode_ids[i] = eid
            out[i] = (f[-1], text)
        return out

    # --- step ------------------------------------------------------------------------------

    def _advance(self, chunks: dict[int, np.ndarray]) -> dict[int, np.ndarray]:
        actions = {i: torch.from_numpy(self._normalise(a)).to(self.device) for i, a in chunks.items()}
        new = self.rollouts.advance(actions, max_block=self.sampler.config.horizon)
        for i, z in new.items():
            self._video[i].extend([None] * len(z))
        idx = list(new)
        newest = torch.stack([new[i][-1] for i in idx])[:, None]  # (B_active, 1, C, h, w)
        decoded = self.wm.codec.decode(newest).cpu().numpy()[:, 0]
        out = {}
        for row, i in enumerate(idx):
            self._video[i][-1] = decoded[row]
            out[i] = decoded[row]
        return out

    def _extra_info(self) -> dict[str, np.ndarray]:
        return {"episode_id": np.array(self._episode_ids, dtype=object)}

    # --- the end of a rollout ---------------------------------------------------------------
    # A rollout that has ended (run to its end, or stopped) is not advanced again before its next
    # reset, so its rolling-cache k/v (~67 MB at the paper preset) is freed at once; its latents stay
    # for the video.

    def step(self, actions: Any):
        ended = self.done
        out = super().step(actions)
        self.rollouts.release(np.flatnonzero(self.done & ~ended).tolist())
        return out

    def stop(self, indices: Sequence[int]) -> None:
        super().stop(indices)
        self.rollouts.release([int(i) for i in indices])

    # --- video -----------------------------------------------------------------------------

    def video(self, index: int, batch: int = 32) -> np.ndarray:
        """uint8 (T, H, W, 3) of rollout ``index``: the initial frame(s) as given, then every
        generated frame (decoded now where the observations did not need it)."""
        frames = self._video[index]
        if not frames:
            raise RolloutError(self.name, index, "no video: the rollout was never reset")
        missing = [t for t, f in enumerate(frames) if f is None]
        if missing:
            latents = self.rollouts.latents(index)
            for s in range(0, len(missing), batch):
                ts = missing[s : s + batch]
                dec = self.wm.codec.decode(latents[ts][None]).cpu().numpy()[0]
                for t, f in zip(ts, dec):
                    frames[t] = f
        return np.stack(frames)

    def latents(self, index: int) -> torch.Tensor:
        """(T, C, h, w) latents of rollout ``index``: context first, then generated."""
        return self.rollouts.latents(index)

    def close_extras(self, **kwargs: Any) -> None:
        self._video = [[] for _ in range(self.num_envs)]
        self.rollouts.release(range(self.num_envs))


def make_env(world_model: WorldModel | str | Path, num_envs: int = 1, **kwargs: Any) -> WorldModelEnv:
    """Vector entry point for ``gymnasium.make_vec("wpe/WorldModel-v0", num_envs, world_model=...)``."""
    return WorldModelEnv(world_model, num_envs, **kwargs)
