"""LPIPS (Zhang et al. 2018, v0.1, AlexNet trunk) from local weight files, without torchvision.

The network is the `lpips` package's ``LPIPS(net="alex")``: inputs scaled to [-1, 1] and
shifted/scaled per channel, ImageNet AlexNet conv features at relu1..relu5, each unit-normalised
over channels, squared differences weighted by learned 1x1 heads, averaged over space and
summed over the five layers.

Nothing is downloaded. Both files must already be in torch's hub checkpoint directory,
``$TORCH_HOME/hub/checkpoints`` (default ``~/.cache/torch/hub/checkpoints``):

    alexnet-owt-7be5be79.pth  torchvision's ImageNet AlexNet (https://download.pytorch.org/models/...)
    lpips-alex-v0.1.pth       the linear heads: lpips/weights/v0.1/alex.pth from the lpips package
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

from wpe.errors import WpeError

BACKBONE = "alexnet-owt-7be5be79.pth"
HEADS = "lpips-alex-v0.1.pth"
CHANNELS = (64, 192, 384, 256, 256)
TAPS = (1, 4, 7, 9, 11)  # indices of relu1..relu5 in AlexNet's `features`


class LpipsError(WpeError):
    """LPIPS weights are missing or do not fit the network."""


def weights_dir() -> Path:
    return Path(torch.hub.get_dir()) / "checkpoints"


class LPIPS(nn.Module):
    def __init__(self):
        super().__init__()
        # torchvision's AlexNet `features` up to relu5, same indices, so its state dict loads as is.
        self.features = nn.Sequential(
            nn.Conv2d(3, 64, 11, stride=4, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(64, 192, 5, padding=2), nn.ReLU(), nn.MaxPool2d(3, 2),
            nn.Conv2d(192, 384, 3, padding=1), nn.ReLU(),
            nn.Conv2d(384, 256, 3, padding=1), nn.ReLU(),
            nn.Conv2d(256, 256, 3, padding=1), nn.ReLU(),
        )  # fmt: skip
        self.heads = nn.ModuleList(nn.Conv2d(c, 1, 1, bias=False) for c in CHANNELS)
        self.register_buffer("shift", torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1))
        self.register_buffer("scale", torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1))

    def _features(self, x: Tensor) -> list[Tensor]:
        h = (2 * x - 1 - self.shift) / self.scale
        out = []
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in TAPS:
                out.append(h / (h.pow(2).sum(1, keepdim=True).sqrt() + 1e-10))
        return out

    def forward(self, x: Tensor, y: Tensor) -> Tensor:
        """Distances (N,) between image batches (N, 3, H, W) in [0, 1]."""
        pairs = zip(self.heads, self._features(x), self._features(y))
        return sum(head((fx - fy) ** 2).mean((2, 3)) for head, fx, fy in pairs).flatten()

    @classmethod
    def load(cls, directory: str | Path | None = None) -> LPIPS:
        """The network with the local weights in ``directory`` (default: `weights_dir`)."""
        d = weights_dir() if directory is None else Path(directory)
        missing = [d / n for n in (BACKBONE, HEADS) if not (d / n).is_file()]
        if missing:
            raise LpipsError(
                f"LPIPS needs local weights (nothing is downloaded); missing {', '.join(map(str, missing))}. Put "
                f"torchvision's ImageNet AlexNet ({BACKBONE}, https://download.pytorch.org/models/{BACKBONE}) and "
                f"the lpips package's linear heads (lpips/weights/v0.1/alex.pth, renamed {HEADS}) in {d}, or set "
                "TORCH_HOME to the directory above hub/checkpoints that holds them"
            )
        net = cls()
        alex = torch.load(d / BACKBONE, map_location="cpu", weights_only=True)
        heads = torch.load(d / HEADS, map_location="cpu", weights_only=True)
        try:
            net.features.load_state_dict({k.removeprefix("features."): v for k, v in alex.items()
                                          if k.startswith("features.")})  # fmt: skip
        except RuntimeError as exc:
            raise LpipsError(f"{d / BACKBONE}: not torchvision's AlexNet weights ({exc})") from None
        try:  # lpips stores each head as Sequential(Dropout, Conv2d): lin<i>.model.1.weight
            net.heads.load_state_dict({f"{i}.weight": heads[f"lin{i}.model.1.weight"] for i in range(len(CHANNELS))})
        except (KeyError, RuntimeError) as exc:
            raise LpipsError(f"{d / HEADS}: not lpips v0.1 AlexNet heads ({exc}); keys: {sorted(heads)}") from None
        return net.eval().requires_grad_(False)
