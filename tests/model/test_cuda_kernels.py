"""On a CUDA GPU (skipped without one): bf16 autocast reaches the network, attention split below
the kernels' batch limit runs and agrees, and cached rollout steps run on the flash kernel alone."""

import pytest
import torch
from torch.nn.attention import SDPBackend, sdpa_kernel

from wpe.model.dit import SDPA_MAX_ROWS, Attention, DiT, attention
from wpe.model.rope import rope_angles
from wpe.torch_utils import bf16_autocast, resolve_device

from ._helpers import TINY, inputs, randomize_zero_init

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


def test_bf16_autocast_runs_the_network_in_bf16_on_cuda():
    device = resolve_device("cuda")
    torch.manual_seed(0)
    model = randomize_zero_init(DiT(TINY)).to(device).eval()
    x, t, a = (v.to(device) for v in inputs(TINY))
    with torch.no_grad():
        fp32 = model(x, t, a)
        with bf16_autocast(device):
            bf16 = model(x, t, a)
    assert fp32.dtype == torch.float32 and bf16.dtype == torch.bfloat16  # autocast of the tensors' own device
    torch.testing.assert_close(bf16.float(), fp32, rtol=0.1, atol=0.05)


@pytest.mark.parametrize("causal", [True, False])
def test_attention_past_the_kernels_batch_limit_runs_and_agrees(causal):
    device = resolve_device("cuda")
    g = torch.Generator(device=device).manual_seed(0)
    n = SDPA_MAX_ROWS + 4_465  # 70,000 sequences of one head, as temporal attention at B = 256
    q, k, v = (torch.randn(n, 1, 8, 64, device=device, dtype=torch.bfloat16, generator=g) for _ in range(3))
    with sdpa_kernel([SDPBackend.FLASH_ATTENTION, SDPBackend.EFFICIENT_ATTENTION]):
        out = attention(q, k, v, None, causal)
    with sdpa_kernel(SDPBackend.MATH):
        for rows in (slice(0, 64), slice(n - 64, n)):
            ref = torch.nn.functional.scaled_dot_product_attention(q[rows], k[rows], v[rows], is_causal=causal)
            torch.testing.assert_close(out[rows], ref, rtol=0.02, atol=0.02)


def test_cached_rollout_steps_run_on_the_flash_kernel():
    device = resolve_device("cuda")
    torch.manual_seed(0)
    attn = Attention(128, 2).to(device).eval()
    x = torch.randn(32, 7, 128, device=device)
    angles = rope_angles(torch.arange(7, device=device), 64)
    with torch.no_grad(), bf16_autocast(device):
        full, _ = attn(x, angles, causal=True)
        _, past = attn(x[:, :4], angles[:4], causal=True)
        with sdpa_kernel(SDPBackend.FLASH_ATTENTION):  # a boolean mask would leave no kernel to run
            for new in (1, 3):
                out, _ = attn(x[:, 4 : 4 + new], angles[4 : 4 + new], causal=True, past_kv=past)
                torch.testing.assert_close(out.float(), full[:, 4 : 4 + new].float(), rtol=0.05, atol=0.05)
