"""The latent cache: one file per (codec, dataset), shared by subsets and concatenations."""

from __future__ import annotations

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
