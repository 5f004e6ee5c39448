"""World-model training on a CUDA GPU (skipped without one): the step runs there, its noise is
drawn there, and the run records the device so that a CPU resume is refused."""

import json

import pytest
import torch

from tiny_runs import tiny_train_config
from wpe.model.run import latest_checkpoint
from wpe.training.config import TrainingError
from wpe.training.world_model import train

pytestmark = [pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")]


@pytest.mark.parametrize("precision", ["bf16", "fp32"])
def test_training_steps_on_cuda(grid_data, identity_codec, tmp_path, precision):
    run = tmp_path / "run"
    cfg = tiny_train_config(steps=3, clip_length=4, frame_skip=2, precision=precision, device="cuda")
    metrics = train(grid_data, identity_codec, run, cfg, cache_dir=None, progress=False)
    assert torch.isfinite(torch.tensor(metrics["train/loss"]))
    assert json.loads((run / "config.json").read_text())["train"]["device"] == "cuda"
    state = torch.load(latest_checkpoint(run) / "state.pt", weights_only=True)
    assert state["generators"][0].numel() == torch.Generator(device="cuda").get_state().numel()  # a CUDA stream
    with pytest.raises(TrainingError, match="trained on cuda and would resume on cpu"):
        train(grid_data, identity_codec, run, tiny_train_config(steps=4, device="cpu"), resume=True, cache_dir=None)
