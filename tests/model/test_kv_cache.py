"""KVCache: the network's temporal keys/values, sliced and joined per rollout without guessing layouts."""

import torch

from wpe.model.dit import DiT
from wpe.model.kv_cache import KVCache

from ._helpers import TINY, inputs, randomize_zero_init


def _cache(model: DiT, x, t, a) -> KVCache:
    with torch.no_grad():
        return model.forward_with_cache(x, t, a)[1]


def test_the_network_returns_a_cache_that_knows_its_tokens_and_batch():
    torch.manual_seed(0)
    model = randomize_zero_init(DiT(TINY)).eval()
    x, t, a = inputs(TINY, batch=3, frames=4)
    cache = _cache(model, x, t, a)
    tokens = (TINY.latent_size // TINY.patch_size) ** 2
    assert len(cache) == TINY.depth and cache.tokens == tokens and cache.batch == 3 and cache.frames == 4
    # A batch element's rows are exactly what the network computes for that element alone.
    alone = _cache(model, x[1:2], t[1:2], a[1:2])
    for (k, v), (k1, v1) in zip(cache.batch_range(1, 2), alone):
        torch.testing.assert_close(k, k1, rtol=0, atol=1e-5)
        torch.testing.assert_close(v, v1, rtol=0, atol=1e-5)
    # Joining the pieces gives the batch back; repeating doubles it.
    parts = [cache.batch_range(i, i + 1) for i in range(3)]
    for (k, v), (kj, vj) in zip(cache, KVCache.join(parts)):
        assert torch.equal(k, kj) and torch.equal(v, vj)
    assert cache.repeat_batch(2).batch == 6


def test_frames_are_sliced_and_appended_keeping_the_newest():
    k = torch.arange(2 * 1 * 5 * 2, dtype=torch.float32).view(2, 1, 5, 2)
    cache = KVCache(((k, -k),), tokens=1)
    first, last = cache.frame_range(0, 3), cache.frame_range(3, 5)
    assert first.frames == 3 and last.frames == 2
    joined = first.then(last, keep=4)
    assert joined.frames == 4 and torch.equal(joined[0][0], k[:, :, 1:]) and torch.equal(joined[0][1], -k[:, :, 1:])
    copy = cache.clone()
    assert torch.equal(copy[0][0], k) and copy[0][0].data_ptr() != k.data_ptr()
