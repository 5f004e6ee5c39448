"""Attention as the CUDA kernels need it, checked on the CPU: calls split below the kernels' batch
limit give what one call gives, and cached rollout steps hand SDPA no boolean mask (which would rule
out the flash kernel) while computing what the explicit causal mask computes."""

from types import SimpleNamespace

import torch
import torch.nn.functional as F
from torch.nn.attention.bias import CausalBias

from wpe.model import dit
from wpe.model.diffusion import Diffusion
from wpe.model.dit import Attention, DiT, attention
from wpe.model.rope import rope_angles
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import WindowSampler

from ._helpers import TINY, inputs, randomize_zero_init


class SpySDPA:
    """Records the batch x heads and the mask of every SDPA call, then runs it."""

    def __init__(self, monkeypatch):
        self.calls: list[tuple[int, object]] = []
        # dit's own F only: torch's must stay, as the causal bias dispatches on it
        monkeypatch.setattr(dit, "F", SimpleNamespace(**{**vars(F), "scaled_dot_product_attention": self}))

    def __call__(self, q, k, v, attn_mask=None, **kw):
        self.calls.append((q.shape[0] * q.shape[1], attn_mask))
        return F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask, **kw)


def test_split_attention_equals_one_call(monkeypatch):
    g = torch.Generator().manual_seed(0)
    q, k, v = (torch.randn(37, 4, 5, 8, generator=g) for _ in range(3))
    whole = attention(q, k, v, None, causal=True)
    monkeypatch.setattr(dit, "SDPA_MAX_ROWS", 4 * 6)  # 6 sequences per call: 7 calls, the last of 1
    spy = SpySDPA(monkeypatch)
    split = attention(q, k, v, None, causal=True)
    assert [rows for rows, _ in spy.calls] == [24] * 6 + [4]
    torch.testing.assert_close(split, whole, rtol=0, atol=1e-6)


def test_no_sdpa_call_of_the_network_exceeds_the_limit_and_the_output_is_unchanged(monkeypatch):
    torch.manual_seed(0)
    model = randomize_zero_init(DiT(TINY)).eval()
    x, t, a = inputs(TINY, batch=3, frames=4)  # temporal attention: 3 x 16 tokens = 48 sequences of 4 heads
    with torch.no_grad():
        whole = model(x, t, a)
        monkeypatch.setattr(dit, "SDPA_MAX_ROWS", 40)
        spy = SpySDPA(monkeypatch)
        split = model(x, t, a)
    assert spy.calls and max(rows for rows, _ in spy.calls) <= 40
    torch.testing.assert_close(split, whole, rtol=0, atol=1e-5)


def test_cached_steps_pass_sdpa_no_boolean_mask_and_match_the_causal_mask():
    torch.manual_seed(0)
    attn = Attention(32, 4).eval()
    g = torch.Generator().manual_seed(1)
    x = torch.randn(6, 7, 32, generator=g)
    angles = rope_angles(torch.arange(7), 8)
    with torch.no_grad():
        full, _ = attn(x, angles, causal=True)  # all 7 positions at once: is_causal, top-left = exact here
        _, past = attn(x[:, :4], angles[:4], causal=True)
        for new in (1, 3):  # a rollout step's single frame (no mask); a pyramid step's several (the bias)
            pos = slice(4, 4 + new)
            out, _ = attn(x[:, pos], angles[pos], causal=True, past_kv=past)
            torch.testing.assert_close(out, full[:, pos], rtol=0, atol=1e-5)


def test_a_cached_rollout_hands_sdpa_no_tensor_mask(monkeypatch):
    torch.manual_seed(0)
    model = randomize_zero_init(DiT(TINY)).eval()
    g = torch.Generator().manual_seed(2)
    context = torch.randn(2, 3, TINY.in_channels, TINY.latent_size, TINY.latent_size, generator=g)
    actions = torch.randn(2, 3 + 3, TINY.action_dim, generator=g)
    spy = SpySDPA(monkeypatch)
    for horizon in (1, 2):
        sampler = WindowSampler(model, Diffusion(), SamplerConfig(context=3, horizon=horizon, precision="fp32"))
        sampler.generate(context, actions, generator=torch.Generator().manual_seed(3))
    masks = [m for _, m in spy.calls if m is not None]
    assert masks, "pyramid steps of several new frames need the lower-right causal bias"
    assert all(isinstance(m, CausalBias) for m in masks), "a boolean mask rules out the flash kernel"
