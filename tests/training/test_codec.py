"""Codec training on a real (tiny) dataset: a fresh start and a warm start from another codec."""

from __future__ import annotations

import pytest
import torch
from safetensors.torch import load_file

from wpe.cli.main import main
from wpe.errors import WpeError
from wpe.model.codecs import IdentityCodec
from wpe.training.codec import CodecTrainConfig, train_codec

SMALL = dict(base_channels=8, latent_channels=4, batch_size=4, val_frames=16, val_every=100, precision="fp32")


def _weights(codec_dir) -> dict[str, torch.Tensor]:
    return load_file(str(codec_dir / "model.safetensors"))


def test_a_warm_start_trains_on_from_the_codec_it_names(grid_data, tmp_path):
    base = tmp_path / "base"
    first = train_codec(grid_data, base, CodecTrainConfig(steps=3, **SMALL), progress=False)
    # lr 0: a warm start keeps exactly the weights it started from, and so scores what they score.
    warm = tmp_path / "warm"
    again = train_codec(
        grid_data, warm, CodecTrainConfig(steps=2, lr=0.0, init_from=str(base), **SMALL), progress=False
    )
    assert again["val_psnr"] == first["val_psnr"]
    for name, w in _weights(base).items():
        assert torch.equal(_weights(warm)[name], w), name
    # trained on, it moves away from them; a fresh start with the same seed does not start there
    moved = train_codec(
        grid_data, tmp_path / "moved", CodecTrainConfig(steps=2, init_from=str(base), **SMALL), progress=False
    )
    fresh = train_codec(grid_data, tmp_path / "fresh", CodecTrainConfig(steps=2, **SMALL), progress=False)
    assert moved["val_psnr"] != first["val_psnr"] and fresh["val_psnr"] != moved["val_psnr"]
    assert moved["config"]["init_from"] == str(base)


def test_a_warm_start_from_another_architecture_is_refused_by_name(grid_data, tmp_path, capsys):
    base = tmp_path / "base"
    train_codec(grid_data, base, CodecTrainConfig(steps=1, **SMALL), progress=False)
    wider = {**SMALL, "base_channels": 16}
    with pytest.raises(WpeError, match="base_channels': 8.*cannot start the training of.*base_channels': 16"):
        train_codec(grid_data, tmp_path / "x", CodecTrainConfig(steps=1, init_from=str(base), **wider), progress=False)
    IdentityCodec().save(identity := tmp_path / "identity")
    with pytest.raises(WpeError, match="a codec IdentityCodec cannot start"):
        train_codec(
            grid_data, tmp_path / "y", CodecTrainConfig(steps=1, init_from=str(identity), **SMALL), progress=False
        )
    # the command line takes it, and refuses the same way
    args = ["train-codec", "--data", str(grid_data), "--out", str(tmp_path / "z"), "--steps", "1"]
    args += ["--base-channels", "16", "--latent-channels", "4", "--precision", "fp32", "--init-from", str(base)]
    assert main(args) == 2
    assert "cannot start the training of" in capsys.readouterr().err
