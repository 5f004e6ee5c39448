"""The success classifier trains and judges on the device ``--device`` names, and records it."""

from __future__ import annotations

import torch
from reward_helpers import reach_dataset, run_cli

from wpe.data import open_dataset
from wpe.reward.classifier import ClassifierReward


def test_train_reward_records_its_device_and_the_reward_loads_there(tmp_path):
    data, ckpt = reach_dataset(tmp_path / "reach", n_train=24, n_test=4), tmp_path / "reward.safetensors"
    small = "--frames 2 --resolution 16 --width 8 --steps 2 --batch-size 8 --threads 1".split()
    assert run_cli(["train-reward", "--data", str(data), "--out", str(ckpt), *small, "--device", "cpu"]) == 0
    reward = ClassifierReward.load(ckpt, device="auto")  # no GPU here: auto is the CPU
    assert reward.meta["train"]["device"] == "cpu" and next(reward.net.parameters()).device == torch.device("cpu")
    ep = open_dataset(data).load("test/0001")
    assert 0.0 <= reward.judge(ep.frames, ep.instruction, ep.task).score <= 1.0
