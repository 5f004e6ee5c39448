"""Encode a dataset's frames once and cache the latents on disk, keyed by codec and data."""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor
from tqdm import tqdm

from wpe.data.dataset import Dataset
from wpe.io import atomic_path
from wpe.errors import DatasetError
from wpe.model.codecs import FrameCodec

DEFAULT_CACHE = Path(os.environ.get("WPE_CACHE", Path.home() / ".cache" / "wpe")) / "latents"


def _cache_key(dataset: Dataset, codec_dir: Path, episode_ids: list[str]) -> str:
    """Hash of every codec file, the dataset's location, camera and episode records, and the
    size and modification time of every dataset file: re-collected data gets a new key."""
    h = hashlib.sha256()
    for f in sorted(p for p in codec_dir.rglob("*") if p.is_file()):
        h.update(f.relative_to(codec_dir).as_posix().encode())
        h.update(f.read_bytes())
    h.update(dataset.info.camera.encode())
    wanted = set(episode_ids)
    h.update(json.dumps([r.__dict__ for r in dataset.records() if r.episode_id in wanted]).encode())
    for part in dataset.parts:  # every dataset of a concatenation
        root = part.path
        h.update(str(root.resolve()).encode())
        files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
        for f in files:
            st = f.stat()
            h.update(f"{f.relative_to(root) if f != root else f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:24]


@torch.no_grad()
def encode_episodes(
    dataset: Dataset,
    episode_ids: list[str],
    codec: FrameCodec,
    codec_dir: str | Path,
    cache_dir: str | Path | None = DEFAULT_CACHE,
    chunk: int = 64,
    progress: bool = True,
) -> tuple[list[Tensor], list[np.ndarray]]:
    """Latents (T, C, h, w) float16 and raw actions (T, A) of each episode, in order.

    The cache is one safetensors file per (codec files, dataset files, episode list); pass
    ``cache_dir=None`` to always re-encode. Encoding runs on the codec's device.
    """
    device = next(iter(codec.parameters()), torch.empty(0)).device
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{_cache_key(dataset, Path(codec_dir), episode_ids)}.safetensors"
    cached = load_file(str(path)) if path is not None and path.is_file() else {}
    latents, actions = [], []
    for eid in tqdm(episode_ids, desc="encode", unit="ep", disable=not progress):
        ep = dataset.load(eid)
        actions.append(ep.actions)
        if eid in cached:
            if cached[eid].shape[0] != len(ep.actions):
                raise DatasetError(ep.path, f"cached latents have {cached[eid].shape[0]} frames, the episode "
                                   f"{len(ep.actions)}; delete {path}", "frames")
            latents.append(cached[eid])
            continue
        frames = torch.from_numpy(ep.frames)
        z = torch.cat([codec.encode(frames[i : i + chunk][None].to(device))[0].cpu()
                       for i in range(0, len(frames), chunk)])
        latents.append(z.to(torch.float16))
    if path is not None and len(cached) != len(episode_ids):
        with atomic_path(path, suffix=".safetensors") as tmp:
            save_file({eid: z.contiguous() for eid, z in zip(episode_ids, latents)}, str(tmp))
    return latents, actions
