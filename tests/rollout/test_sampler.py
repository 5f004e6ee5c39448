import sys
from pathlib import Path

import pytest
import torch

from wpe.model.diffusion import SAMPLING_STEPS, Diffusion
from wpe.model.dit import DiT
from wpe.model.kv_cache import KVCache
from wpe.model.presets import DiTConfig
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import Rollouts, WindowSampler

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
from reference_sampler import reference_block  # noqa: E402  (the benchmark's baseline)


def _model(max_frames: int = 8, depth: int = 2, seed: int = 0) -> DiT:
    torch.manual_seed(seed)
    model = DiT(
        DiTConfig(
            in_channels=4,
            latent_size=8,
            patch_size=2,
            dim=32,
            depth=depth,
            num_heads=2,
            action_dim=3,
            max_frames=max_frames,
        )
    )
    # Random, non-zero weights everywhere (zero-initialised layers would make any sampler agree).
    for p in model.parameters():
        torch.nn.init.normal_(p, std=0.2)
    return model.eval()


def _cfg(**settings) -> SamplerConfig:
    """fp32: these tests compare samplers within float rounding."""
    return SamplerConfig(precision="fp32", **settings)


@pytest.mark.parametrize(
    ("context", "horizon", "lag", "guidance"),
    [(4, 1, 1, 1.0), (3, 4, 1, 1.0), (2, 3, 0, 1.0), (4, 1, 1, 2.5), (3, 4, 1, 2.5), (2, 3, 0, 0.5)],
)
def test_cached_and_uncached_sampling_agree(context, horizon, lag, guidance):
    model, diffusion = _model(), Diffusion()
    ctx = torch.randn(2, 3, 4, 8, 8)
    actions = torch.randn(2, 3 + 7, 3)
    out = {}
    for cache in (True, False):
        sampler = WindowSampler(
            model, diffusion, _cfg(context=context, horizon=horizon, lag=lag, use_cache=cache, action_guidance=guidance)
        )
        out[cache] = sampler.generate(ctx, actions, generator=torch.Generator().manual_seed(1))
    assert out[True].shape == (2, 7, 4, 8, 8)
    assert out[True].abs().mean() > 0.1
    torch.testing.assert_close(out[True], out[False], rtol=0, atol=1e-4)


@pytest.mark.parametrize(("context", "horizon", "lag"), [(4, 1, 1), (3, 4, 1), (2, 3, 0)])
def test_the_cache_is_exact_with_a_multistep_solver_too(context, horizon, lag):
    """DPM-Solver++(2M) keeps each frame's previous prediction; the cached sampler steps slices of
    a block's frames, and must give what the uncached one does, in fewer steps than DDIM's."""
    model, diffusion = _model(), Diffusion()
    ctx, actions = torch.randn(2, 3, 4, 8, 8), torch.randn(2, 3 + 7, 3)
    out = {}
    for solver, cache in (("dpm2m", True), ("dpm2m", False), ("ddim", True)):
        cfg = _cfg(context=context, horizon=horizon, lag=lag, use_cache=cache, solver=solver, ddim_steps=4)
        out[solver, cache] = WindowSampler(model, diffusion, cfg).generate(
            ctx, actions, generator=torch.Generator().manual_seed(1)
        )
    torch.testing.assert_close(out["dpm2m", True], out["dpm2m", False], rtol=0, atol=1e-4)
    assert (out["dpm2m", True] - out["ddim", True]).abs().mean() > 1e-3  # another rule: other frames


def test_actions_change_the_generated_frames():
    model, diffusion = _model(), Diffusion()
    sampler = WindowSampler(model, diffusion, _cfg(context=2, horizon=2))
    ctx, actions = torch.randn(1, 2, 4, 8, 8), torch.randn(1, 6, 3)
    a = sampler.generate(ctx, actions, generator=torch.Generator().manual_seed(0))
    b = sampler.generate(ctx, actions.flip(1), generator=torch.Generator().manual_seed(0))
    assert (a - b).abs().mean() > 1e-3


