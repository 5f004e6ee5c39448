"""`KVCache`: the temporal keys and values of a run of frames, one entry per temporal layer.

Temporal attention runs one sequence per (batch element, spatial token), so each layer's keys
and values are (batch * tokens, heads, frames, head_dim), batch-major. The cache knows its
tokens per frame, so selecting or joining rollouts never has to infer it, and it owns the one
operation that needs the network's rotary internals: moving cached keys to other temporal
positions (rotary embeddings see only position differences, so a key rotated for position p
is unrotated at p and rotated again for its new place q).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from wpe.model.rope import apply_rope, rope_angles

KV = tuple[Tensor, Tensor]  # keys, values: (batch * tokens, heads, frames, head_dim)


@dataclass(frozen=True)
class KVCache:
    layers: tuple[KV, ...]
    tokens: int  # tokens per frame: the rows of one batch element

    def __len__(self) -> int:
        return len(self.layers)

    def __getitem__(self, layer: int) -> KV:
        return self.layers[layer]

    def __iter__(self) -> Iterator[KV]:
        return iter(self.layers)

    @property
    def frames(self) -> int:
        return self.layers[0][0].shape[2]

    @property
    def batch(self) -> int:
        return self.layers[0][0].shape[0] // self.tokens

    def _map(self, fn) -> KVCache:
        return KVCache(tuple(fn(k, v) for k, v in self.layers), self.tokens)

    def frame_range(self, start: int, stop: int) -> KVCache:
        """Frames [start, stop) (views, no copy)."""
        return self._map(lambda k, v: (k[:, :, start:stop], v[:, :, start:stop]))

    def batch_range(self, start: int, stop: int) -> KVCache:
        """Batch elements [start, stop) (views, no copy)."""
        rows = slice(start * self.tokens, stop * self.tokens)
        return self._map(lambda k, v: (k[rows], v[rows]))

    def repeat_batch(self, times: int) -> KVCache:
        """The batch ``times`` over, one copy after another (e.g. both halves of a guided batch)."""
        return self._map(lambda k, v: (torch.cat([k] * times), torch.cat([v] * times)))

    def clone(self) -> KVCache:
        """A copy that does not pin the (larger) tensors this cache may be a view of."""
        return self._map(lambda k, v: (k.clone(), v.clone()))

    def then(self, later: KVCache, keep: int) -> KVCache:
        """These frames followed by ``later``'s, keeping the last ``keep`` (a copy)."""
        return KVCache(
            tuple(
                (torch.cat([k, lk], 2)[:, :, -keep:], torch.cat([v, lv], 2)[:, :, -keep:])
                for (k, v), (lk, lv) in zip(self.layers, later.layers)
            ),
            self.tokens,
        )

    @staticmethod
    def join(caches: Sequence[KVCache]) -> KVCache:
        """Caches of the same frames for different batch elements, as one batch."""
        layers = zip(*(c.layers for c in caches))
        return KVCache(
            tuple((torch.cat([k for k, _ in kvs]), torch.cat([v for _, v in kvs])) for kvs in layers), caches[0].tokens
        )

    def positioned(self, start: int, sign: int) -> KVCache:
        """Keys rotated by ``sign`` x their temporal positions start, start+1, ... (values unchanged):
        sign -1 takes keys out of the window they were computed in, +1 puts them into a new one.
        In fp32: bf16 keys would pick up rounding error on each rotation."""

        def rotate(k: Tensor, v: Tensor) -> KV:
            angles = rope_angles(torch.arange(start, start + k.shape[2], device=k.device), k.shape[-1])
            return apply_rope(k.float(), sign * angles).to(k.dtype), v

        return self._map(rotate)
