import math

import pytest
import torch

from wpe.model.diffusion import (
    CLEAN,
    Diffusion,
    ScheduleConfig,
    ddim_sample,
    ddim_step,
    ddim_timesteps,
    rollout_schedule,
    sigmoid_alphas_cumprod,
    stabilize,
)


def test_sigmoid_schedule_is_monotone_inside_unit_interval():
    abar = sigmoid_alphas_cumprod()
    assert abar.shape == (1000,)
    assert torch.all(abar[1:] < abar[:-1])
    assert abar.min() > 0 and abar.max() < 1
    assert abar[0] > 0.999 and abar[-1] < 1e-3
    sharper = sigmoid_alphas_cumprod(ScheduleConfig(tau=0.5))
    assert torch.all(sharper[1:] < sharper[:-1]) and sharper.min() > 0


def test_q_sample_and_v_conversions_are_consistent():
    d = Diffusion()
    x0 = torch.randn(3, 5, 4, 6, 6, dtype=torch.float64)
    noise = torch.randn_like(x0)
    t = torch.tensor([[0, 1, 500, 998, 999]] * 3)
    x_t = d.q_sample(x0, t, noise)
    v = d.v_target(x0, t, noise)
    torch.testing.assert_close(d.x0_from_v(x_t, t, v), x0, rtol=0, atol=1e-9)
    torch.testing.assert_close(d.eps_from_v(x_t, t, v), noise, rtol=0, atol=1e-9)


def test_clean_timestep_has_no_noise():
    d = Diffusion()
    x0 = torch.randn(1, 2, 3, 4, 4)
    t = torch.full((1, 2), CLEAN)
    torch.testing.assert_close(d.q_sample(x0, t, torch.randn_like(x0)), x0, rtol=0, atol=0)


def test_loss_weighting_and_mask():
    d = Diffusion()
    x0 = torch.randn(2, 4, 3, 4, 4)
    noise = torch.randn_like(x0)
    t = d.sample_timesteps(2, 4)
    zero = lambda x, t: torch.zeros_like(x)  # noqa: E731
    per_frame = d.v_target(x0, t, noise).pow(2).flatten(2).mean(-1)
    mask = torch.tensor([[1, 1, 0, 0], [1, 0, 0, 0]])
    loss = d.training_loss(zero, x0, t=t, noise=noise, mask=mask)
    torch.testing.assert_close(loss, per_frame[mask.bool()].mean())
    weight = torch.tensor([0.0, 0.0, 0.0, 2.0])
    loss = d.training_loss(zero, x0, t=t, noise=noise, frame_weight=weight)
    torch.testing.assert_close(loss, per_frame[:, 3].mean())


def test_ddim_timesteps():
    assert ddim_timesteps().tolist() == [-1, 99, 199, 299, 399, 499, 599, 699, 799, 899, 999]


def test_rollout_schedule():
    s = rollout_schedule(n_context=2, n_new=3, num_steps=10)
    assert s.shape == (11, 5)
    assert torch.all(s[:, :2] == CLEAN)
    assert torch.all(s[0, 2:] == 999) and torch.all(s[-1] == CLEAN)
    p = rollout_schedule(n_context=1, n_new=3, num_steps=4, lag=1)
    assert p.shape == (4 + 2 + 1, 4)
    assert torch.all(p[:, 2:] >= p[:, 1:-1])  # later frames never less noisy
    assert torch.all(p[1:] <= p[:-1])  # noise only decreases
    assert torch.all(p[-1] == CLEAN)


def oracle(d: Diffusion, x0: torch.Tensor):
    """A model that returns the exact v for the clean latents x0."""

    def model(x_t, t):
        alpha, sigma = d.coefficients(t, x_t)
        eps = (x_t - alpha * x0) / sigma
        return alpha * eps - sigma * x0

    return model


