"""`wpe fidelity`, `wpe study context-horizon` and `wpe study sweep` on tiny trained runs."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from tiny_runs import TINY, train_tiny
from wpe.cli.main import main
from wpe.collect import CollectConfig, collect
from wpe.data import open_dataset
from wpe.data.episode import MASK_ROBOT
from wpe.data.video import read_video
from wpe.rollout.config import SamplerConfig
from wpe.studies.lpips import BACKBONE, CHANNELS, HEADS, LPIPS

FAST = ["--ddim-steps", "2", "--precision", "fp32"]


@pytest.fixture(scope="session")
def mw_run(tmp_path_factory) -> Path:
    """Meta-World reach at 64 px with masks (2 episodes of 24 steps), identity codec, frame skip 2, 2 steps."""
    root = tmp_path_factory.mktemp("fidelity_mw")
    data = root / "mw"
    collect(
        CollectConfig(env="metaworld", tasks=("reach-v3",), episodes=2, max_steps=24, workers=1, test_fraction=0.5),
        data,
        progress=False,
    )
    run = train_tiny(data, root, clip_length=4, frame_skip=2, model_overrides={**TINY, "patch_size": 8})
    return run


def _data(run: Path) -> str:
    return json.loads((run / "config.json").read_text())["data"]["path"]


def _fidelity(run: Path, *args: str) -> list[str]:
    """`wpe fidelity` on ``run``'s own data."""
    return ["fidelity", "--run", str(run), "--data", _data(run), *args]


@pytest.fixture
def lpips_home(tmp_path, monkeypatch) -> Path:
    """Random LPIPS weights in the files and formats the real ones come in, under a private TORCH_HOME."""
    home = tmp_path / "torch"
    ckpt = home / "hub" / "checkpoints"
    ckpt.mkdir(parents=True)
    net = LPIPS()
    torch.save({f"features.{k}": v for k, v in net.features.state_dict().items()}, ckpt / BACKBONE)
    torch.save({f"lin{i}.model.1.weight": torch.rand(1, c, 1, 1) for i, c in enumerate(CHANNELS)}, ckpt / HEADS)
    monkeypatch.setenv("TORCH_HOME", str(home))
    return ckpt


def test_fidelity_writes_report_plot_and_videos(grid_run, lpips_home, tmp_path, capsys):
    out, c, n, k = tmp_path / "out", 2, 3, 2
    args = ["--context", str(c), "--frames", str(n), "--videos", "1", "--lpips", "--out", str(out), *FAST]
    assert main(_fidelity(grid_run, *args)) == 0
    result = json.loads((out / "fidelity.json").read_text())
    s, per_frame = result["summary"], result["per_frame"]
    metrics = ("mse", "psnr", "ssim", "moving_mse", "arm_mse", "object_mse", "lpips")
    assert {f"{w}/{m}" for w in ("model", "baseline", "swapped") for m in metrics} <= set(per_frame) & set(s)
    assert all(len(v) == n for v in per_frame.values())
    assert s["episodes"] == 2 and s["swap_pairs"] == 2 and "action_sensitivity" in s and "codec_floor" in result

    # The repeat-last-frame baseline, computed here from the data: whole-frame and arm-masked (Eq. 3) MSE.
    ds = open_dataset(_data(grid_run))
    idx = np.arange(c + n) * k
    eps = [ds.load(e) for e in result["episodes"]]
    frames = np.stack([e.frames[idx] for e in eps]).astype(np.float64) / 255
    masks = np.stack([e.masks[idx] for e in eps])[:, c:] == MASK_ROBOT
    err = ((frames[:, c:] - frames[:, c - 1 : c]) ** 2).mean(-1)
    np.testing.assert_allclose(per_frame["baseline/mse"], err.mean((-1, -2)).mean(0), rtol=1e-5)
    arm = (err * masks).sum((-1, -2)) / masks.sum((-1, -2))
    np.testing.assert_allclose(per_frame["baseline/arm_mse"], arm.mean(0), rtol=1e-5)
    np.testing.assert_allclose(result["summary"]["baseline/mse"], err.mean(), rtol=1e-5)

    video = read_video(out / "videos" / f"{result['episodes'][0]}.mp4")
    assert video.shape == (n, 32, 3 * 32, 3)
    assert len(list((out / "videos").iterdir())) == 1
    assert Image.open(out / "error_vs_time.png").format == "PNG"
    table = capsys.readouterr().out
    assert "| mse |" in table and "| lpips |" in table and "repeat last" in table


