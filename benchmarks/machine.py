"""What a benchmark's results file records about the machine it ran on."""

from __future__ import annotations

import platform

import torch


def machine() -> dict[str, object]:
    """Platform, torch version and torch's thread count: what a figure from this run depends on."""
    return {"platform": platform.platform(), "torch": torch.__version__, "threads": torch.get_num_threads()}
