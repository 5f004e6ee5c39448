import torch

from wpe.model.diffusion import Diffusion
from wpe.model.dit import Attention, DiT
from wpe.model.rope import rope_angles

from ._helpers import TINY, inputs, randomize_zero_init


def test_output_shape_and_zero_init():
    torch.manual_seed(0)
    model = DiT(TINY)
    x, t, a = inputs(TINY)
    v = model(x, t, a)
    assert v.shape == x.shape
    assert torch.count_nonzero(v) == 0

    diffusion = Diffusion()
    noise = torch.randn_like(x)
    loss = diffusion.training_loss(lambda xt, tt: model(xt, tt, a), x, t=t, noise=noise)
    target = diffusion.v_target(x, t, noise)
    torch.testing.assert_close(loss, target.pow(2).mean())


def test_causal_in_time():
    torch.manual_seed(0)
    model = randomize_zero_init(DiT(TINY)).eval()
    x, t, a = inputs(TINY, frames=5)
    k = 2
    x2, t2, a2 = x.clone(), t.clone(), a.clone()
    x2[:, k + 1 :] += torch.randn_like(x2[:, k + 1 :])
    t2[:, k + 1 :] = 999 - t2[:, k + 1 :]
    a2[:, k + 1 :] += 1.0
    with torch.no_grad():
        v, v2 = model(x, t, a), model(x2, t2, a2)
    torch.testing.assert_close(v[:, : k + 1], v2[:, : k + 1], rtol=0, atol=1e-6)
    assert (v[:, k + 1 :] - v2[:, k + 1 :]).abs().max() > 1e-3


def test_actions_reach_the_output():
    torch.manual_seed(0)
    model = DiT(TINY).eval()
    x, t, a = inputs(TINY)
    with torch.no_grad():
        assert torch.equal(model(x, t, a), model(x, t, a + 1.0))  # zero init: nothing reaches it
        randomize_zero_init(model)
        v, v_other = model(x, t, a), model(x, t, a + 1.0)
    assert (v - v_other).abs().mean() > 1e-3


def test_a_withheld_action_does_not_reach_its_frame():
    torch.manual_seed(0)
    model = DiT(TINY).eval()
    randomize_zero_init(model)
    x, t, a = inputs(TINY)
    other = a.clone()
    other[:, -1] += 1.0  # only the last frame's action differs
    keep = torch.ones(a.shape[:2], dtype=torch.bool)
    keep[:, -1] = False
    with torch.no_grad():
        torch.testing.assert_close(model(x, t, a, keep), model(x, t, other, keep))
        assert (model(x, t, a) - model(x, t, other))[:, -1].abs().mean() > 1e-3
        # withholding changes only that frame and later ones (causal in time)
        torch.testing.assert_close(model(x, t, a, keep)[:, :-1], model(x, t, a)[:, :-1])


def test_temporal_attention_with_cached_kv_matches_full_pass():
    torch.manual_seed(0)
    attn = Attention(dim=64, num_heads=4).eval()
    frames, k = 7, 3
    x = torch.randn(10, frames, 64)
    angles = rope_angles(torch.arange(frames), 16)
    with torch.no_grad():
        full, (keys, values) = attn(x, angles, causal=True)
        first, past = attn(x[:, :k], angles[:k], causal=True)
        rest, (keys2, values2) = attn(x[:, k:], angles[k:], causal=True, past_kv=past)
    torch.testing.assert_close(torch.cat([first, rest], dim=1), full, rtol=0, atol=1e-5)
    torch.testing.assert_close(keys2, keys, rtol=0, atol=1e-5)
    torch.testing.assert_close(values2, values, rtol=0, atol=1e-5)


def test_model_with_cached_context_matches_full_pass():
    torch.manual_seed(0)
    model = randomize_zero_init(DiT(TINY)).eval()
    x, t, a = inputs(TINY, frames=6)
    k = 4
    with torch.no_grad():
        full = model(x, t, a)
        _, cache = model.forward_with_cache(x[:, :k], t[:, :k], a[:, :k])
        rest, cache2 = model.forward_with_cache(x[:, k:], t[:, k:], a[:, k:], past_kv=cache)
    torch.testing.assert_close(rest, full[:, k:], rtol=0, atol=1e-5)
    assert len(cache2) == TINY.depth and cache2[0][0].shape[2] == 6


def test_tiny_model_overfits_one_clip():
    torch.manual_seed(0)
    model = DiT(TINY)
    diffusion = Diffusion()
    x, t, a = inputs(TINY, batch=1, frames=4)
    noise = torch.randn_like(x)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        loss = diffusion.training_loss(lambda xt, tt: model(xt, tt, a), x, t=t, noise=noise)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] / 5, losses
