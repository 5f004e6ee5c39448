"""Rotary position embeddings (RoPE, Su et al. 2021): temporal (1-D) and spatial (2-D, half the
channels per axis). Channel pairs are (i, i + d/2)."""

from __future__ import annotations

import torch
from torch import Tensor


def rope_angles(positions: Tensor, dim: int, base: float = 10_000.0) -> Tensor:
    """Angles (L, dim/2) rotating ``dim`` channels for each of the L float ``positions``."""
    inv_freq = base ** (-torch.arange(0, dim, 2, dtype=torch.float32, device=positions.device) / dim)
    return positions.float()[:, None] * inv_freq[None, :]


def rope_2d(height: int, width: int, head_dim: int, device: torch.device) -> Tensor:
    """Angles (height*width, head_dim/2): half the channels rotate with the row, half with the column."""
    rows = torch.arange(height, device=device).repeat_interleave(width)
    cols = torch.arange(width, device=device).repeat(height)
    return torch.cat([rope_angles(rows, head_dim // 2), rope_angles(cols, head_dim // 2)], dim=-1)


def apply_rope(x: Tensor, angles: Tensor) -> Tensor:
    """Rotate channel pairs (i, i + d/2) of ``x`` (..., L, d) by ``angles`` (L, d/2)."""
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
