"""Frame codecs: uint8 frames (B, T, H, W, 3) <-> float latents (B, T, C, H/d, W/d).

All codecs share `FrameCodec`'s interface and save to a directory holding ``codec.json`` (type
and config) plus weights as safetensors; loading never unpickles. Work happens on the device of
the input tensor: move frames or latents to the codec's device first.
"""

from __future__ import annotations

import json
import math
from abc import ABC, abstractmethod
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from wpe.errors import WpeError
from wpe.io import atomic_path, write_json

CODEC_FILE = "codec.json"
WEIGHTS_FILE = "model.safetensors"


class CodecError(WpeError, ValueError):
    """A codec directory is missing, incomplete or of an unknown type."""


def frames_to_unit(frames: Tensor) -> Tensor:
    """uint8 (N, H, W, 3) -> float32 (N, 3, H, W) in [-1, 1]."""
    return frames.permute(0, 3, 1, 2).float() / 127.5 - 1.0


def unit_to_frames(x: Tensor) -> Tensor:
    """float (N, 3, H, W) in [-1, 1] -> uint8 (N, H, W, 3), clamped and rounded."""
    return ((x.float() + 1.0) * 127.5).round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)


class FrameCodec(nn.Module, ABC):
    """Common interface; subclasses implement `encode_unit` / `decode_unit` on (N, C, H, W)."""

    type_name: str
    downsample: int
    channels: int

    @abstractmethod
    def encode_unit(self, x: Tensor) -> Tensor:
        """Pixels (N, 3, H, W) in [-1, 1] -> latents (N, C, H/d, W/d)."""

    @abstractmethod
    def decode_unit(self, z: Tensor) -> Tensor:
        """Latents (N, C, h, w) -> pixels (N, 3, h*d, w*d), nominally in [-1, 1]."""

    def latent_shape(self, height: int, width: int) -> tuple[int, int, int]:
        d = self.downsample
        if height % d or width % d:
            raise ValueError(f"frame size {height}x{width} is not divisible by the codec's downsampling {d}")
        return self.channels, height // d, width // d

    @torch.no_grad()
    def encode(self, frames: Tensor | np.ndarray) -> Tensor:
        frames = torch.as_tensor(frames)
        if frames.dtype != torch.uint8 or frames.dim() != 5 or frames.shape[-1] != 3:
            raise ValueError(f"expected uint8 frames (B, T, H, W, 3), got {frames.dtype} {tuple(frames.shape)}")
        b, t, h, w, _ = frames.shape
        self.latent_shape(h, w)
        z = self.encode_unit(frames_to_unit(frames.reshape(b * t, h, w, 3)))
        return z.reshape(b, t, *z.shape[1:])

    @torch.no_grad()
    def decode(self, latents: Tensor) -> Tensor:
        b, t = latents.shape[:2]
        x = self.decode_unit(latents.reshape(b * t, *latents.shape[2:]))
        return unit_to_frames(x).reshape(b, t, *x.shape[2:], 3)

    def config_dict(self) -> dict:
        return {}

    def save(self, directory: str | Path) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        self.save_weights(directory)
        write_json(directory / CODEC_FILE, {"type": self.type_name, "config": self.config_dict()})

    def save_weights(self, directory: Path) -> None:
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        if state:
            with atomic_path(directory / WEIGHTS_FILE) as tmp:
                save_file(state, str(tmp))

    @classmethod
    def from_directory(cls, directory: Path, config: dict) -> FrameCodec:
        codec = cls(**config)
        if codec.state_dict():  # a codec with weights must not silently start from random ones
            weights = directory / WEIGHTS_FILE
            if not weights.is_file():
                raise CodecError(f"{weights}: codec weights missing")
            codec.load_state_dict(load_file(str(weights)))
        return codec


