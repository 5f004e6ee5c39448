"""Latent video Diffusion Transformer with per-frame noise levels and action conditioning.

The layout follows DiT (Peebles & Xie 2023) factorised over space and time, as in the WorldGym
world model: each layer is a spatial DiT block (attention among the tokens of one frame) followed
by a temporal DiT block (causal attention across frames at one spatial location). Every frame
carries its own diffusion timestep (diffusion forcing) and action; both enter only through the
per-frame adaLN-Zero modulation. The network predicts v (Salimans & Ho 2022).

The (normalised) action vector is embedded as the config's ``action_encoding`` says: a linear map
of its values, a learned vector per quantisation bin of each dim, or learned vectors for the
characters of each dim's value written out in decimal (`action_embedding`).

Temporal attention is causal, so a frame's keys and values depend only on itself and earlier
frames: a rollout can compute context frames once, keep their per-layer temporal k/v (`KV`), and
run only the new frames with `forward_with_cache(..., past_kv=...)` (a `KVCache`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.attention.bias import CausalBias, causal_lower_right

from wpe.model.kv_cache import KV, KVCache
from wpe.model.presets import DiTConfig
from wpe.model.rope import apply_rope, rope_2d, rope_angles

# --- building blocks -------------------------------------------------------------------------

# Most (batch x heads) one SDPA call gets. CUDA's flash and memory-efficient kernels put the batch
# (and heads) on grid dimensions capped at 65,535 blocks, and some torch versions fail above that
# ("invalid configuration argument") instead of falling back: temporal attention has one sequence
# per (rollout, token), so B x tokens per frame reaches it at B = 256 at the paper preset.
SDPA_MAX_ROWS = 65_535


def attention(q: Tensor, k: Tensor, v: Tensor, mask: CausalBias | None, causal: bool) -> Tensor:
    """SDPA over (N, heads, L, head_dim), in consecutive runs of at most `SDPA_MAX_ROWS` // heads
    sequences: sequences are independent, so the split changes nothing but the kernel's grid."""
    rows = max(1, SDPA_MAX_ROWS // q.shape[1])
    if q.shape[0] <= rows:
        return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=causal)
    return torch.cat(
        [
            F.scaled_dot_product_attention(q[i : i + rows], k[i : i + rows], v[i : i + rows], mask, is_causal=causal)
            for i in range(0, q.shape[0], rows)
        ]
    )


class Attention(nn.Module):
    """Multi-head self-attention over sequences (N, L, D), with rotary embeddings.

    ``past_kv`` holds keys (already rotated) and values of P earlier positions; the L new
    positions then sit at P..P+L-1 and attend to all P+L keys (causally if ``causal``).
    Returns the output and the keys/values of all P+L positions.
    """

    def __init__(self, dim: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=False)  # no bias, as in WorldGym (part of the 609M)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: Tensor, angles: Tensor, causal: bool, past_kv: KV | None = None) -> tuple[Tensor, KV]:
        n, length, dim = x.shape
        q, k, v = self.qkv(x).view(n, length, 3, self.num_heads, -1).permute(2, 0, 3, 1, 4)
        q, k = apply_rope(q, angles), apply_rope(k, angles)
        mask = None
        if past_kv is not None:
            past = past_kv[0].shape[2]
            k, v = torch.cat([past_kv[0], k], dim=2), torch.cat([past_kv[1], v], dim=2)
            # SDPA's is_causal aligns top-left, wrong when queries start at `past`. A lower-right
            # causal bias rather than a boolean mask, which would rule out the flash kernel (on the
            # CPU it is that mask); one query (a rollout step's single new frame) sees every key.
            if causal and length > 1:
                mask = causal_lower_right(length, past + length)
            causal = False
        out = attention(q, k, v, mask, causal)
        return self.proj(out.transpose(1, 2).reshape(n, length, dim)), (k, v)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale) + shift


class DiTBlock(nn.Module):
    """adaLN-Zero transformer block on x (B, T, N, D), attending over space or (causally) time.

    The modulation comes from the per-frame conditioning c (B, T, D) and is shared by the N
    tokens of a frame, so its cost is per frame, not per token.
    """

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, temporal: bool) -> None:
        super().__init__()
        self.temporal = temporal
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(dim, num_heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x: Tensor, c: Tensor, angles: Tensor, past_kv: KV | None = None) -> tuple[Tensor, KV]:
        b, t, n, d = x.shape
        shift1, scale1, gate1, shift2, scale2, gate2 = self.adaLN_modulation(c).unsqueeze(2).chunk(6, dim=-1)
        h = modulate(self.norm1(x), shift1, scale1)
        if self.temporal:  # one sequence per spatial location, across frames
            h, kv = self.attn(h.transpose(1, 2).reshape(b * n, t, d), angles, causal=True, past_kv=past_kv)
            h = h.view(b, n, t, d).transpose(1, 2)
        else:  # one sequence per frame
            h, kv = self.attn(h.reshape(b * t, n, d), angles, causal=False)
            h = h.view(b, t, n, d)
        x = x + gate1 * h
        x = x + gate2 * self.mlp(modulate(self.norm2(x), shift2, scale2))
        return x, kv


