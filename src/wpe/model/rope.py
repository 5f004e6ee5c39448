"""Rotary position embeddings (RoPE, Su et al. 2021): temporal (1-D) and spatial (2-D, half the
channels per axis). Channel pairs are (i, i + d/2).

Spatial embeddings come in two kinds (`SPATIAL_ROPES`): "standard" rotates by integer grid
positions at frequencies base^(-2i/d); "pixel" (WorldGym's variant for its Bridge model) spreads
each axis over [-1, 1] and uses frequencies linearly spaced from pi to 128 pi, so the same
rotation covers the frame whatever its grid size. Temporal embeddings are always standard: only
they see position differences alone, which the KV caches rely on.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

SPATIAL_ROPES = ("standard", "pixel")
PIXEL_MAX_FREQ = 128.0  # WorldGym's 256 / 2, in units of pi


def rope_angles(positions: Tensor, dim: int, base: float = 10_000.0) -> Tensor:
    """Angles (L, dim/2) rotating ``dim`` channels for each of the L float ``positions``."""
    inv_freq = base ** (-torch.arange(0, dim, 2, dtype=torch.float32, device=positions.device) / dim)
    return positions.float()[:, None] * inv_freq[None, :]


def pixel_angles(size: int, dim: int, device: torch.device) -> Tensor:
    """Angles (size, dim/2) of the "pixel" kind: positions linspace(-1, 1, size), frequencies
    linspace(1, 128, dim/2) x pi."""
    coords = torch.linspace(-1, 1, size, dtype=torch.float32, device=device)
    freqs = torch.linspace(1.0, PIXEL_MAX_FREQ, dim // 2, dtype=torch.float32, device=device) * math.pi
    return coords[:, None] * freqs[None, :]


def rope_2d(height: int, width: int, head_dim: int, device: torch.device, kind: str = "standard") -> Tensor:
    """Angles (height*width, head_dim/2): half the channels rotate with the row, half with the column."""
    if kind == "pixel":
        rows, cols = pixel_angles(height, head_dim // 2, device), pixel_angles(width, head_dim // 2, device)
        return torch.cat([rows.repeat_interleave(width, 0), cols.repeat(height, 1)], dim=-1)
    rows = torch.arange(height, device=device).repeat_interleave(width)
    cols = torch.arange(width, device=device).repeat(height)
    return torch.cat([rope_angles(rows, head_dim // 2), rope_angles(cols, head_dim // 2)], dim=-1)


def apply_rope(x: Tensor, angles: Tensor) -> Tensor:
    """Rotate channel pairs (i, i + d/2) of ``x`` (..., L, d) by ``angles`` (L, d/2)."""
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)