@pytest.mark.parametrize("cache", [True, False])
def test_action_guidance_sets_how_much_the_new_actions_matter(cache):
    """w = 0 is the action-free prediction (the block's new actions are ignored; the context's
    still count), w = 1 the plain conditional one, and w > 1 moves further from w = 0 than it.
    One block of 2 frames: in later blocks the earlier new frames are context, actions and all."""
    model, diffusion = _model(), Diffusion()
    ctx, ctx_a, new_a = torch.randn(2, 3, 4, 8, 8), torch.randn(2, 3, 3), torch.randn(2, 2, 3)

    def run(w, new_actions, context_actions=ctx_a):
        sampler = WindowSampler(model, diffusion, _cfg(context=3, horizon=2, use_cache=cache, action_guidance=w))
        return sampler.generate(
            ctx, torch.cat([context_actions, new_actions], 1), generator=torch.Generator().manual_seed(3)
        )

    free = run(0.0, new_a)
    torch.testing.assert_close(run(0.0, -new_a), free, rtol=0, atol=1e-5)
    assert (run(0.0, new_a, -ctx_a) - free).abs().mean() > 1e-3
    plain = WindowSampler(model, diffusion, _cfg(context=3, horizon=2, use_cache=cache))
    torch.testing.assert_close(
        run(1.0, new_a), plain.generate(ctx, torch.cat([ctx_a, new_a], 1), generator=torch.Generator().manual_seed(3))
    )
    assert (run(3.0, new_a) - free).abs().mean() > (run(1.0, new_a) - free).abs().mean()


def test_action_guidance_with_the_rolling_cache_is_exact_for_a_one_layer_model():
    model = _model(depth=1, seed=2)
    g = torch.Generator().manual_seed(4)
    ctx, ctx_a = torch.randn(2, 2, 4, 8, 8, generator=g), torch.randn(2, 2, 3, generator=g)
    acts = [torch.randn(2, n, 3, generator=g) for n in (1, 2, 1, 3, 1)]
    out = {}
    for rolling in (True, False):
        sampler = WindowSampler(
            model, Diffusion(), _cfg(context=3, horizon=1, rolling_cache=rolling, action_guidance=2.0)
        )
        r = Rollouts(sampler, 2)
        _start(r, ctx, ctx_a, seeds=(5, 6))
        for a in acts:
            r.advance({i: a[i] for i in range(2)})
        out[rolling] = torch.stack([r.latents(i) for i in range(2)])
    torch.testing.assert_close(out[True], out[False], rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="action_guidance must be >= 0"):
        SamplerConfig(action_guidance=-1)


def test_window_longer_than_training_is_refused():
    with pytest.raises(ValueError, match="exceeds the model's trained window of 8"):
        WindowSampler(_model(8), Diffusion(), _cfg(context=6, horizon=3))


# --- batched closed-loop rollouts --------------------------------------------------------------


def _rollouts(model, cache: bool, context: int = 3, num: int = 3, lag: int = 1, rolling: bool = False) -> Rollouts:
    sampler = WindowSampler(
        model, Diffusion(), _cfg(context=context, horizon=1, lag=lag, use_cache=cache, rolling_cache=rolling)
    )
    return Rollouts(sampler, num)


def _start(r: Rollouts, ctx: torch.Tensor, ctx_actions: torch.Tensor, seeds=(10, 11, 12), which=None) -> None:
    for row, i in enumerate(which or range(r.num)):
        r.reset(i, ctx[row], ctx_actions[row], seed=seeds[row])


@pytest.mark.parametrize("lag", [1, 0])
def test_cached_and_uncached_agree_when_the_horizon_changes_per_call(lag):
    model = _model()
    g = torch.Generator().manual_seed(3)
    ctx, ctx_a = torch.randn(3, 2, 4, 8, 8, generator=g), torch.randn(3, 2, 3, generator=g)
    chunks = [1, 3, 2, 5, 1]  # 5 frames do not fit next to 3 context frames: two blocks
    acts = [torch.randn(3, n, 3, generator=g) for n in chunks]
    out = {}
    for cache in (True, False):
        r = _rollouts(model, cache, lag=lag)
        _start(r, ctx, ctx_a)
        for a in acts:
            r.advance({i: a[i] for i in range(3)})
        out[cache] = torch.stack([r.latents(i) for i in range(3)])
    assert out[True].shape == (3, 2 + sum(chunks), 4, 8, 8)
    torch.testing.assert_close(out[True], out[False], rtol=0, atol=1e-4)


