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
