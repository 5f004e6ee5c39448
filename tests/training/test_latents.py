"""The latent cache: one file per (codec, dataset), shared by subsets and concatenations."""

from __future__ import annotations

import os
import shutil

import torch

from wpe.data import open_dataset
from wpe.data.dataset import ConcatDataset
from wpe.model.codecs import load_codec
from wpe.training.latents import encode_episodes


class CountingCodec:
    """The identity codec, counting the frames it encodes."""

    def __init__(self, codec):
        self.codec, self.frames = codec, 0

    def parameters(self):
        return self.codec.parameters()

    def encode(self, frames: torch.Tensor) -> torch.Tensor:
        self.frames += frames.shape[0] * frames.shape[1]
        return self.codec.encode(frames)


def test_subsets_and_concatenations_reuse_each_datasets_cache(grid_data, identity_codec, tmp_path):
    cache = tmp_path / "cache"
    ds = open_dataset(grid_data)
    ids = ds.episode_ids()
    codec = CountingCodec(load_codec(identity_codec))
    first, _ = encode_episodes(ds, ids[:2], codec, identity_codec, cache, progress=False)
    encoded = codec.frames
    assert encoded == sum(len(ds.load(i)) for i in ids[:2])
    # More episodes of the same dataset, read through a concatenation: only the new ones are encoded.
    both = ConcatDataset([ds, ds])
    latents, actions = encode_episodes(both, [f"1:{i}" for i in ids], codec, identity_codec, cache, progress=False)
    assert codec.frames - encoded == sum(len(ds.load(i)) for i in ids[2:])
    assert len(list(cache.glob("*.safetensors"))) == 1
    for a, b in zip(first, latents):
        assert torch.equal(a, b)
    assert [len(a) for a in actions] == [len(ds.load(i)) for i in ids]
    # Everything is cached now; re-encoding without the cache gives the same latents.
    before = codec.frames
    again, _ = encode_episodes(ds, ids, codec, identity_codec, cache, progress=False)
    assert codec.frames == before
    fresh, _ = encode_episodes(ds, ids, codec, identity_codec, None, progress=False)
    for a, b in zip(again, fresh):
        assert torch.equal(a, b)


def test_each_dataset_of_a_concatenation_has_its_own_cache_and_new_data_a_new_key(grid_data, identity_codec, tmp_path):
    other = tmp_path / "other"
    shutil.copytree(grid_data, other)
    cache = tmp_path / "cache"
    a, b = open_dataset(grid_data), open_dataset(other)
    ids = a.episode_ids()[:2]
    codec = CountingCodec(load_codec(identity_codec))
    both = ConcatDataset([a, b])
    latents, _ = encode_episodes(both, [f"0:{ids[0]}", f"1:{ids[1]}"], codec, identity_codec, cache, progress=False)
    assert len(list(cache.glob("*.safetensors"))) == 2
    # Each part's file holds that part's episode: read alone, neither is encoded again.
    codec.frames = 0
    alone_a, _ = encode_episodes(a, ids[:1], codec, identity_codec, cache, progress=False)
    alone_b, _ = encode_episodes(b, ids[1:], codec, identity_codec, cache, progress=False)
    assert codec.frames == 0
    assert torch.equal(alone_a[0], latents[0]) and torch.equal(alone_b[0], latents[1])
    # A re-collected dataset (a file rewritten) gets a new key: its episodes are encoded afresh.
    episode_file = next(p for p in sorted(other.rglob("*")) if p.is_file() and p.suffix == ".npz")
    episode_file.write_bytes(episode_file.read_bytes())
    os.utime(episode_file, ns=(1, 1))
    encode_episodes(open_dataset(other), ids[1:], codec, identity_codec, cache, progress=False)
    assert codec.frames > 0 and len(list(cache.glob("*.safetensors"))) == 3