def test_a_rollout_in_a_batch_with_early_finishers_matches_it_alone():
    model = _model()
    g = torch.Generator().manual_seed(4)
    ctx, ctx_a = torch.randn(3, 1, 4, 8, 8, generator=g), torch.randn(3, 1, 3, generator=g)
    acts = [torch.randn(3, 2, 3, generator=g) for _ in range(4)]
    together = _rollouts(model, cache=True)
    _start(together, ctx, ctx_a)
    for step, a in enumerate(acts):
        # rollout 0 finishes after one step, rollout 1 after two; rollout 2 runs all four
        active = [i for i, end in enumerate((1, 2, 4)) if step < end]
        calls = together.model_calls
        out = together.advance({i: a[i] for i in active})
        assert set(out) == set(active) and together.model_calls == calls + 1  # one batched block per step
    assert [together.length(i) for i in range(3)] == [3, 5, 9]
    for i, end in enumerate((1, 2, 4)):
        alone = _rollouts(model, cache=True, num=1)
        alone.reset(0, ctx[i], ctx_a[i], seed=10 + i)
        for a in acts[:end]:
            alone.advance({0: a[i]})
        torch.testing.assert_close(together.latents(i), alone.latents(0), rtol=0, atol=1e-4)


def test_rollouts_of_different_lengths_and_chunks_share_a_step():
    model = _model()
    r = _rollouts(model, cache=True, context=3)
    g = torch.Generator().manual_seed(5)
    r.reset(0, torch.randn(1, 4, 8, 8, generator=g), torch.zeros(1, 3), seed=1)
    r.reset(1, torch.randn(4, 4, 8, 8, generator=g), torch.zeros(4, 3), seed=2)
    out = r.advance({0: torch.randn(2, 3, generator=g), 1: torch.randn(1, 3, generator=g)})
    assert out[0].shape == (2, 4, 8, 8) and out[1].shape == (1, 4, 8, 8)
    assert (r.length(0), r.length(1)) == (3, 5)


def test_bf16_autocast_stays_close_to_fp32():
    model = _model()
    ctx, actions = torch.randn(2, 2, 4, 8, 8), torch.randn(2, 5, 3)
    out = {}
    for precision in ("fp32", "bf16"):
        sampler = WindowSampler(model, Diffusion(), SamplerConfig(context=2, horizon=1, precision=precision))
        out[precision] = sampler.generate(ctx, actions, generator=torch.Generator().manual_seed(1))
    assert out["bf16"].dtype == torch.float32
    err = (out["bf16"] - out["fp32"]).abs().mean() / out["fp32"].abs().mean()
    assert 0 < err < 0.1


def test_reference_block_denoises_the_whole_window():
    model = _model()
    sampler = WindowSampler(model, Diffusion(), _cfg(context=2, horizon=2))
    calls = []
    original = sampler._net
    sampler._net = lambda x, t, a, *rest: calls.append(x.shape[1]) or original(x, t, a, *rest)
    new = reference_block(
        sampler,
        torch.randn(1, 2, 4, 8, 8),
        torch.randn(1, 2, 3),
        torch.randn(1, 2, 3),
        generator=torch.Generator().manual_seed(0),
    )
    assert new.shape == (1, 2, 4, 8, 8) and torch.isfinite(new).all()
    assert calls == [4] * sampler.config.ddim_steps  # every step runs all c + h frames, nothing held or cached


@pytest.mark.parametrize(("lag", "cached", "uncached"), [(1, 3 + 4 * 10 + 3, 7 * 13), (0, 3 + 4 * 10, 7 * 10)])
def test_the_cache_skips_context_finished_and_unstarted_frames(lag, cached, uncached):
    model, passes = _model(), {}
    for cache in (True, False):
        sampler = WindowSampler(model, Diffusion(), _cfg(context=3, horizon=4, lag=lag, use_cache=cache))
        sampler.block(torch.randn(2, 3, 4, 8, 8), torch.randn(2, 3, 3), torch.randn(2, 4, 3))
        passes[cache] = sampler.frame_passes
    assert passes == {True: 2 * cached, False: 2 * uncached}


# --- the rolling cache: context k/v kept across blocks ------------------------------------------


def test_rotating_keys_out_of_and_into_a_window_round_trips():
    from wpe.model.rope import apply_rope, rope_angles

    k, v = torch.randn(6, 2, 5, 16), torch.randn(6, 2, 5, 16)
    ((plain, _),) = KVCache(((k, v),), tokens=3).positioned(3, -1)
    assert (plain - k).abs().max() > 0.1  # a real rotation
    ((k2, v2),) = KVCache(((plain, v),), tokens=3).positioned(3, +1)
    torch.testing.assert_close(k2, k, rtol=0, atol=1e-5)
    assert v2 is v
    # into a window: what the network's own rotary embedding gives at those positions
    into = KVCache(((k, v),), tokens=3).positioned(2, +1)
    torch.testing.assert_close(into[0][0], apply_rope(k, rope_angles(torch.arange(2, 7), 16)))