def load_codec(directory: str | Path) -> FrameCodec:
    """Load any codec saved with `FrameCodec.save`."""
    directory = Path(directory)
    try:
        meta = json.loads((directory / CODEC_FILE).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CodecError(f"{directory / CODEC_FILE}: not a codec directory ({e})") from e
    types = {c.type_name: c for c in (IdentityCodec, ConvAutoencoder, DiffusersVAE)}
    if meta.get("type") not in types:
        raise CodecError(
            f"{directory / CODEC_FILE}: unknown codec type {meta.get('type')!r}; expected one of {sorted(types)}"
        )
    return types[meta["type"]].from_directory(directory, meta.get("config", {}))


# --- (c) identity ----------------------------------------------------------------------------


class IdentityCodec(FrameCodec):
    """Pixel space: latents are the frames scaled to [-1, 1] (3 channels, no downsampling)."""

    type_name = "identity"
    downsample = 1
    channels = 3

    def encode_unit(self, x: Tensor) -> Tensor:
        return x

    def decode_unit(self, z: Tensor) -> Tensor:
        return z


# --- (a) convolutional autoencoder -----------------------------------------------------------


def group_norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(math.gcd(32, channels), channels)


class ResBlock(nn.Module):
    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.body = nn.Sequential(
            group_norm(in_ch),
            nn.SiLU(),
            nn.Conv2d(in_ch, out_ch, 3, padding=1),
            group_norm(out_ch),
            nn.SiLU(),
            nn.Conv2d(out_ch, out_ch, 3, padding=1),
        )
        self.skip = nn.Identity() if in_ch == out_ch else nn.Conv2d(in_ch, out_ch, 1)

    def forward(self, x: Tensor) -> Tensor:
        return self.skip(x) + self.body(x)


@dataclass(frozen=True)
class ConvAEConfig:
    downsample: int = 4  # a power of two: 4 or 8
    latent_channels: int = 8
    base_channels: int = 64  # channels at full resolution; doubled per downsampling, up to 4x


class ConvAutoencoder(FrameCodec):
    """Plain deterministic conv autoencoder: residual blocks, GroupNorm, stride-2 downsampling.

    Train it with `forward` (pixels in [-1, 1] -> reconstruction, unclamped so the loss keeps
    its gradient at the range ends; `decode` clamps). After training, `fit_latent_scale` sets the
    factor that gives the latents unit standard deviation, as diffusion expects.
    """

    type_name = "conv_autoencoder"

    def __init__(self, downsample: int = 4, latent_channels: int = 8, base_channels: int = 64) -> None:
        super().__init__()
        self.config = ConvAEConfig(downsample, latent_channels, base_channels)
        levels = int(math.log2(downsample))
        if 2**levels != downsample or levels < 1:
            raise ValueError(f"downsample must be a power of two >= 2, got {downsample}")
        self.downsample = downsample
        self.channels = latent_channels
        widths = [base_channels * min(2**i, 4) for i in range(levels + 1)]

        enc: list[nn.Module] = [nn.Conv2d(3, widths[0], 3, padding=1)]
        for i in range(levels):
            enc += [ResBlock(widths[i], widths[i]), nn.Conv2d(widths[i], widths[i + 1], 3, stride=2, padding=1)]
        enc += [
            ResBlock(widths[-1], widths[-1]),
            group_norm(widths[-1]),
            nn.SiLU(),
            nn.Conv2d(widths[-1], latent_channels, 3, padding=1),
        ]
        self.encoder = nn.Sequential(*enc)

        dec: list[nn.Module] = [nn.Conv2d(latent_channels, widths[-1], 3, padding=1), ResBlock(widths[-1], widths[-1])]
        for i in reversed(range(levels)):
            dec += [
                nn.Upsample(scale_factor=2, mode="nearest"),
                nn.Conv2d(widths[i + 1], widths[i], 3, padding=1),
                ResBlock(widths[i], widths[i]),
            ]
        dec += [group_norm(widths[0]), nn.SiLU(), nn.Conv2d(widths[0], 3, 3, padding=1)]
        self.decoder = nn.Sequential(*dec)

        self.register_buffer("latent_scale", torch.ones(()))

    def forward(self, x: Tensor) -> Tensor:
        return self.decoder(self.encoder(x))

    def encode_unit(self, x: Tensor) -> Tensor:
        return self.encoder(x) * self.latent_scale

    def decode_unit(self, z: Tensor) -> Tensor:
        return self.decoder(z / self.latent_scale).clamp(-1, 1)

    @torch.no_grad()
    def fit_latent_scale(self, frames: Tensor | np.ndarray) -> float:
        """Set ``latent_scale`` to 1 / std of the unscaled latents of ``frames`` (B, T, H, W, 3)."""
        self.latent_scale.fill_(1.0)
        scale = 1.0 / self.encode(frames).float().std().clamp(min=1e-8)
        self.latent_scale.copy_(scale)
        return float(scale)

    def config_dict(self) -> dict:
        return asdict(self.config)


# --- (b) diffusers AutoencoderKL -------------------------------------------------------------


class DiffusersVAE(FrameCodec):
    """A diffusers `AutoencoderKL` (e.g. the SD3 VAE the paper uses: 16 channels, 8x, scaling
    1.5305, shift 0.0609), normalised as diffusers pipelines do: z = (mean - shift) * scaling.

    Encodes to the posterior mean, so encoding is deterministic. ``shift`` False leaves the shift
    out, z = mean * scaling, as WorldGym's vae.py does (which also samples the posterior rather than
    taking its mean): models trained on its latents need it. Requires the optional ``diffusers``
    package.
    """

    type_name = "diffusers_vae"
    VAE_SUBDIR = "vae"

    def __init__(self, vae: nn.Module, shift: bool = True) -> None:
        super().__init__()
        self.vae = vae.eval().requires_grad_(False)
        cfg = vae.config
        self.downsample = 2 ** (len(cfg.block_out_channels) - 1)
        self.channels = cfg.latent_channels
        self.scaling_factor = float(cfg.scaling_factor)
        self.shift = shift
        self.shift_factor = float(cfg.shift_factor or 0.0) if shift else 0.0

    @classmethod
    def from_pretrained(cls, directory: str | Path, subfolder: str | None = None, shift: bool = True) -> DiffusersVAE:
        """Load a diffusers VAE directory (config.json + safetensors weights), offline, no pickle."""
        from diffusers import AutoencoderKL

        try:
            # Explicit low_cpu_mem_usage=False: its default asks for accelerate (not a dependency) and
            # warns on every load without it.
            vae = AutoencoderKL.from_pretrained(
                str(directory),
                subfolder=subfolder,
                use_safetensors=True,
                local_files_only=True,
                low_cpu_mem_usage=False,
            )
        except (OSError, ValueError) as e:  # no config.json, no safetensors weights, a bad config
            where = Path(directory) / (subfolder or "")
            raise CodecError(
                f"{where}: not a diffusers AutoencoderKL directory with safetensors weights ({e})"
            ) from None
        return cls(vae, shift=shift)

    @classmethod
    def from_directory(cls, directory: Path, config: dict) -> DiffusersVAE:
        return cls.from_pretrained(directory / cls.VAE_SUBDIR, shift=bool(config.get("shift", True)))

    def config_dict(self) -> dict:
        return {"shift": self.shift}

    def save_weights(self, directory: Path) -> None:
        self.vae.save_pretrained(str(directory / self.VAE_SUBDIR), safe_serialization=True)

    def encode_unit(self, x: Tensor) -> Tensor:
        z = self.vae.encode(x.to(self.vae.dtype)).latent_dist.mean
        return (z.float() - self.shift_factor) * self.scaling_factor

    def decode_unit(self, z: Tensor) -> Tensor:
        z = z / self.scaling_factor + self.shift_factor
        return self.vae.decode(z.to(self.vae.dtype)).sample.float().clamp(-1, 1)
