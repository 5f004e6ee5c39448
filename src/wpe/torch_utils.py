"""Torch helpers that several packages share, kept in one place so none imports another's private
names: the pixel-CNN stage and its augmentation, thread limits, bf16 autocast, device choice and
host-to-device copies."""

from __future__ import annotations

import contextlib
import functools
import os
import re
import warnings
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import nn

from wpe.errors import WpeError

DEVICE_CHOICES = "auto|cpu|cuda|cuda:N"
DEVICE_HELP = (
    "torch device: auto (the local rank's GPU when CUDA is present, else the CPU), cpu, cuda (the local "
    "rank's GPU: LOCAL_RANK under torchrun, else 0) or cuda:N"
)
_DEVICE = re.compile(r"auto|cpu|cuda(:\d+)?")


def conv_stage(cin: int, cout: int, patch: bool = False) -> nn.Module:
    """One stage of the small pixel CNNs (success classifier, BC policy): a conv that halves the
    resolution (or, with ``patch``, a 4x4 patchify stem), GroupNorm and SiLU. GroupNorm rather
    than BatchNorm, so batches of one task or of one frame behave as in training."""
    conv = nn.Conv2d(cin, cout, 4, stride=4) if patch else nn.Conv2d(cin, cout, 3, stride=2, padding=1)
    return nn.Sequential(conv, nn.GroupNorm(8, cout), nn.SiLU())


def random_shift(frames: torch.Tensor, pad: int, gen: torch.Generator) -> torch.Tensor:
    """Random-shift augmentation of the small CNNs' inputs (B, K, C, H, W): each sample moves by up
    to ``pad`` pixels (replicate padding, then a random crop), all K frames of a sample together so
    their differences stay meaningful. Float output."""
    if pad == 0:
        return frames.float()
    b, k, c, h, w = frames.shape
    x = F.pad(frames.float().flatten(1, 2), (pad,) * 4, mode="replicate")
    dy, dx = torch.randint(0, 2 * pad + 1, (2, b), generator=gen).tolist()
    return torch.stack([x[i, :, y : y + h, z : z + w] for i, (y, z) in enumerate(zip(dy, dx))]).view(b, k, c, h, w)


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """Run the block with ``n`` torch threads (0/None: leave torch's choice), then restore the count.
    Small CPU nets train faster on one thread than on several competing for busy cores."""
    old = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(old)


BF16_EMULATED = (
    "bf16 on this CPU ({capability}) has no native support, so torch emulates it: several times slower "
    "than fp32 here (on an AVX2-only host, rollouts of the shipped world model ran 5.9x slower: "
    "benchmarks/precision_host.py). fp32 runs faster (--precision fp32 for rollouts and training; a policy "
    "or classifier trained with --bf16 runs in bf16), but rounds differently: its results can differ from "
    "a bf16 run's."
)


@functools.cache
def native_cpu_bf16() -> bool | None:
    """Whether this CPU has oneDNN's bf16 kernels (AVX512 or AMX), None where torch cannot say. Without
    them bf16 matmuls and convolutions fall back to emulation (on an AVX2-only host, 512^3 matmuls ran at
    1.2 GFLOP/s in bf16 against 186 in fp32)."""
    probe = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None)  # what torch's own tests ask
    try:
        return None if probe is None else bool(probe())
    except RuntimeError:
        return None


PRECISIONS = ("bf16", "fp32")  # what a network runs in
PRECISION_CHOICES = ("auto", *PRECISIONS)  # what a user may ask for (`resolve_precision`)


def resolve_precision(name: str, device: torch.device | str) -> str:
    """``bf16`` or ``fp32`` from ``name`` (``auto``: bf16 except on a CPU without native bf16)."""
    if name not in PRECISION_CHOICES:
        raise ValueError(f"precision must be 'auto', 'bf16' or 'fp32', got {name!r}")
    if name != "auto":
        return name
    return "fp32" if torch.device(device).type == "cpu" and native_cpu_bf16() is False else "bf16"


@functools.cache
def _warn_if_bf16_emulated() -> None:
    if native_cpu_bf16() is False:
        warnings.warn(
            BF16_EMULATED.format(capability=torch.backends.cpu.get_cpu_capability()), RuntimeWarning, stacklevel=3
        )


def bf16_autocast(device: torch.device | str, enabled: bool = True) -> torch.autocast:
    """bf16 autocast for the device the tensors live on: autocast only affects ops of its own
    device type, so one hard-coded to "cpu" would silently run a CUDA model in fp32. On a CPU without
    native bf16 the first use in a process warns (`BF16_EMULATED`)."""
    kind = torch.device(device).type
    if enabled and kind == "cpu":
        _warn_if_bf16_emulated()
    return torch.autocast(kind, dtype=torch.bfloat16, enabled=enabled)


def resolve_device(name: str | torch.device | None = "auto") -> torch.device:
    """The device every command runs on, from ``--device`` (`DEVICE_CHOICES`; None is auto).

    auto is the local rank's GPU when CUDA is present, else the CPU; a bare "cuda" is the local
    rank's GPU too (LOCAL_RANK, which torchrun sets, else 0), so the processes of a torchrun job
    spread over the node's GPUs rather than all landing on cuda:0. Choosing a CUDA device also
    lets fp32 matmuls and convolutions use TF32, as PyTorch's own default did before 1.12: bf16
    training and sampling are unaffected, fp32 gets Ampere's tensor cores at ~1e-3 relative error.
    """
    if isinstance(name, torch.device):
        name = str(name)
    name = (name or "auto").strip().lower()
    if not _DEVICE.fullmatch(name):
        raise WpeError(f"--device {name!r}: expected {DEVICE_CHOICES}")
    if name == "cpu" or (name == "auto" and not torch.cuda.is_available()):
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise WpeError(f"--device {name}: CUDA is not available here (torch {torch.__version__}); use cpu or auto")
    index = int(name[5:]) if name.startswith("cuda:") else int(os.environ.get("LOCAL_RANK", "0"))
    count = torch.cuda.device_count()
    if index >= count:
        where = f"cuda:{index}" if name.startswith("cuda:") else f"LOCAL_RANK {index} (--device {name})"
        raise WpeError(f"{where}: this machine has {count} GPU(s); run at most {count} processes per node")
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    return torch.device("cuda", index)


def to_device(x: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``x`` on ``device``. To a GPU through pinned memory without blocking, so the copy overlaps
    the work already queued instead of waiting for it (the stream orders later kernels after it)."""
    if device.type != "cuda" or x.device.type != "cpu":
        return x.to(device)
    return x.pin_memory().to(device, non_blocking=True)
