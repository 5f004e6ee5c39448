"""Update rules of the sampler (`wpe.model.solvers`): DDIM and DPM-Solver++(2M), against a denoiser
whose answer is known in closed form, and their bookkeeping per frame."""

from __future__ import annotations

import pytest
import torch

from wpe.model.diffusion import CLEAN, Diffusion, ddim_sample, ddim_step, rollout_schedule
from wpe.model.solvers import DDIM, DPMSolver2M, make_solver

SCALE = 0.5  # the data: every latent value independently N(0, SCALE^2)


def gaussian_denoiser(d: Diffusion):
    """The exact v of data N(0, SCALE^2): E[x0 | x_t] = alpha s^2 / (alpha^2 s^2 + sigma^2) x_t.
    CLEAN frames, shown at the stabilisation level, get the same rule."""

    def model(x_t, t):
        alpha, sigma = d.coefficients(t, x_t)
        x0 = alpha * SCALE**2 / (alpha**2 * SCALE**2 + sigma**2) * x_t
        eps = (x_t - alpha * x0) / sigma
        return alpha * eps - sigma * x0

    return model


def exact_end(d: Diffusion, x_start):
    """The probability-flow ODE of Gaussian data keeps x_t / sqrt(alpha^2 s^2 + sigma^2) (the marginal's
    standard deviation), so from level 999 it ends at x0 = x_999 s / sqrt(abar s^2 + 1 - abar)."""
    abar = d.alphas_cumprod[-1]
    return x_start * SCALE / (abar * SCALE**2 + 1 - abar).sqrt()


def solve(d: Diffusion, solver: str, steps: int, lag: int = 0, n_new: int = 3, n_context: int = 2):
    g = torch.Generator().manual_seed(0)
    x = torch.randn(4, n_context + n_new, 2, 3, 3, generator=g, dtype=torch.float64)
    start = x.clone()
    schedule = rollout_schedule(n_context, n_new, num_steps=steps, lag=lag)
    step = make_solver(solver, d, *x.shape[:2]).step
    out = ddim_sample(gaussian_denoiser(d), d, x, schedule, step=step)
    assert torch.equal(out[:, :n_context], start[:, :n_context])  # context frames are held bit for bit
    return out[:, n_context:], exact_end(d, start[:, n_context:])


@pytest.mark.parametrize("lag", [0, 1])
def test_dpm_solver_2m_follows_the_flow_closer_than_ddim(lag):
    """Both converge to the exact flow as steps grow; the second-order rule faster. (The first
    step, from level 999, spans most of the log-SNR range whatever the step count, since the
    schedule's last beta is clipped at 0.999, and is first order in both: it bounds the gain.)"""
    d = Diffusion()
    errors = {}
    for solver in ("ddim", "dpm2m"):
        for steps in (4, 10, 200):
            out, exact = solve(d, solver, steps, lag)
            errors[solver, steps] = (out - exact).abs().max().item()
    for solver in ("ddim", "dpm2m"):
        assert errors[solver, 4] > errors[solver, 10] > errors[solver, 200]
    assert errors["ddim", 200] < 0.02  # many DDIM steps reach the flow
    assert errors["dpm2m", 4] < 0.9 * errors["ddim", 4]
    assert errors["dpm2m", 10] < 0.6 * errors["ddim", 10]
    assert errors["dpm2m", 200] < 0.3 * errors["ddim", 200]  # second order against first


def test_one_step_and_the_first_and_last_steps_are_ddims():
    d = Diffusion()
    torch.testing.assert_close(*[solve(d, s, 1)[0] for s in ("ddim", "dpm2m")], rtol=0, atol=0)
    # step by step: a frame's first step, and a step to CLEAN, are DDIM's; between, it differs
    g = torch.Generator().manual_seed(1)
    x, v = torch.randn(2, 2, 3, 4, 4, generator=g), torch.randn(2, 2, 3, 4, 4, generator=g)
    dpm = DPMSolver2M(d, 2, 2)
    t, t_next = torch.tensor([[999, 999]] * 2), torch.tensor([[499, 999]] * 2)  # frame 1 held
    first = dpm.step(x, t, t_next, v)
    torch.testing.assert_close(first, ddim_step(d, x, t, t_next, v), rtol=0, atol=1e-6)
    assert torch.equal(first[:, 1], x[:, 1]) and dpm.has_prev.tolist() == [[True, False]] * 2
    t, t_next = t_next, torch.tensor([[199, 499]] * 2)
    second = dpm.step(first, t, t_next, v)
    plain = ddim_step(d, first, t, t_next, v)
    assert not torch.allclose(second[:, 0], plain[:, 0])  # frame 0 has a history: second order
    torch.testing.assert_close(second[:, 1], plain[:, 1], rtol=0, atol=1e-6)  # frame 1's first step
    t, t_next = t_next, torch.tensor([[CLEAN, CLEAN]] * 2)
    last = dpm.step(second, t, t_next, v)
    torch.testing.assert_close(last, ddim_step(d, second, t, t_next, v), rtol=0, atol=1e-6)


def test_a_solver_keeps_each_frames_history_where_it_sits():
    """The cached sampler steps a slice of a block's frames at a time: stepping frames [1, 3) of 3
    through ``frames`` is stepping them alone."""
    d = Diffusion()
    g = torch.Generator().manual_seed(2)
    x, v1, v2 = (torch.randn(2, 3, 3, 4, 4, generator=g) for _ in range(3))
    levels = [torch.full((2, 2), lvl) for lvl in (999, 666, 333)]
    part, alone = DPMSolver2M(d, 2, 3), DPMSolver2M(d, 2, 2)
    a, b = x[:, 1:], x[:, 1:].clone()
    for (t, t_next), v in zip(zip(levels, levels[1:]), (v1, v2)):
        a = part.step(a, t, t_next, v[:, 1:], slice(1, 3))
        b = alone.step(b, t, t_next, v[:, 1:])
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not part.has_prev[:, 0].any()
    assert isinstance(make_solver("ddim", d, 1, 1), DDIM)
    with pytest.raises(ValueError, match="solver must be one of"):
        make_solver("euler", d, 1, 1)
