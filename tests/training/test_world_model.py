"""World-model training on a real (tiny) dataset: checkpoints, exact resume, bad input, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from tiny_runs import TINY, tiny_train_config
from wpe.errors import WpeError
from wpe.model.run import CheckpointError, WorldModel, latest_checkpoint, load_world_model
from wpe.studies.validation import FidelityValidation
from wpe.training.checkpoint import export_run
from wpe.training.config import TrainConfig, TrainingError
from wpe.training.world_model import train


def _cfg(**kw) -> TrainConfig:
    return tiny_train_config(
        **{
            "steps": 4,
            "clip_length": 4,
            "frame_skip": 2,
            "val_every": 4,
            "val_context": 2,
            "val_frames": 2,
            "val_episodes": TrainConfig.val_episodes,
            **kw,
        }  # fmt: skip
    )


def _weights(run: Path, name: str = "model") -> dict[str, torch.Tensor]:
    return load_file(str(latest_checkpoint(run) / f"{name}.safetensors"))


def test_train_writes_a_loadable_run(grid_data, identity_codec, tmp_path):
    run = tmp_path / "run"
    metrics = train(
        grid_data,
        identity_codec,
        run,
        _cfg(),
        cache_dir=tmp_path / "cache",
        progress=False,
        validate=FidelityValidation(grid_data),
    )
    assert {"train/loss", "val/mse", "val/mse_repeat_last"} <= set(metrics)
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["data"]["frame_skip"] == 2 and cfg["model"]["action_dim"] == 4 and cfg["model"]["max_frames"] == 4
    assert (run / "samples" / "step-00000004.mp4").is_file()
    assert list((run / "tensorboard").iterdir()), "no TensorBoard events"
    wm = load_world_model(run)
    assert wm.step == 4 and wm.frame_skip == 2 and wm.action_dim == 2
    # The validation scored the EMA weights: scoring the saved EMA again gives the same figures, and
    # each figure is the one its name says (the ratio is model over repeat-last-frame).
    again = FidelityValidation(grid_data)(wm, 4, tmp_path / "again")
    assert again == {k: v for k, v in metrics.items() if k.startswith("val/")}
    assert again["val/mse_ratio"] == pytest.approx(again["val/mse"] / again["val/mse_repeat_last"], rel=1e-6)
    # latents were cached: a second run with the same codec and data reads them back
    assert len(list((tmp_path / "cache").glob("*.safetensors"))) == 1

    # An export keeps only the EMA weights, in bf16, and loads like the run (weights cast back).
    shipped = export_run(run, tmp_path / "shipped", "bf16")
    assert sorted(p.name for p in (shipped / "checkpoints").rglob("*.safetensors")) == ["ema.safetensors"]
    exported = load_world_model(shipped)
    assert exported.step == 4 and exported.config.model == wm.config.model
    assert exported.config.data.path is None and not exported.config.data.paths  # this machine's paths do not travel
    assert wm.config.data.path is not None
    for (name, a), b in zip(wm.model.state_dict().items(), exported.model.state_dict().values()):
        assert b.dtype == a.dtype and torch.equal(b, a.to(torch.bfloat16).to(a.dtype)), name
    with pytest.raises(CheckpointError, match="no 'model' weights"):
        load_world_model(shipped, weights="model")


@pytest.mark.parametrize("dropout", [0.0, 0.3])
def test_resume_continues_exactly(grid_data, identity_codec, tmp_path, dropout):
    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    # Validation runs between the steps (here at 2 and 4) and must not disturb them.
    kw = dict(cache_dir=None, progress=False, validate=FidelityValidation(grid_data))
    train(grid_data, identity_codec, straight, _cfg(steps=4, val_every=2, action_dropout=dropout), **kw)
    train(grid_data, identity_codec, resumed, _cfg(steps=2, val_every=2, action_dropout=dropout), **kw)
    train(grid_data, identity_codec, resumed, _cfg(steps=4, val_every=2), resume=True, **kw)
    # The raw weights, and the EMA ones that sampling uses: a resume must restore the average too.
    for name in ("model", "ema"):
        a, b = _weights(straight, name), _weights(resumed, name)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"{name}: {k}")
    # The EMA differs from the raw weights and moved after the resume (else the check above would be idle).
    ema, raw = _weights(straight, "ema"), _weights(straight)
    ema_at_2 = load_file(str(resumed / "checkpoints" / "step-00000002" / "ema.safetensors"))  # the first leg's
    assert any(not torch.equal(ema[k], raw[k]) for k in ema) and any(not torch.equal(ema[k], ema_at_2[k]) for k in ema)


class Recording:
    """A validation that records its calls and returns fixed scores."""

    def __init__(self, scores: dict[str, float]):
        self.scores, self.calls = scores, []

    def __call__(self, wm: WorldModel, step: int, run: Path) -> dict[str, float]:
        self.calls.append((step, run, wm.step, wm.model.training, wm.config.train["val_every"]))
        return self.scores


def test_validation_is_injected_and_called_every_val_every_steps_and_at_the_end(
    grid_data, identity_codec, tmp_path, capsys
):
    run = tmp_path / "run"
    validate = Recording({"val/score": 0.25})
    metrics = train(
        grid_data, identity_codec, run, _cfg(steps=5, val_every=2), cache_dir=None, progress=False, validate=validate
    )
    # with the EMA weights (a frozen eval-mode copy) at that step and the run's recipe
    assert validate.calls == [(s, run, s, False, 2) for s in (2, 4, 5)]
    assert metrics["val/score"] == 0.25 and "train/loss" in metrics
    assert capsys.readouterr().out.splitlines().count("step 4: val/score 0.25000") == 1
    # A resume validates on the same schedule; the recipe in force is the run's own.
    resumed = Recording({})
    metrics = train(
        grid_data,
        identity_codec,
        run,
        _cfg(steps=8, val_every=3),
        resume=True,
        cache_dir=None,
        progress=False,
        validate=resumed,
    )
    assert [c[0] for c in resumed.calls] == [6, 8] and resumed.calls[0][4] == 2
    assert "val/score" not in metrics and "step 6:" not in capsys.readouterr().out  # nothing scored, nothing logged
    assert not (run / "samples").exists(), "samples are the validation's to write"


def test_non_finite_loss_stops_and_keeps_the_last_good_checkpoint(grid_data, identity_codec, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(
        TrainingError, match=r"loss is .* at step \d+; stopped before the update; the last good checkpoint \(step \d+\)"
    ) as e:
        train(
            grid_data,
            identity_codec,
            run,
            _cfg(steps=50, lr=1e30, ckpt_every=1, val_every=1000),
            cache_dir=None,
            progress=False,
        )
    bad_step = int(str(e.value).split(" at step ")[1].split(";")[0])
    kept = latest_checkpoint(run)
    assert kept.name == f"step-{bad_step:08d}", "the checkpoint of the last finite step is kept"
    assert all(torch.isfinite(v).all() for v in _weights(run).values())


def test_bad_input(grid_data, identity_codec, tmp_path):
    with pytest.raises(WpeError, match="needs 47 dataset frames"):
        train(grid_data, identity_codec, tmp_path / "a", _cfg(clip_length=24), cache_dir=None, progress=False)
    with pytest.raises(WpeError, match="no episodes in split 'val'"):
        train(grid_data, identity_codec, tmp_path / "b", _cfg(train_split="val"), cache_dir=None, progress=False)
    run = tmp_path / "c"
    train(grid_data, identity_codec, run, _cfg(steps=1), cache_dir=None, progress=False)
    with pytest.raises(TrainingError, match="already holds a run"):
        train(grid_data, identity_codec, run, _cfg(steps=1), cache_dir=None, progress=False)
    with pytest.raises(CheckpointError, match="nothing to resume"):
        train(grid_data, identity_codec, tmp_path / "d", _cfg(), resume=True, cache_dir=None, progress=False)


def test_resume_refuses_data_of_another_resolution(grid_data, identity_codec, tmp_path):
    from wpe.collect import CollectConfig, collect

    other = tmp_path / "grid64"
    collect(
        CollectConfig(env="gridworld", tasks=("g",), episodes=2, max_steps=12, resolution=64, workers=1),
        other,
        progress=False,
    )
    run = tmp_path / "run"
    train(grid_data, identity_codec, run, _cfg(steps=1), cache_dir=None, progress=False)
    with pytest.raises(CheckpointError, match="dataset height is 64, but the run was trained with 32"):
        train(other, identity_codec, run, _cfg(steps=2), resume=True, cache_dir=None, progress=False)


@pytest.mark.slow
def test_two_process_ddp_on_cpu_stays_in_sync(grid_data, identity_codec, tmp_path):
    run = tmp_path / "ddp"
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node",
        "2",
        "--master_port",
        "29517",
        "-m",
        "wpe.cli.main",
        "train",
        "--data",
        str(grid_data),
        "--codec",
        str(identity_codec),
        "--out",
        str(run),
        "--steps",
        "3",
        "--batch-size",
        "2",
        "--clip-length",
        "4",
        "--precision",
        "fp32",
        "--ckpt-every",
        "1",
        "--val-every",
        "100",
        "--model",
        json.dumps(TINY),
        "--no-cache",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    # each checkpoint compared the ranks' parameter sums and raised if they differed
    state = torch.load(latest_checkpoint(run) / "state.pt", weights_only=True)
    assert state["step"] == 3 and len(state["generators"]) == 2
    assert not torch.equal(state["generators"][0], state["generators"][1]), "ranks must draw different noise"


def test_fine_tune_starts_from_another_run_on_several_datasets(grid_data, identity_codec, tmp_path):
    base = tmp_path / "base"
    train(grid_data, identity_codec, base, _cfg(), cache_dir=None, progress=False)
    tuned = tmp_path / "tuned"
    # lr 0: the fine-tuned weights stay exactly the ones it started from.
    train(
        [grid_data, grid_data],
        identity_codec,
        tuned,
        _cfg(steps=2, lr=0.0, init_from=str(base), val_every=100),
        cache_dir=tmp_path / "cache",
        progress=False,
    )
    a, b = json.loads((base / "config.json").read_text()), json.loads((tuned / "config.json").read_text())
    assert b["model"] == a["model"] and b["data"]["action_norm"] == a["data"]["action_norm"]
    assert len(b["data"]["paths"]) == 2
    for name, w in _weights(base).items():
        assert torch.equal(_weights(tuned)[name], w), name
    with pytest.raises(WpeError, match="do not fit the model"):
        train(
            grid_data,
            identity_codec,
            tmp_path / "bad",
            _cfg(clip_length=3, init_from=str(base)),
            cache_dir=None,
            progress=False,
        )


def test_a_warm_start_takes_another_runs_weights_onto_a_codec_of_its_own(grid_data, identity_codec, tmp_path):
    from wpe.model.codecs import ConvAutoencoder

    torch.manual_seed(0)  # two random codecs: latents of one shape, not the same latents
    ConvAutoencoder(4, 4, 8).save(old := tmp_path / "old_codec")
    ConvAutoencoder(4, 4, 8).save(new := tmp_path / "new_codec")
    base = tmp_path / "base"
    train(grid_data, old, base, _cfg(), cache_dir=None, progress=False)
    warm = tmp_path / "warm"
    train(
        grid_data, new, warm, _cfg(steps=2, lr=0.0, init_from=str(base), val_every=100), cache_dir=None, progress=False
    )
    for name, w in _weights(base).items():
        assert torch.equal(_weights(warm)[name], w), name
    assert (
        json.loads((warm / "config.json").read_text())["model"]
        == json.loads((base / "config.json").read_text())["model"]
    )
    kept = load_file(str(warm / "codec" / "model.safetensors"))  # the run samples with the codec it trained on
    for name, w in load_file(str(new / "model.safetensors")).items():
        assert torch.equal(kept[name], w), name
    assert not torch.equal(kept["encoder.0.weight"], load_file(str(old / "model.safetensors"))["encoder.0.weight"])
    with pytest.raises(TrainingError, match=f"{identity_codec}: its latents are 3x32x32, the model takes 4x8x8"):
        train(grid_data, identity_codec, tmp_path / "bad", _cfg(init_from=str(base)), cache_dir=None, progress=False)


def test_action_dropout_withholds_that_share_of_frame_actions(grid_data, identity_codec, tmp_path, monkeypatch):
    from wpe.model.dit import DiT

    kept: list[torch.Tensor] = []
    forward = DiT.forward

    def recording(self, x, t, actions, action_mask=None):
        if self.training:
            kept.append(torch.ones(x.shape[:2], dtype=torch.bool) if action_mask is None else action_mask.cpu())
        return forward(self, x, t, actions, action_mask)

    monkeypatch.setattr(DiT, "forward", recording)
    train(
        grid_data,
        identity_codec,
        tmp_path / "run",
        _cfg(steps=30, batch_size=4, val_every=100, action_dropout=0.4),
        cache_dir=None,
        progress=False,
    )
    share = 1 - torch.cat(kept).float().mean().item()
    assert len(kept) == 30 and 0.25 < share < 0.55  # 480 frames drawn at p = 0.4


def test_action_guidance_needs_a_model_trained_with_action_dropout(grid_data, identity_codec, tmp_path):
    from wpe.rollout.config import SamplerConfig
    from wpe.rollout.sampler import WindowSampler

    plain, dropped = tmp_path / "plain", tmp_path / "dropped"
    train(grid_data, identity_codec, plain, _cfg(steps=2, val_every=100), cache_dir=None, progress=False)
    train(
        grid_data,
        identity_codec,
        dropped,
        _cfg(steps=2, val_every=100, action_dropout=0.2),
        cache_dir=None,
        progress=False,
    )
    guided = SamplerConfig(context=2, horizon=1, action_guidance=2.0)
    assert json.loads((dropped / "config.json").read_text())["train"]["action_dropout"] == 0.2
    assert WindowSampler.for_world_model(load_world_model(dropped), guided).guided
    WindowSampler.for_world_model(load_world_model(plain), SamplerConfig(context=2, horizon=1))  # w = 1 always works
    with pytest.raises(ValueError, match="action_guidance 2.0 needs a world model trained with action dropout"):
        WindowSampler.for_world_model(load_world_model(plain), guided)
    with pytest.raises(TrainingError, match=r"action_dropout must be in \[0, 1\), got 1"):
        _cfg(action_dropout=1)
