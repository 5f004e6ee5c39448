"""Small real datasets and codecs for training tests."""

from __future__ import annotations

from pathlib import Path

import pytest

from wpe.collect import CollectConfig, collect
from wpe.model.codecs import IdentityCodec


@pytest.fixture(scope="session")
def grid_data(tmp_path_factory) -> Path:
    """Gridworld, 32 px, 12 episodes of 25 frames (2 held out)."""
    out = tmp_path_factory.mktemp("grid")
    cfg = CollectConfig(
        env="gridworld",
        tasks=("grid",),
        noise=(0.0, 0.5),
        episodes=6,
        max_steps=24,
        resolution=32,
        workers=1,
        test_fraction=0.2,
    )
    collect(cfg, out, progress=False)
    return out


@pytest.fixture(scope="session")
def identity_codec(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("codec")
    IdentityCodec().save(out)
    return out
