"""Shared helpers for the model tests."""

import pytest
import torch

from wpe.model.dit import DiT
from wpe.model.presets import DiTConfig

TINY = DiTConfig(in_channels=4, latent_size=8, patch_size=2, dim=64, depth=2, num_heads=4, action_dim=3, max_frames=6)


def randomize_zero_init(model: DiT, std: float = 0.05) -> DiT:
    """Give the zero-initialised modulation and output layers random weights."""
    with torch.no_grad():
        for block in model.blocks:
            block.adaLN_modulation[-1].weight.normal_(0, std)
            block.adaLN_modulation[-1].bias.normal_(0, std)
        for layer in (model.final_layer.adaLN_modulation[-1], model.final_layer.linear):
            layer.weight.normal_(0, std)
            layer.bias.normal_(0, std)
    return model


def inputs(config: DiTConfig, batch: int = 2, frames: int = 5, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, frames, config.in_channels, config.latent_size, config.latent_size, generator=g)
    t = torch.randint(0, 1000, (batch, frames), generator=g)
    a = torch.randn(batch, frames, config.action_dim, generator=g)
    return x, t, a


def tiny_autoencoder_kl(block_out_channels: tuple[int, ...] = (8, 16), latent_channels: int = 4):
    """A random diffusers AutoencoderKL, downsampling 2^(levels - 1), with the SD3 VAE's scaling and shift."""
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    levels = len(block_out_channels)
    return diffusers.AutoencoderKL(
        block_out_channels=block_out_channels,
        down_block_types=("DownEncoderBlock2D",) * levels,
        up_block_types=("UpDecoderBlock2D",) * levels,
        latent_channels=latent_channels,
        norm_num_groups=4,
        layers_per_block=1,
        scaling_factor=1.5305,
        shift_factor=0.0609,
    ).eval()
