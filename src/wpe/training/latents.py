"""Encode a dataset's frames once and cache the latents on disk, keyed by codec and data."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor
from tqdm import tqdm

from wpe.data.dataset import Dataset
from wpe.errors import DatasetError
from wpe.io import atomic_path
from wpe.model.codecs import FrameCodec

DEFAULT_CACHE = Path(os.environ.get("WPE_CACHE", Path.home() / ".cache" / "wpe")) / "latents"


def _cache_key(part: Dataset, codec_dir: Path) -> str:
    """Hash of every codec file and of one dataset's location, camera, and the size and
    modification time of every file in it: re-collected data or another codec gets a new key."""
    h = hashlib.sha256()
    for f in sorted(p for p in codec_dir.rglob("*") if p.is_file()):
        h.update(f.relative_to(codec_dir).as_posix().encode())
        h.update(f.read_bytes())
    h.update(part.info.camera.encode())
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

    The cache is one safetensors file per (codec, dataset) holding every episode of that dataset
    encoded so far, so runs on other subsets or concatenations of the same datasets reuse it;
    pass ``cache_dir=None`` to always re-encode. Encoding runs on the codec's device.
    """
    device = next(iter(codec.parameters()), torch.empty(0)).device
    # One key per dataset, computed before anything is read (keys hash every file's stat).
    paths = (
        {}
        if cache_dir is None
        else {id(part): Path(cache_dir) / f"{_cache_key(part, Path(codec_dir))}.safetensors" for part in dataset.parts}
    )
    files: dict[Path, dict[str, Tensor]] = {}  # cache file -> its episodes (inner ids)
    fresh: set[Path] = set()
    latents, actions = [], []
    for eid in tqdm(episode_ids, desc="encode", unit="ep", disable=not progress):
        ep = dataset.load(eid)
        actions.append(ep.actions)
        part, inner = dataset.locate(eid)
        path = paths.get(id(part))
        if path is not None:
            if path not in files:
                files[path] = load_file(str(path)) if path.is_file() else {}
            z = files[path].get(inner)
            if z is not None:
                if z.shape[0] != len(ep.actions):
                    raise DatasetError(
                        ep.path,
                        f"cached latents have {z.shape[0]} frames, the episode {len(ep.actions)}; delete {path}",
                        "frames",
                    )
                latents.append(z)
                continue
        frames = torch.from_numpy(ep.frames)
        z = torch.cat(
            [codec.encode(frames[i : i + chunk][None].to(device))[0].cpu() for i in range(0, len(frames), chunk)]
        ).to(torch.float16)
        latents.append(z)
        if path is not None:
            files[path][inner] = z.contiguous()
            fresh.add(path)
    # Every episode the file held, and the new ones. Two processes adding to one file at once:
    # the last write wins and the other's new episodes are encoded again next time (no corruption).
    for path in fresh:
        with atomic_path(path, suffix=".safetensors") as tmp:
            save_file(files[path], str(tmp))
    return latents, actions
