"""`wpe distill`: a few-step student trained on the teacher's own rollouts (the tiny gridworld run)."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file

from wpe.cli.main import main
from wpe.model.diffusion import CLEAN, SAMPLING_STEPS, Diffusion, ddim_step, ddim_timesteps
from wpe.model.run import latest_checkpoint, load_world_model
from wpe.rollout.config import SamplerConfig
from wpe.rollout.sampler import WindowSampler
from wpe.training.config import TrainingError
from wpe.training.distill import DistillConfig, distill, load_rollouts, student_targets

FAST = DistillConfig(steps=2, teacher_steps=4, context=2, episodes=2, frames=6, train_steps=4, batch_size=3,
                     lr=1e-3, ckpt_every=2, precision="fp32")  # fmt: skip


def test_the_target_steps_onto_the_teachers_frame():
    """For x and x_next on one noising path, the target is the path's own v, and DDIM lands on x_next."""
    d = Diffusion()
    g = torch.Generator().manual_seed(0)
    x0, eps = torch.randn(3, 1, 2, 4, 4, generator=g), torch.randn(3, 1, 2, 4, 4, generator=g)
    t = torch.tensor([[999], [499], [199]])
    t_next = torch.tensor([[499], [199], [CLEAN]])
    x, x_next = d.q_sample(x0, t, eps), d.q_sample(x0, t_next, eps)
    v = student_targets(d, x, t, x_next, t_next)
    torch.testing.assert_close(v, d.v_target(x0, t, eps), atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(ddim_step(d, x, t, t_next, v), x_next, atol=1e-4, rtol=1e-4)


def test_a_blocks_trajectory_is_every_step_of_its_sample(grid_run):
    wm = load_world_model(grid_run)
    sampler = WindowSampler.for_world_model(wm, replace(FAST.teacher_sampler, ddim_steps=4))
    g = torch.Generator().manual_seed(1)
    m = wm.model.config
    ctx = torch.randn(2, 2, m.in_channels, m.latent_size, m.latent_size, generator=g)
    acts = torch.randn(2, 3, wm.model.config.action_dim, generator=g)
    noise = torch.randn(2, 1, *ctx.shape[2:], generator=g)
    trajectory: list[torch.Tensor] = []
    out, _ = sampler.block(ctx, acts[:, :2], acts[:, 2:], noise, trajectory=trajectory)
    assert len(trajectory) == 4
    torch.testing.assert_close(trajectory[-1], out)
    plain, _ = sampler.block(ctx, acts[:, :2], acts[:, 2:], noise)
    torch.testing.assert_close(plain, out)


def _sample(wm, steps: int, ctx, acts, noise):
    sampler = WindowSampler.for_world_model(wm, SamplerConfig(context=2, horizon=1, ddim_steps=steps, precision="fp32"))
    return sampler.block(ctx, acts[:, :-1], acts[:, -1:], noise)[0]


def test_the_student_samples_in_few_steps_what_the_teacher_does_in_many(grid_run, tmp_path):
    """Known answer: distilled for 2 steps, the student's 2-step frames move toward the teacher's
    4-step frames (from the same noise and context), away from the teacher's own 2-step ones."""
    data = grid_run.parent / "grid"
    cfg = replace(FAST, train_steps=40, batch_size=8, ckpt_every=40, ema_decay=0.0)
    summary = distill(grid_run, data, tmp_path / "student", cfg, device="cpu", progress=False)
    assert summary["steps"] == 40 and summary["loss_last"] < summary["loss_first"]
    teacher, student = load_world_model(grid_run), load_world_model(tmp_path / "student")
    latents, actions = load_rollouts(tmp_path / "student" / "teacher")
    assert latents.shape[:2] == (2, 6) and actions.shape == (2, 6, teacher.model.config.action_dim)
    g = torch.Generator().manual_seed(2)
    ctx, acts = latents[:, 2:4].repeat(4, 1, 1, 1, 1), actions[:, 2:5].repeat(4, 1, 1)
    noise = torch.randn(8, 1, *ctx.shape[2:], generator=g)
    target = _sample(teacher, 4, ctx, acts, noise)
    before = (_sample(teacher, 2, ctx, acts, noise) - target).pow(2).mean()
    after = (_sample(student, 2, ctx, acts, noise) - target).pow(2).mean()
    assert after < 0.7 * before, (float(after), float(before))
    config = json.loads((tmp_path / "student" / "config.json").read_text())
    assert (
        config["train"]["distill"]["steps"] == 2
        and config["model"] == json.loads((grid_run / "config.json").read_text())["model"]
    )


def test_a_killed_distillation_resumes_bit_for_bit(grid_run, tmp_path):
    data = grid_run.parent / "grid"
    whole, halves = tmp_path / "whole", tmp_path / "halves"
    distill(grid_run, data, whole, FAST, device="cpu", progress=False)
    distill(grid_run, data, halves, replace(FAST, train_steps=2), device="cpu", progress=False)
    with pytest.raises(TrainingError, match="lr=0.001"):  # another setting than the run's: refused
        distill(grid_run, data, halves, replace(FAST, lr=5e-4), device="cpu", progress=False)
    distill(grid_run, data, halves, FAST, device="cpu", progress=False)  # more updates: the same run goes on
    a, b = (load_file(str(latest_checkpoint(r) / "model.safetensors")) for r in (whole, halves))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_distill_refuses_bad_settings_and_short_data(grid_run, tmp_path):
    with pytest.raises(TrainingError, match="steps=3"):
        replace(FAST, steps=3)
    with pytest.raises(Exception, match="have the"):
        distill(grid_run, grid_run.parent / "grid", tmp_path / "s", replace(FAST, frames=40), progress=False)


def test_the_cli_writes_a_run_that_samples_at_its_steps(grid_run, tmp_path, capsys):
    out = tmp_path / "student"
    args = ["distill", str(grid_run), "--steps", "2", "--teacher-steps", "4", "--out", str(out), "--data",
            str(grid_run.parent / "grid"), "--context", "2", "--episodes", "2", "--frames", "6", "--train-steps", "2",
            "--batch-size", "2", "--precision", "fp32", "--device", "cpu"]  # fmt: skip
    assert main(args) == 0
    assert "it samples with 2 steps unless --ddim-steps says otherwise" in capsys.readouterr().out
    wm = load_world_model(out)
    assert wm.step == 2 and ddim_timesteps(2).tolist() == ddim_timesteps(4)[::2].tolist()
    # A sampler asked for no steps takes the run's own: the student's 2, the teacher's 10; asked, as asked.
    own = {
        r: WindowSampler.for_world_model(load_world_model(r), SamplerConfig()).config.ddim_steps
        for r in (out, grid_run)
    }
    assert own == {out: 2, grid_run: SAMPLING_STEPS}
    assert WindowSampler.for_world_model(wm, SamplerConfig(ddim_steps=4)).config.ddim_steps == 4
    # Distilled again, the student is the teacher at its own 2 steps: 2 more is no distillation.
    with pytest.raises(TrainingError, match="samples with 2 steps \\(a distilled student\\), which 2 steps cannot"):
        distill(out, grid_run.parent / "grid", tmp_path / "again", replace(FAST, teacher_steps=None), progress=False)
