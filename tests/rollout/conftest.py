"""The tiny trained run (`grid_run`, in tests/conftest.py) loaded for the rollout tests."""

from __future__ import annotations

import pytest
import torch

from wpe.model.run import WorldModel, load_world_model


def randomise(wm: WorldModel, std: float = 0.2, seed: int = 0) -> WorldModel:
    """Non-zero weights everywhere (a 2-step run is still near its zero-initialised output, where any
    sampler would agree with any other)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in wm.model.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)
    return wm


@pytest.fixture
def grid_wm(grid_run) -> WorldModel:
    return load_world_model(grid_run)


@pytest.fixture
def random_wm(grid_run) -> WorldModel:
    return randomise(load_world_model(grid_run))
