"""The BC policy trains and runs on the device ``--device`` names, and its checkpoint records it."""

from __future__ import annotations

import json

import numpy as np
import torch

from wpe.cli.main import main
from wpe.collect import CollectConfig, collect
from wpe.policies.bc import BCPolicy


def test_train_policy_records_its_device_and_the_policy_loads_there(tmp_path):
    data, out = tmp_path / "grid", tmp_path / "bc"
    collect(
        CollectConfig(env="gridworld", tasks=("grid",), episodes=2, max_steps=12, resolution=32, workers=1),
        data,
        progress=False,
    )
    argv = ["train-policy", "--data", str(data), "--out", str(out), "--steps", "2", "--width", "8"]
    assert main([*argv, "--batch-size", "4", "--device", "cpu"]) == 0
    assert json.loads((out / "final.json").read_text())["config"]["device"] == "cpu"
    policy = BCPolicy(out, device="auto")  # no GPU here: auto is the CPU
    assert policy.device == torch.device("cpu") and next(policy.net.parameters()).device == policy.device
    frames = np.zeros((2, 32, 32, 3), np.uint8)
    assert policy.act(frames, "grid").shape == (policy.chunk, policy.action_dim)