class FinalLayer(nn.Module):
    """adaLN (shift, scale) then a linear map from tokens to patches of the v-prediction."""

    def __init__(self, dim: int, patch_size: int, out_channels: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(dim, patch_size * patch_size * out_channels)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        shift, scale = self.adaLN_modulation(c).unsqueeze(2).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


def timestep_embedding(t: Tensor, dim: int = 256, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal embedding (..., dim) of integer timesteps t (...), as in DiT / GLIDE."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[..., None] * freqs
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


# --- action embeddings -----------------------------------------------------------------------

DIGIT_VOCAB = "+-.0123456789"  # the characters of a signed decimal value


class BinnedActionEmbedding(nn.Module):
    """Each action dim clipped to [-r, r] and quantised to K equal bins; a learned vector per
    (dim, bin), summed over the dims."""

    def __init__(self, action_dim: int, dim: int, bins: int, value_range: float) -> None:
        super().__init__()
        self.bins, self.value_range = bins, value_range
        self.table = nn.Embedding(action_dim * bins, dim)

    def tokens(self, actions: Tensor) -> Tensor:
        """Bin index (..., A) of each dim, in [0, K)."""
        r = self.value_range
        unit = (actions.float().clamp(-r, r) + r) / (2 * r)
        return (unit * self.bins).long().clamp(max=self.bins - 1)

    def forward(self, actions: Tensor) -> Tensor:
        offsets = torch.arange(actions.shape[-1], device=actions.device) * self.bins
        return self.table(self.tokens(actions) + offsets).sum(-2)


class DigitActionEmbedding(nn.Module):
    """Each action dim clipped to [-r, r], rounded to d decimals and written as a fixed-width
    signed string ("+1.25", "-0.03" for r = 3, d = 2); a learned vector per (character, position
    in the string, dim), summed over positions and dims. A stand-in for embedding the action as text."""

    def __init__(self, action_dim: int, dim: int, value_range: float, decimals: int) -> None:
        super().__init__()
        self.value_range, self.decimals = value_range, decimals
        self.int_digits = len(str(round(value_range * 10**decimals) // 10**decimals))
        self.length = 1 + self.int_digits + (1 + decimals if decimals else 0)  # sign, digits, point, decimals
        self.table = nn.Embedding(action_dim * self.length * len(DIGIT_VOCAB), dim)

    def tokens(self, actions: Tensor) -> Tensor:
        """Character indices into `DIGIT_VOCAB` (..., A, length) of each dim's string."""
        fixed = torch.round(actions.float().clamp(-self.value_range, self.value_range) * 10**self.decimals).long()
        n = self.int_digits + self.decimals
        powers = 10 ** torch.arange(n - 1, -1, -1, device=actions.device)
        digits = fixed.abs()[..., None] // powers % 10 + DIGIT_VOCAB.index("0")
        sign = torch.where(fixed < 0, DIGIT_VOCAB.index("-"), DIGIT_VOCAB.index("+"))[..., None]
        parts = [sign, digits[..., : self.int_digits]]
        if self.decimals:
            parts += [torch.full_like(sign, DIGIT_VOCAB.index(".")), digits[..., self.int_digits :]]
        return torch.cat(parts, dim=-1)

    def forward(self, actions: Tensor) -> Tensor:
        a, vocab = actions.shape[-1], len(DIGIT_VOCAB)
        offsets = torch.arange(a * self.length, device=actions.device).view(a, self.length) * vocab
        return self.table(self.tokens(actions) + offsets).sum((-3, -2))


def action_embedding(c: DiTConfig) -> nn.Module:
    """The module mapping normalised actions (..., A) to conditioning (..., D) for ``c.action_encoding``."""
    if c.action_encoding == "bins":
        return BinnedActionEmbedding(c.action_dim, c.dim, c.action_bins, c.action_range)
    if c.action_encoding == "digits":
        return DigitActionEmbedding(c.action_dim, c.dim, c.action_range, c.action_decimals)
    return nn.Linear(c.action_dim, c.dim)  # "linear": state-dict keys action_embed.weight / .bias


# --- the model -------------------------------------------------------------------------------


class DiT(nn.Module):
    """v-prediction network: latents (B, T, C, H, W), timesteps (B, T), actions (B, T, A)."""

    frequency_dim = 256

    def __init__(self, config: DiTConfig) -> None:
        super().__init__()
        self.config = config
        c = config
        self.patch_embed = nn.Conv2d(c.in_channels, c.dim, kernel_size=c.patch_size, stride=c.patch_size)
        self.timestep_mlp = nn.Sequential(nn.Linear(self.frequency_dim, c.dim), nn.SiLU(), nn.Linear(c.dim, c.dim))
        self.action_embed = action_embedding(c)
        blocks = []
        for _ in range(c.depth):  # one paper "layer" = spatial block + temporal block
            blocks.append(DiTBlock(c.dim, c.num_heads, c.mlp_ratio, temporal=False))
            blocks.append(DiTBlock(c.dim, c.num_heads, c.mlp_ratio, temporal=True))
        self.blocks = nn.ModuleList(blocks)
        self.final_layer = FinalLayer(c.dim, c.patch_size, c.in_channels)
        self.initialize_weights()

    def initialize_weights(self) -> None:
        """DiT's initialisation: xavier linears, N(0, 0.02) embedding tables (as DiT's label
        embedding), and zeros wherever adaLN-Zero needs them."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.Embedding):
                nn.init.normal_(module.weight, std=0.02)
        w = self.patch_embed.weight
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.patch_embed.bias)
        nn.init.normal_(self.timestep_mlp[0].weight, std=0.02)
        nn.init.normal_(self.timestep_mlp[2].weight, std=0.02)
        # Zero modulation makes every block the identity and the output zero at the start.
        for block in self.blocks:
            nn.init.zeros_(block.adaLN_modulation[-1].weight)
            nn.init.zeros_(block.adaLN_modulation[-1].bias)
        for layer in (self.final_layer.adaLN_modulation[-1], self.final_layer.linear):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def condition(self, t: Tensor, actions: Tensor, action_mask: Tensor | None = None) -> Tensor:
        """Per-frame conditioning (B, T, D): timestep MLP plus the embedding of the action.

        ``action_mask`` (B, T) bool, False where a frame's action is withheld: the "no action"
        input that action dropout trains and action guidance contrasts with, a zero embedding or
        the embedding of the config's ``null_action``.
        """
        null = self.config.null_action
        if action_mask is not None and null is not None:
            actions = torch.where(action_mask[..., None], actions, actions.new_tensor(null))
        a = self.action_embed(actions)
        if action_mask is not None and null is None:
            a = a * action_mask[..., None].to(a.dtype)
        return self.timestep_mlp(timestep_embedding(t, self.frequency_dim)) + a

    def forward(self, x: Tensor, t: Tensor, actions: Tensor, action_mask: Tensor | None = None) -> Tensor:
        return self.forward_with_cache(x, t, actions, action_mask=action_mask)[0]

    def forward_with_cache(
        self, x: Tensor, t: Tensor, actions: Tensor, past_kv: KVCache | None = None, action_mask: Tensor | None = None
    ) -> tuple[Tensor, KVCache]:
        """v-prediction for T new frames that follow the P frames cached in ``past_kv``
        (``action_mask``: see `condition`).

        ``past_kv`` (one entry per temporal block, as returned by an earlier call) lets the new
        frames attend to earlier frames without recomputing them; the new frames get temporal
        positions P..P+T-1. Returns the prediction and the temporal k/v of all P+T frames.
        Because rotary embeddings only see position differences, keys cached at absolute positions
        stay valid as positions grow; dropping old entries to slide a window is an approximation
        (the kept frames' k/v were computed while attending to the dropped ones).
        """
        b, frames, ch, height, width = x.shape
        p = self.config.patch_size
        gh, gw = height // p, width // p
        tokens = self.patch_embed(x.reshape(b * frames, ch, height, width))  # (B*T, D, gh, gw)
        tokens = tokens.flatten(2).transpose(1, 2).reshape(b, frames, gh * gw, -1)
        c = self.condition(t, actions, action_mask)

        head_dim = self.config.head_dim
        spatial_angles = rope_2d(gh, gw, head_dim, x.device, self.config.spatial_rope)
        past = 0 if past_kv is None else past_kv.frames
        temporal_angles = rope_angles(torch.arange(past, past + frames, device=x.device), head_dim)

        new_kv: list[KV] = []
        for block in self.blocks:
            if block.temporal:
                layer_past = None if past_kv is None else past_kv[len(new_kv)]
                tokens, kv = block(tokens, c, temporal_angles, layer_past)
                new_kv.append(kv)
            else:
                tokens, _ = block(tokens, c, spatial_angles)

        out = self.final_layer(tokens, c)  # (B, T, gh*gw, p*p*C)
        out = out.view(b, frames, gh, gw, ch, p, p).permute(0, 1, 4, 2, 5, 3, 6)
        return out.reshape(b, frames, ch, height, width), KVCache(tuple(new_kv), gh * gw)