def test_rolling_cache_is_exact_for_a_one_layer_model_however_the_window_slides():
    """With one layer a frame's temporal k/v depend on that frame alone, so kept k/v are exact:
    any bookkeeping or rotation error shows. Mixed history lengths, chunks, h >= c and a reset."""
    model = _model(depth=1, seed=1)
    g = torch.Generator().manual_seed(9)
    starts = [torch.randn(n, 4, 8, 8, generator=g) for n in (1, 3, 5)]
    plan = [
        ({0: 1, 1: 2, 2: 1}, None),
        ({0: 3, 1: 1}, 2),
        ({0: 1, 1: 1, 2: 4}, None),
        ("reset", None),
        ({0: 2, 1: 1, 2: 1}, 1),
        ({0: 1, 1: 3, 2: 2}, None),
    ]
    steps = [
        {i: torch.randn(n, 3, generator=g) for i, n in chunk.items()} if chunk != "reset" else chunk
        for chunk, _ in plan
    ]
    out, passes = {}, {}
    for rolling in (True, False):
        r = _rollouts(model, cache=True, context=4, rolling=rolling)
        for i, z in enumerate(starts):
            r.reset(i, z, torch.zeros(len(z), 3), seed=i)
        for (chunk, max_block), acts in zip(plan, steps):
            if chunk == "reset":
                r.reset(1, starts[0], torch.zeros(1, 3), seed=7)
                continue
            r.advance(acts, max_block=max_block)
        out[rolling] = [r.latents(i) for i in range(3)]
        passes[rolling] = r.sampler.frame_passes
    for a, b in zip(out[True], out[False]):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-4)
    assert passes[True] < passes[False]


@pytest.mark.parametrize("lag", [1, 0])
def test_rolling_cache_is_exact_until_the_window_slides(lag):
    """While no frame has left the window, kept k/v saw exactly what recomputed ones would."""
    model = _model()
    g = torch.Generator().manual_seed(6)
    ctx, ctx_a = torch.randn(3, 1, 4, 8, 8, generator=g), torch.randn(3, 1, 3, generator=g)
    acts = [torch.randn(3, n, 3, generator=g) for n in (1, 1, 2)]  # history 1 -> 5 frames, context 5
    out = {}
    for rolling in (True, False):
        r = _rollouts(model, cache=True, context=5, lag=lag, rolling=rolling)
        _start(r, ctx, ctx_a)
        for a in acts:
            r.advance({i: a[i] for i in range(3)}, max_block=1)
        out[rolling] = torch.stack([r.latents(i) for i in range(3)])
    torch.testing.assert_close(out[True], out[False], rtol=0, atol=1e-4)


def test_rolling_cache_computes_only_the_new_context_frames():
    model = _model()
    g = torch.Generator().manual_seed(7)
    steps = SAMPLING_STEPS
    passes = {}
    for rolling in (True, False):
        r = _rollouts(model, cache=True, context=4, num=2, rolling=rolling)
        _start(r, torch.randn(2, 4, 4, 8, 8, generator=g), torch.randn(2, 4, 3, generator=g), seeds=(1, 2))
        r.advance({i: torch.randn(1, 3, generator=g) for i in range(2)})  # the first block computes all 4
        before = r.sampler.frame_passes
        for _ in range(3):  # then slides by one frame per block
            out = r.advance({i: torch.randn(1, 3, generator=g) for i in range(2)})
        passes[rolling] = (r.sampler.frame_passes - before) // (3 * 2)
        assert torch.isfinite(out[0]).all() and r.length(0) == 8
    assert passes == {True: 1 + steps, False: 4 + steps}


def test_rolling_cache_keeps_rollouts_independent_of_their_batch():
    model = _model()
    g = torch.Generator().manual_seed(8)
    ctx, ctx_a = torch.randn(3, 2, 4, 8, 8, generator=g), torch.randn(3, 2, 3, generator=g)
    acts = [torch.randn(3, 1, 3, generator=g) for _ in range(5)]
    together = _rollouts(model, cache=True, rolling=True)
    _start(together, ctx, ctx_a)
    for step, a in enumerate(acts):
        together.advance({i: a[i] for i in range(3) if step < (2, 5, 5)[i]})
    alone = _rollouts(model, cache=True, num=1, rolling=True)
    alone.reset(0, ctx[1], ctx_a[1], seed=11)
    for a in acts:
        alone.advance({0: a[1]})
    torch.testing.assert_close(together.latents(1), alone.latents(0), rtol=0, atol=1e-4)
    with pytest.raises(ValueError, match="rolling_cache needs use_cache"):
        SamplerConfig(use_cache=False, rolling_cache=True)