@pytest.mark.parametrize("lag", [0, 1])
def test_ddim_with_true_v_recovers_x0_and_keeps_context(lag):
    d = Diffusion()
    torch.manual_seed(0)
    n_context, n_new = 3, 2
    x0 = torch.randn(2, n_context + n_new, 4, 6, 6, dtype=torch.float64)
    x = x0.clone()
    x[:, n_context:] = torch.randn_like(x[:, n_context:])
    schedule = rollout_schedule(n_context, n_new, num_steps=10, lag=lag)
    seen = []

    def model(x_t, t):
        seen.append(t.clone())
        return oracle(d, x0)(x_t, t)

    out = ddim_sample(model, d, x, schedule)
    assert torch.equal(out[:, :n_context], x0[:, :n_context])
    torch.testing.assert_close(out, x0, rtol=0, atol=1e-8)
    assert len(seen) == schedule.shape[0] - 1
    assert torch.all(seen[0][:, :n_context] == 14)  # context shown at the stabilisation level


def test_ddim_step_follows_the_true_v_and_holds_frames_whose_level_stays():
    d = Diffusion()
    g = torch.Generator().manual_seed(0)
    x0, noise = torch.randn(2, 3, 4, 5, 5, generator=g), torch.randn(2, 3, 4, 5, 5, generator=g)
    t = torch.tensor([[999, 499, CLEAN], [299, 299, 99]])
    t_next = torch.tensor([[899, 399, CLEAN], [199, 299, CLEAN]])
    x = d.q_sample(x0, t, noise)
    out = ddim_step(d, x, t, t_next, d.v_target(x0, t, noise))
    moved = t != t_next
    # With the true v, a step lands exactly on the forward process at the next level (same noise).
    torch.testing.assert_close(out[moved], d.q_sample(x0, t_next, noise)[moved], rtol=0, atol=1e-5)
    assert torch.equal(out[~moved], x[~moved])  # held bit for bit


def test_stabilize_shows_clean_frames_at_the_low_level_without_noise():
    d = Diffusion()
    x = torch.randn(1, 3, 2, 4, 4)
    t = torch.tensor([[CLEAN, 500, CLEAN]])
    x_in, t_in = stabilize(d, x, t, 14)
    assert t_in.tolist() == [[14, 500, 14]]
    alpha, _ = d.coefficients(torch.tensor([[14]]), x)
    torch.testing.assert_close(x_in[:, [0, 2]], alpha * x[:, [0, 2]], rtol=0, atol=0)
    assert torch.equal(x_in[:, 1], x[:, 1])


def rin_gamma(s: float, start: float, end: float, tau: float) -> float:
    """RIN's sigmoid_schedule (Jabri et al. 2022, Algorithm 1) by hand in float64 (math only)."""

    def sigmoid(z: float) -> float:
        return 1 / (1 + math.exp(-z))

    v_start, v_end = sigmoid(start / tau), sigmoid(end / tau)
    return (v_end - sigmoid((s * (end - start) + start) / tau)) / (v_end - v_start)


def rin_alphas_cumprod(n: int, start: float, end: float, tau: float) -> list[float]:
    """gamma at s = k/n turned into betas clipped to [0, 0.999] and multiplied back up, step by step."""
    gamma = [rin_gamma(k / n, start, end, tau) for k in range(n + 1)]
    abar, out = 1.0, []
    for k in range(n):
        abar *= 1 - min(max(1 - gamma[k + 1] / gamma[k], 0.0), 0.999)
        out.append(abar)
    return out


