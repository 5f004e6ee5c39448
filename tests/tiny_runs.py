"""Tiny real world-model runs for the tests: a few fp32 steps of a one-layer DiT on an identity codec."""

from __future__ import annotations

from pathlib import Path

from wpe.model.codecs import IdentityCodec
from wpe.training.config import TrainConfig
from wpe.training.world_model import train

TINY = {"dim": 32, "depth": 1, "num_heads": 2, "patch_size": 4}


def tiny_train_config(**changes) -> TrainConfig:
    """2 fp32 steps of the TINY model, a checkpoint at the end, no validation; ``changes`` override."""
    base = dict(steps=2, batch_size=2, precision="fp32", model_overrides=TINY, val_every=1000, ckpt_every=2,
                log_every=1, val_episodes=0)  # fmt: skip
    return TrainConfig(**{**base, **changes})


def train_tiny(data: Path, root: Path, **changes) -> Path:
    """An identity codec at ROOT/codec and a tiny run trained on ``data`` at ROOT/run (returned)."""
    codec, run = root / "codec", root / "run"
    IdentityCodec().save(codec)
    train(data, codec, run, tiny_train_config(**changes), cache_dir=None, progress=False)
    return run
