"""Per-frame metrics of generated video against the truth: MSE, PSNR, SSIM, LPIPS (where weights
exist), and MSE inside regions: the moving region, the robot arm and the task objects (from masks).

The moving region (pixels where the true frame differs from the last context frame, plus the
robot arm) is where a model that ignores its actions cannot hide behind a static scene.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from pytorch_msssim import ssim

from wpe.data.episode import MASK_OBJECT, MASK_ROBOT


def _masked_mse(err: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """err (B, T, H, W) squared error averaged over channels; mask bool (B, T, H, W) -> (B, T), NaN where empty."""
    n = mask.sum(axis=(-1, -2))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, (err * mask).sum(axis=(-1, -2)) / n, np.nan)


def _squared_error(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """uint8 (..., H, W, 3) pair -> squared error in [0, 1] units averaged over channels (..., H, W)."""
    return ((a.astype(np.float32) / 255 - b.astype(np.float32) / 255) ** 2).mean(-1)


def moving_region(true: np.ndarray, last: np.ndarray, masks: np.ndarray | None, threshold: float) -> np.ndarray:
    """bool (B, T, H, W): where uint8 ``true`` (B, T, H, W, 3) differs from the last context
    frame ``last`` (B, H, W, 3) by more than ``threshold`` in some channel, plus the robot arm."""
    moving = np.abs(true.astype(np.float32) / 255 - last[:, None].astype(np.float32) / 255).max(-1) > threshold
    return moving | (masks == MASK_ROBOT) if masks is not None else moving


def region_mse(a: np.ndarray, b: np.ndarray, region: np.ndarray) -> np.ndarray:
    """MSE (B, T) between uint8 frame sets (B, T, H, W, 3) inside ``region``; NaN where it is empty."""
    return _masked_mse(_squared_error(a, b), region)


def frame_metrics(
    pred: np.ndarray,
    true: np.ndarray,
    last: np.ndarray,
    masks: np.ndarray | None,
    moving_threshold: float,
    lpips: Callable | None = None,
) -> dict[str, np.ndarray]:
    """Per-episode, per-frame metrics (B, T) of uint8 predictions against the truth; ``lpips``
    maps two (N, 3, H, W) batches in [0, 1] to (N,) distances."""
    p, t = pred.astype(np.float32) / 255, true.astype(np.float32) / 255
    err = _squared_error(pred, true)
    mse = err.mean(axis=(-1, -2))
    moving = moving_region(true, last, masks, moving_threshold)
    out = {"mse": mse, "psnr": 10 * np.log10(1.0 / np.maximum(mse, 1e-10)), "moving_mse": _masked_mse(err, moving)}
    b, n = mse.shape
    xs = torch.from_numpy(p.reshape(b * n, *p.shape[2:])).permute(0, 3, 1, 2)
    ys = torch.from_numpy(t.reshape(b * n, *t.shape[2:])).permute(0, 3, 1, 2)
    win = min(11, p.shape[2] - (p.shape[2] + 1) % 2)  # odd, no larger than the frame
    out["ssim"] = ssim(xs, ys, data_range=1.0, size_average=False, win_size=win).numpy().reshape(b, n)
    if lpips is not None:
        with torch.no_grad():
            out["lpips"] = lpips(xs, ys).numpy().reshape(b, n)
    if masks is not None:
        out["arm_mse"] = _masked_mse(err, masks == MASK_ROBOT)
        out["object_mse"] = _masked_mse(err, masks == MASK_OBJECT)
    return out