@pytest.mark.parametrize(
    "n, start, end, tau", [(1000, -3, 3, 1.0), (1000, -3, 3, 0.5), (1000, 0, 3, 0.3), (50, -2, 4, 1.7)]
)
def test_sigmoid_schedule_is_rins_formula(n, start, end, tau):
    abar = sigmoid_alphas_cumprod(ScheduleConfig(num_timesteps=n, start=start, end=end, tau=tau))
    assert abar.dtype == torch.float64 and abar.shape == (n,)
    want = rin_alphas_cumprod(n, start, end, tau)
    for k in (0, 1, n // 10, n // 2, n - 10, n - 2, n - 1):
        assert abar[k].item() == pytest.approx(want[k], rel=1e-9, abs=1e-300), k
    # The betas telescope: until the clipped last step, alphas_cumprod[k] is gamma((k + 1) / n) itself.
    assert abar[n // 2].item() == pytest.approx(rin_gamma((n // 2 + 1) / n, start, end, tau), rel=1e-9)
    assert abar[n - 1].item() == pytest.approx(0.001 * rin_gamma((n - 1) / n, start, end, tau), rel=1e-9)


def test_sigmoid_schedule_known_values():
    def sig(z: float) -> float:
        return 1 / (1 + math.exp(-z))

    abar, sharp = sigmoid_alphas_cumprod(), sigmoid_alphas_cumprod(ScheduleConfig(tau=0.5))
    # start = -end: the middle level gamma(500/1000) = (s(3) - s(0)) / (s(3) - s(-3)) is 1/2 whatever tau.
    assert abar[499].item() == pytest.approx(0.5, rel=1e-12) and sharp[499].item() == pytest.approx(0.5, rel=1e-12)
    # A quarter of the way, gamma(1/4) = (s(3/tau) - s(-1.5/tau)) / (s(3/tau) - s(-3/tau)):
    # 0.8509 at tau 1, 0.9548 at tau 0.5.
    assert abar[249].item() == pytest.approx((sig(3) - sig(-1.5)) / (sig(3) - sig(-3)), rel=1e-12)
    assert sharp[249].item() == pytest.approx((sig(6) - sig(-3)) / (sig(6) - sig(-6)), rel=1e-12)
    assert abar[249].item() == pytest.approx(0.8509, abs=1e-4) and sharp[249].item() == pytest.approx(0.9548, abs=1e-4)


def test_ddim_sample_follows_a_linear_v_computed_by_hand():
    """A fixed linear "network" v = a * x_in + b * t_in / 1000 + c * (frame 0 as shown), and its DDIM trajectory
    by hand in float64 (scalar math, the schedule from RIN's formula): every step's x0 and eps from v,
    x_next = alpha' x0 + sigma' eps, held frames kept, the CLEAN context frame shown at the stabilisation level
    scaled by its alpha (which the c term carries into the other frames)."""
    a, b, c, stab = 0.3, -0.7, 0.5, 14
    d = Diffusion()
    abar = rin_alphas_cumprod(1000, -3, 3, 1.0)
    n_context, n_new = 1, 2
    schedule = rollout_schedule(n_context, n_new, num_steps=4, lag=1)  # pyramid: frames start apart
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, n_context + n_new, 1, 2, 2, generator=g, dtype=torch.float64)

    def coef(t: int) -> tuple[float, float]:
        return (1.0, 0.0) if t == CLEAN else (math.sqrt(abar[t]), math.sqrt(1 - abar[t]))

    want = x.clone()
    for idx in torch.cartesian_prod(*(torch.arange(k) for k in x.shape)).tolist():
        frame, value = idx[1], x[tuple(idx)].item()
        context = math.sqrt(abar[stab]) * x[(idx[0], 0, *idx[2:])].item()  # frame 0, held CLEAN throughout
        for t, t_next in zip(schedule[:-1, frame].tolist(), schedule[1:, frame].tolist()):
            t_in, v_in = (stab, math.sqrt(abar[stab]) * value) if t == CLEAN else (t, value)
            v = a * v_in + b * t_in / 1000 + c * context
            if t == t_next:
                continue
            alpha, sigma = coef(t)
            x0, eps = alpha * value - sigma * v, sigma * value + alpha * v
            alpha_next, sigma_next = coef(t_next)
            value = alpha_next * x0 + sigma_next * eps
        want[tuple(idx)] = value

    def model(x_in, t_in):
        return a * x_in + b * t_in.to(x_in.dtype).view(*t_in.shape, 1, 1, 1) / 1000 + c * x_in[:, :1]

    out = ddim_sample(model, d, x, schedule, stabilization_t=stab)
    assert torch.equal(out[:, :n_context], x[:, :n_context])
    torch.testing.assert_close(out, want, rtol=1e-9, atol=1e-12)
    assert (out[:, n_context:] - x[:, n_context:]).abs().min() > 1e-3  # the new frames did move
