"""Training clips: windows of encoded frames with the actions that connect them (frame j of a
clip is dataset frame s0 + j*k; its action is `wpe.data.actions.frame_actions`' row)."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from wpe.data.actions import frame_actions
from wpe.errors import WpeError


class ClipSampler:
    """Random clips of ``length`` world-model frames from per-episode latents."""

    def __init__(self, latents: list[Tensor], actions: list[np.ndarray], length: int, frame_skip: int, seed: int = 0):
        if not latents:
            raise WpeError("no episodes to train on: the dataset (split) is empty")
        span = (length - 1) * frame_skip + 1  # dataset frames one clip covers
        self.latents = latents
        self.actions = [torch.from_numpy(frame_actions(a, frame_skip)) for a in actions]
        self.length, self.frame_skip = length, frame_skip
        self.starts = np.array([max(z.shape[0] - span + 1, 0) for z in latents])
        if self.starts.sum() == 0:
            longest = max(z.shape[0] for z in latents)
            raise WpeError(
                f"every episode is shorter than one clip: {length} frames x frame skip {frame_skip} needs "
                f"{span} dataset frames, the longest episode has {longest}"
            )
        self.rng = np.random.default_rng(seed)

    def sample(self, batch: int) -> tuple[Tensor, Tensor]:
        """Latents (B, L, C, h, w) float32 and actions (B, L, k*A)."""
        p = self.starts / self.starts.sum()  # uniform over all valid clip starts
        episodes = self.rng.choice(len(self.latents), size=batch, p=p)
        xs, acts = [], []
        for e in episodes:
            s0 = int(self.rng.integers(self.starts[e]))
            idx = torch.arange(self.length) * self.frame_skip + s0
            xs.append(self.latents[e][idx].float())
            acts.append(self.actions[e][idx])
        return torch.stack(xs), torch.stack(acts)

    def state(self) -> dict:
        return self.rng.bit_generator.state

    def set_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state
