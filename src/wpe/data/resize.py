"""Resizing frames and segmentation masks (dataset conversion, remote policies' inputs)."""

from __future__ import annotations

import numpy as np


def resize_image(image: np.ndarray, size: tuple[int, int], pad: bool = False) -> np.ndarray:
    """Antialiased bilinear resize of uint8 images (..., H, W, 3) to ``size`` (h, w); with ``pad``
    keep the aspect ratio and pad with black, like openpi's ``image_tools.resize_with_pad``."""
    import torch
    import torch.nn.functional as F

    h, w = size
    H, W = image.shape[-3:-1]
    if (H, W) == (h, w):
        return image
    nh, nw = (h, w) if not pad else (max(1, round(H * min(h / H, w / W))), max(1, round(W * min(h / H, w / W))))
    lead = image.shape[:-3]
    t = torch.from_numpy(np.ascontiguousarray(image)).reshape(-1, H, W, 3).permute(0, 3, 1, 2).float()
    r = F.interpolate(t, size=(nh, nw), mode="bilinear", antialias=True, align_corners=False)
    r = r.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    out = np.zeros((r.shape[0], h, w, 3), dtype=np.uint8)
    top, left = (h - nh) // 2, (w - nw) // 2
    out[:, top : top + nh, left : left + nw] = r
    return out.reshape(*lead, h, w, 3)


def resize_masks(masks: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of label masks (..., H, W): labels are classes, never blended."""
    h, w = size
    H, W = masks.shape[-2:]
    rows = ((np.arange(h) + 0.5) * H / h).astype(np.int64)
    cols = ((np.arange(w) + 0.5) * W / w).astype(np.int64)
    return masks[..., rows[:, None], cols[None, :]]
