"""Configurations of the latent video DiT, with named presets."""

from __future__ import annotations

from dataclasses import dataclass

from wpe.model.rope import SPATIAL_ROPES

ACTION_ENCODINGS = ("linear", "bins", "digits")
ACTION_DROPOUT_SCOPES = ("frame", "clip")


@dataclass(frozen=True)
class DiTConfig:
    """Shape of a `wpe.model.dit.DiT`.

    ``depth`` counts *layers* as the paper does: one layer is a spatial DiT block followed by a
    causal temporal DiT block, so ``depth=16`` holds 32 DiT blocks.

    ``action_encoding`` is how the normalised action vector enters the conditioning (see
    `wpe.model.dit.action_embedding`): "linear" (a linear map of the raw values, the default),
    "bins" (each dim clipped to +-``action_range`` and quantised to ``action_bins`` bins) or
    "digits" (each dim clipped and written as a signed decimal string with ``action_decimals``
    decimals, one token per character).

    How the network learned "no action" (for action guidance): ``null_action`` None means a
    withheld action's embedding is zero (wpe's training); a vector (in the network's normalised
    action space) means the network was shown that action instead (WorldGym: zeros with the last
    component 1). ``action_dropout_scope`` "frame" means actions were withheld frame by frame
    (wpe), "clip" that a clip's actions were withheld together (WorldGym), so guidance withholds
    every frame's action, the context's too. ``spatial_rope`` is the spatial rotary kind
    (`wpe.model.rope`). wpe's training sets none of these; imported models do.
    """

    in_channels: int = 16  # latent channels of the frame codec
    latent_size: int = 32  # latent height and width (square frames)
    patch_size: int = 2
    dim: int = 1024
    depth: int = 16
    num_heads: int = 16
    mlp_ratio: float = 4.0
    action_dim: int = 7
    max_frames: int = 20  # training window; the rollout engine's context limit
    action_encoding: str = "linear"  # one of ACTION_ENCODINGS
    action_bins: int = 21  # "bins": bins per action dim
    action_range: float = 3.0  # "bins", "digits": normalised actions are clipped to [-range, range]
    action_decimals: int = 2  # "digits": decimals of each value's string
    spatial_rope: str = "standard"  # one of SPATIAL_ROPES
    null_action: tuple[float, ...] | None = None
    action_dropout_scope: str = "frame"  # one of ACTION_DROPOUT_SCOPES

    def __post_init__(self) -> None:
        if self.null_action is not None:
            object.__setattr__(self, "null_action", tuple(float(v) for v in self.null_action))  # JSON gives a list
            if len(self.null_action) != self.action_dim:
                raise ValueError(
                    f"null_action has {len(self.null_action)} values, expected action_dim {self.action_dim}"
                )
        if self.spatial_rope not in SPATIAL_ROPES:
            raise ValueError(f"spatial_rope {self.spatial_rope!r} is not one of {list(SPATIAL_ROPES)}")
        if self.action_dropout_scope not in ACTION_DROPOUT_SCOPES:
            raise ValueError(
                f"action_dropout_scope {self.action_dropout_scope!r} is not one of {list(ACTION_DROPOUT_SCOPES)}"
            )
        if self.action_encoding not in ACTION_ENCODINGS:
            raise ValueError(f"action_encoding {self.action_encoding!r} is not one of {list(ACTION_ENCODINGS)}")
        if self.action_bins < 2:
            raise ValueError(f"action_bins must be >= 2, got {self.action_bins}")
        if not self.action_range > 0:
            raise ValueError(f"action_range must be positive, got {self.action_range}")
        if not 0 <= self.action_decimals <= 4:
            raise ValueError(f"action_decimals must be in [0, 4], got {self.action_decimals}")
        if self.dim % self.num_heads:
            raise ValueError(f"dim {self.dim} is not divisible by num_heads {self.num_heads}")
        if self.head_dim % 4:
            raise ValueError(f"head_dim {self.head_dim} must be divisible by 4 for 2-D rotary embeddings")
        if self.latent_size % self.patch_size:
            raise ValueError(f"latent_size {self.latent_size} is not divisible by patch_size {self.patch_size}")

    @property
    def head_dim(self) -> int:
        return self.dim // self.num_heads

    @property
    def grid_size(self) -> int:
        return self.latent_size // self.patch_size

    @property
    def tokens_per_frame(self) -> int:
        return self.grid_size**2


# The paper's model (Section 3 / Appendix A; WorldGym's released `world_model.py` uses the same shape):
# 256x256 frames -> SD3 VAE 32x32x16 latents, patch 2 -> 256 tokens per frame. With 16 layers of
# (spatial + temporal) block pairs, qkv projections without bias, this comes to 607.9M parameters
# (608.0M with BridgeData's 10-dim actions), the paper's "609M". Counting 16 DiT blocks in total
# instead would give 306M.
PAPER = DiTConfig()

# A mid-sized model for a single GPU on the same 32x32x16 latents.
SMALL = DiTConfig(dim=512, depth=8, num_heads=8)

# A model that trains in 1-2 hours on 2 CPU cores: 64x64 frames -> 4x conv autoencoder -> 16x16x8
# latents, patch 2 -> 64 tokens per frame (an 8x8 grid, one token per 8x8 pixels, as the earlier
# pixel-space run used). Patch 1 would be 256 tokens, 4x the cost. Width 256 (4 heads of 64) x 4
# layers: 9.7M parameters, 0.83 GFLOP per frame; a training step on 8 clips x 8 frames measured
# ~0.75-0.8 s with bf16 autocast (~1.3 s fp32), so about 4.5k steps an hour. Width 192 would take
# ~0.55 s. Meta-World actions are 4-dim (xyz delta + gripper); the window is 8 frames.
CPU = DiTConfig(in_channels=8, latent_size=16, patch_size=2, dim=256, depth=4, num_heads=4, action_dim=4, max_frames=8)

PRESETS: dict[str, DiTConfig] = {"paper": PAPER, "small": SMALL, "cpu": CPU}


def get_preset(name: str) -> DiTConfig:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown DiT preset {name!r}; expected one of {sorted(PRESETS)}") from None