def test_lpips_is_zero_for_equal_images_and_needs_local_weights(grid_run, lpips_home, tmp_path, monkeypatch, capsys):
    net = LPIPS.load()
    x, y = torch.rand(2, 3, 32, 32), torch.rand(2, 3, 32, 32)
    assert torch.allclose(net(x, x), torch.zeros(2), atol=1e-6) and (net(x, y) > 0).all()
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty"))
    assert main(_fidelity(grid_run, "--frames", "2", "--lpips", "--out", str(tmp_path / "o"))) == 2
    err = capsys.readouterr().err
    assert "LPIPS needs local weights" in err and f"empty/hub/checkpoints/{BACKBONE}" in err and HEADS in err


def test_fidelity_records_the_steps_it_sampled_with(grid_run, tmp_path):
    # None asked: the run's own (10 for a trained model), written as a number, not as "the default".
    args = ["--context", "2", "--frames", "1", "--videos", "0", "--precision", "fp32", "--out", str(tmp_path / "o")]
    assert main(_fidelity(grid_run, *args)) == 0
    assert json.loads((tmp_path / "o" / "fidelity.json").read_text())["config"]["sampler"]["ddim_steps"] == 10


def test_mask_files_replace_episode_masks_and_must_fit(grid_run, tmp_path, capsys):
    ds = open_dataset(_data(grid_run))
    ids = ds.episode_ids("test")
    good, bad = tmp_path / "good", tmp_path / "bad"
    for eid in ids:  # native ids are split/name: the files sit in a subdirectory
        ep = ds.load(eid)
        (good / eid).parent.mkdir(parents=True, exist_ok=True)
        (bad / eid).parent.mkdir(parents=True, exist_ok=True)
        np.savez(good / f"{eid}.npz", masks=np.full((len(ep), *ep.resolution), MASK_ROBOT, np.uint8))
        np.savez(bad / f"{eid}.npz", masks=np.ones((len(ep), 16, 16), np.uint8))
    common = _fidelity(grid_run, "--context", "2", "--frames", "2", "--videos", "0", *FAST)
    assert main([*common, "--masks-dir", str(good), "--out", str(tmp_path / "o")]) == 0
    s = json.loads((tmp_path / "o" / "fidelity.json").read_text())["summary"]
    assert s["baseline/arm_mse"] == pytest.approx(s["baseline/mse"], rel=1e-5)  # every pixel is arm
    assert s["baseline/object_mse"] is None  # no object pixels: NaN written as null
    capsys.readouterr()
    assert main([*common, "--masks-dir", str(bad), "--out", str(tmp_path / "o2")]) == 2
    err = capsys.readouterr().err
    assert f"{ids[0]}.npz [masks]: masks of shape (17, 16, 16), but episode" in err and "(17, 32, 32)" in err
    assert not (tmp_path / "o2").exists()


