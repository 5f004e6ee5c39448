"""Train the convolutional frame autoencoder: random frames, MSE + L1, bf16 autocast."""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.optim.lr_scheduler import CosineAnnealingLR

from wpe.data import open_dataset
from wpe.errors import WpeError
from wpe.io import write_json
from wpe.model.codecs import ConvAutoencoder, frames_to_unit, load_codec
from wpe.torch_utils import resolve_device, to_device
from wpe.train_loop import TrainLoop


@dataclass
class CodecTrainConfig:
    downsample: int = 4
    latent_channels: int = 8
    base_channels: int = 64
    steps: int = 1000
    batch_size: int = 32
    lr: float = 1e-3
    precision: str = "bf16"
    train_split: str = "train"
    val_split: str = "test"
    val_frames: int = 256
    val_every: int = 250
    seed: int = 0
    device: str = "auto"  # auto|cpu|cuda|cuda:N (`wpe.torch_utils.resolve_device`)
    init_from: str | None = None  # a codec directory of the same architecture to start from (a warm start)


def _frames(dataset, split: str, limit: int | None = None) -> np.ndarray:
    ids = dataset.episode_ids(split)
    if not ids:
        raise WpeError(f"{dataset.path}: no episodes in split {split!r}; splits: {sorted(dataset.splits())}")
    out, n = [], 0
    for eid in ids:
        f = dataset.load(eid).frames
        out.append(f)
        n += len(f)
        if limit is not None and n >= limit * 4:
            break
    return np.concatenate(out)


def psnr(mse: float) -> float:
    return 10 * math.log10(1.0 / max(mse, 1e-12))


@torch.no_grad()
def reconstruction_mse(codec, frames: np.ndarray, chunk: int = 128) -> float:
    """MSE on [0, 1] pixels after encode -> decode (uint8 round trip, as rollouts see it), on the
    codec's device."""
    device = next(codec.parameters()).device
    errs = []
    for i in range(0, len(frames), chunk):
        x = torch.from_numpy(frames[i : i + chunk])[None].to(device)
        rec = codec.decode(codec.encode(x))[0]
        errs.append(((rec.float() - x[0].float()) / 255).pow(2).mean().item() * len(x[0]))
    return sum(errs) / len(frames)


def train_codec(data: str | Path, out: str | Path, cfg: CodecTrainConfig, progress: bool = True) -> dict:
    """Train, fit the latent scale, save to ``out``; returns train/val PSNR and timings."""
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    dataset = open_dataset(data)
    train = _frames(dataset, cfg.train_split)
    val_all = _frames(dataset, cfg.val_split, limit=cfg.val_frames)
    val = val_all[rng.choice(len(val_all), size=min(cfg.val_frames, len(val_all)), replace=False)]
    device = resolve_device(cfg.device)
    codec = _initial_codec(cfg).to(device)
    codec.latent_shape(dataset.info.height, dataset.info.width)
    history = []
    start = time.perf_counter()
    with TrainLoop(
        codec,
        cfg.steps,
        lr=cfg.lr,
        weight_decay=0.0,
        bf16=cfg.precision == "bf16",
        schedule=lambda opt: CosineAnnealingLR(opt, cfg.steps, eta_min=cfg.lr * 0.05),
        desc="train-codec",
        progress=progress,
    ) as loop:
        while not loop.done:
            x = frames_to_unit(
                to_device(torch.from_numpy(train[rng.integers(len(train), size=cfg.batch_size)]), device)
            )
            with loop.forward():
                rec = codec(x)
            loss = F.mse_loss(rec.float(), x) + 0.1 * F.l1_loss(rec.float(), x)
            loop.update(loss, check=_check_finite)
            loop.postfix(loss=f"{loss.item():.4f}")
            if loop.due(cfg.val_every):
                codec.eval()
                val_psnr = psnr(reconstruction_mse(codec, val))
                history.append({"step": loop.step, "val_psnr": val_psnr, "seconds": time.perf_counter() - start})
                loop.write(f"step {loop.step}: val PSNR {val_psnr:.2f} dB")
    codec.eval()
    scale_frames = train[rng.choice(len(train), size=min(512, len(train)), replace=False)]
    codec.fit_latent_scale(torch.from_numpy(scale_frames)[None].to(device))
    result = {
        "config": {**asdict(cfg), "device": device.type},
        "val_psnr": psnr(reconstruction_mse(codec, val)),
        "train_psnr": psnr(reconstruction_mse(codec, train[rng.choice(len(train), size=min(256, len(train)))])),
        "latent_shape": list(codec.latent_shape(dataset.info.height, dataset.info.width)),
        "latent_scale": float(codec.latent_scale),
        "seconds": time.perf_counter() - start,
        "history": history,
    }
    codec.save(out)
    write_json(Path(out) / "train_metrics.json", result)
    return result


def _initial_codec(cfg: CodecTrainConfig) -> ConvAutoencoder:
    """A fresh autoencoder, or the one in ``cfg.init_from`` when its architecture is the one asked for."""
    fresh = ConvAutoencoder(cfg.downsample, cfg.latent_channels, cfg.base_channels)
    if not cfg.init_from:
        return fresh
    init = load_codec(cfg.init_from)
    if not isinstance(init, ConvAutoencoder) or init.config_dict() != fresh.config_dict():
        have = init.config_dict() if isinstance(init, ConvAutoencoder) else type(init).__name__
        raise WpeError(
            f"{cfg.init_from}: a codec {have} cannot start the training of {fresh.config_dict()}; "
            "pass the same --downsample, --latent-channels and --base-channels"
        )
    return init


def _check_finite(loss: torch.Tensor, grad_norm: torch.Tensor | None, step: int) -> None:
    if not torch.isfinite(loss):
        raise WpeError(f"codec loss is {loss.item()} at step {step}; try a lower --lr")