def test_bad_input_exits_2_with_a_clear_message(grid_run, mw_run, tmp_path, capsys):
    def error(*argv: str) -> str:
        assert main(list(argv)) == 2
        return capsys.readouterr().err

    out = str(tmp_path / "o")
    grid = _fidelity(grid_run, "--out", out)
    assert "nope/config.json: not a world-model run" in error(
        "fidelity", "--run", str(tmp_path / "nope"), "--data", _data(grid_run), "--out", out
    )
    assert "dataset height is 64, but the run was trained with 32" in error(
        "fidelity", "--run", str(grid_run), "--data", _data(mw_run), "--out", out
    )
    assert "has the 67 frames the rollout needs (longest: 17)" in error(*grid, "--frames", "30")
    assert "exceeds the model's trained window of 6 frames" in error(
        *grid, "--context", "4", "--horizon", "3", "--frames", "3"
    )
    short = [*grid, "--context", "2", "--frames", "3"]
    assert "action_guidance 2.0 needs a world model trained with action dropout" in error(
        *short, "--action-guidance", "2"
    )
    assert "was not collected in Meta-World (source 'gridworld" in error(*short, "--sim-reference")
    assert "drives Meta-World's 4 action dims; this run was trained on 2-dim" in error(
        "study", "sweep", "--run", str(grid_run), "--out", out
    )


def test_context_horizon_grid_marks_cells_outside_the_window(grid_run, tmp_path, capsys):
    out = tmp_path / "ch"
    assert (
        main(
            [
                "study",
                "context-horizon",
                "--run",
                str(grid_run),
                "--data",
                _data(grid_run),
                "--contexts",
                "1,2,4",
                "--horizons",
                "1,2,4",
                "--frames",
                "2",
                "--out",
                str(out),
                *FAST,
            ]
        )
        == 0
    )
    result = json.loads((out / "context_horizon.json").read_text())
    assert result["window"] == 6 and result["metric"] == "arm_mse" and len(result["cells"]) == 9
    cells = {(x["context"], x["horizon"]): x for x in result["cells"]}
    assert not cells[4, 4]["run"] and "c + h = 8 exceeds the trained window of 6" in cells[4, 4]["reason"]
    assert all(x["run"] for key, x in cells.items() if key != (4, 4))
    assert all(
        set(x["model"]) == {"arm_mse", "mse", "moving_mse"} and len(x["per_frame"]["arm_mse"]) == 2
        for x in cells.values()
        if x["run"]
    )
    baselines = {json.dumps(x["baseline"]) for x in cells.values() if x["run"]}
    assert len(baselines) == 1  # every cell scores the same frames
    table = (out / "context_horizon.md").read_text()
    assert "not run" in table and table in capsys.readouterr().out
    assert Image.open(out / "context_horizon.png").format == "PNG"


def test_sweep_compares_each_direction_with_the_simulator(mw_run, tmp_path, capsys):
    out = tmp_path / "sw"
    assert (
        main(["study", "sweep", "--run", str(mw_run), "--seeds", "0", "--frames", "2", "--out", str(out), *FAST]) == 0
    )
    result = json.loads((out / "sweep.json").read_text())
    sweeps = result["sweeps"]
    assert [x["label"] for x in sweeps] == ["dx+", "dx-", "dy+", "dy-", "dz+", "dz-", "gripper close", "gripper open"]
    for x in sweeps:
        assert x["follows"] == (x["same"] < x["opposite"]) and isinstance(x["follows"], bool)
        assert len(x["per_seed"]) == 1 and x["per_seed"][0]["arm_pixels"] > 0
    assert all(x["separation"] > 0 for x in sweeps[:6])  # the arm moves differently either way
    assert result["followed"] == sum(x["follows"] for x in sweeps) and "arm-masked MSE" in result["distance"]
    sheet = Image.open(out / "sweep.png")
    assert sheet.format == "PNG" and sheet.height > sheet.width  # 16 rows of 3 frames
    assert "| dx+ |" in capsys.readouterr().out


def test_swap_reference_replays_the_swaps_in_the_simulator(mw_run):
    from wpe.data.actions import frame_actions
    from wpe.model.run import load_world_model
    from wpe.studies.fidelity import FidelityConfig, episode_view, fidelity
    from wpe.studies.metrics import frame_metrics
    from wpe.studies.swap_reference import (
        MAX_BLUR,
        SwapReferenceError,
        _blur,
        simulate_report,
        simulated_swaps,
        swap_reference,
        swapped_actions,
    )

    wm = load_world_model(mw_run)
    ds = open_dataset(_data(mw_run))
    episodes = [ds.load(i) for i in ds.episode_ids("train") + ds.episode_ids("test")]  # two reach scenes
    cfg = FidelityConfig(frames=3, sampler=SamplerConfig(context=2, horizon=1, ddim_steps=2, precision="fp32"))
    report = fidelity(wm, episodes, cfg)
    ref = swap_reference(wm, episodes, report)
    assert ref["pairs"] == 2 and ref["replay_state_error"] == 0.0
    assert ref["recording_vs_render/mse"] < 5e-3  # the recordings are lossy video of the same renders
    assert ref["swap_effect/moving_mse"] > 1e-4  # the other scene's actions move the arm elsewhere
    assert ref["perfect_model/action_sensitivity"] > 1.0
    assert all(len(v) == cfg.frames for v in ref["per_frame"].values())
    curve = ref["blur_curve"]
    assert [row["moving_mse"] for row in curve] == sorted(row["moving_mse"] for row in curve)  # more blur, more error
    assert 0 < ref["blurred_following_model/blur_sigma_at_target"] < MAX_BLUR  # the perfect model is above 2x
    assert all(0 <= v <= 1 for k, v in ref.items() if k.startswith("nearer_swap/"))
    # Scored on the simulator's own frames as the model's: its divergence is the swap's effect, its
    # swapped rollouts are nearer the swap's reality in every frame and its own ones in none.
    sim = simulate_report(wm, episodes, report)
    c = cfg.context
    exact = replace(report, generated=sim["own"][:, c:], swapped_generated=sim["swapped"])
    ideal = swap_reference(wm, episodes, exact, sim)
    assert ideal["model/divergence"] == pytest.approx(ideal["swap_effect/moving_mse"])
    assert ideal["nearer_swap/model_swapped"] == 1.0 and ideal["nearer_swap/model_own"] == 0.0
    # A "model" that is the simulator blurred by 1.5 px is matched by the blurred following model.
    k, n = wm.frame_skip, cfg.frames
    last = np.stack([ep.frames[(c - 1) * k] for ep in episodes])
    masks = np.stack([ep.masks[(c + np.arange(n)) * k] for ep in episodes])
    blurry = replace(exact, generated=_blur(sim["own"][:, c:], 1.5), swapped_generated=_blur(sim["swapped"], 1.5))
    blurry.model = frame_metrics(blurry.generated, report.true, last, masks, cfg.moving_threshold)
    blurry.swapped = frame_metrics(blurry.swapped_generated, report.true, last, masks, cfg.moving_threshold)
    matched = swap_reference(wm, episodes, blurry, sim)
    np.testing.assert_allclose(matched["per_frame"]["blurred_following_blur_sigma"], 1.5, atol=0.1)
    assert matched["blurred_following_model/moving_mse"] == pytest.approx(matched["model/moving_mse"], rel=0.02)
    assert matched["blurred_following_model/action_sensitivity"] == pytest.approx(
        blurry.summary()["action_sensitivity"], rel=0.02
    )
    assert report.partners == [1, 0]
    # The replayed actions are the per-step form of the frame actions fidelity gives the model:
    # the episode's own for the context frames, the partner's after.
    raw = swapped_actions(episodes[0], episodes[1], cfg, wm.frame_skip)
    raw = np.concatenate([raw, raw[-1:]])  # frame_actions reads a frame's actions from before it
    idx = np.arange(cfg.context + cfg.frames) * wm.frame_skip
    replayed = frame_actions(wm.normalizer(raw), wm.frame_skip)[idx]
    own_view, partner_view = episode_view(wm, episodes[0], cfg), episode_view(wm, episodes[1], cfg)
    np.testing.assert_allclose(replayed[: cfg.context], own_view.actions[: cfg.context], atol=1e-6)
    np.testing.assert_allclose(replayed[cfg.context :], partner_view.actions[cfg.context :], atol=1e-6)
    # An episode "swapped" with itself replays its own frames exactly; with another, the frames
    # part only after the context.
    own = simulated_swaps(wm, episodes, [(0, 0), (0, 1)], cfg)
    assert np.array_equal(own["swapped"][0], own["own"][0, cfg.context :])
    assert (own["swapped"][1] != own["own"][1, cfg.context :]).any()
    # The state check also covers a one-frame context (the switch at the reset).
    assert (
        simulated_swaps(wm, episodes, [(0, 1)], FidelityConfig(frames=3, sampler=SamplerConfig(context=1, horizon=1)))[
            "state_error"
        ][0]
        == 0
    )
    # A recording the simulator does not reproduce (here: the wrong seed) is refused by name.
    wrong = [episodes[0].__class__(**{**vars(episodes[0]), "seed": episodes[0].seed + 1}), episodes[1]]
    with pytest.raises(SwapReferenceError, match=f"does not reproduce episode {episodes[0].episode_id}"):
        swap_reference(wm, wrong, report)
    for c in (1, 2):  # also when the switch is the reset itself
        bad = simulated_swaps(
            wm, wrong, [(0, 1)], FidelityConfig(frames=3, sampler=SamplerConfig(context=c, horizon=1))
        )["state_error"][0]
        assert bad > 1e-3


def test_first_sigma_finds_the_blur_that_gives_an_error(mw_run):
    from wpe.studies.metrics import region_mse
    from wpe.studies.swap_reference import MAX_BLUR, _blur, _first_sigma

    ds = open_dataset(_data(mw_run))
    frames = ds.load(ds.episode_ids("train")[0]).frames[None, :8]  # real rendered frames
    region = np.ones(frames.shape[:-1], bool)

    def error(sigma: float) -> float:
        return float(np.nanmean(region_mse(_blur(frames, sigma), frames, region)))

    assert error(2.0) > error(1.0) > 0
    per_frame = _blur(frames, np.linspace(0, 3, frames.shape[1]))  # one sigma per frame
    for f, sigma in enumerate(np.linspace(0, 3, frames.shape[1])):
        assert np.array_equal(per_frame[:, f], _blur(frames[:, f], sigma))
    assert _first_sigma(error, error(2.0)) == pytest.approx(2.0, abs=0.05)
    assert _first_sigma(error, 0.0) == 0.0  # already that far: no blur
    assert _first_sigma(error, 1.0) == MAX_BLUR  # no blur is that far off


def test_swapped_rollouts_share_the_sampling_noise_of_their_own(mw_run):
    """An episode swapped with a copy of itself is rolled out exactly as under its own actions,
    also when an unpaired episode comes first (the swapped rollouts are not a shifted batch)."""
    from wpe.model.run import load_world_model
    from wpe.studies.fidelity import FidelityConfig, fidelity

    wm = load_world_model(mw_run)
    ds = open_dataset(_data(mw_run))
    first, second = (ds.load(i) for i in ds.episode_ids("train") + ds.episode_ids("test"))
    alone = replace(second, task="another-task")
    twin = replace(first, episode_id=first.episode_id + "-twin")
    report = fidelity(
        wm,
        [alone, first, twin],
        FidelityConfig(frames=3, sampler=SamplerConfig(context=2, horizon=1, ddim_steps=2, precision="fp32")),
    )
    assert report.paired == [1, 2] and report.partners == [2, 1]
    np.testing.assert_array_equal(report.swapped_generated, report.generated[[1, 2]])


def test_fidelity_config_needs_the_true_context_and_block_length():
    from wpe.studies.fidelity import FidelityConfig, FidelityError

    assert FidelityConfig().context == 4 and FidelityConfig().sampler.horizon == 1  # open loop, a frame per block
    for sampler in (SamplerConfig(horizon=1), SamplerConfig(context=2)):
        with pytest.raises(FidelityError, match="explicit sampler context"):
            FidelityConfig(sampler=sampler)
