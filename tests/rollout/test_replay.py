"""`wpe replay`: world-model videos of recorded episodes, with their true labels, as a dataset."""

from __future__ import annotations

import json

import numpy as np

from wpe.cli.main import main
from wpe.data import open_dataset


def test_replay_writes_labelled_world_model_videos(grid_run, tmp_path, capsys):
    src = open_dataset(grid_run.parent / "grid")
    out = tmp_path / "replayed"
    args = ["replay", "--run", str(grid_run), "--data", str(src.path), "--out", str(out)]
    assert main([*args, "--precision", "fp32", "--ddim-steps", "2"]) == 0
    assert "2 episodes replayed" in capsys.readouterr().out
    # The provenance a resume must match: what replays have always recorded (sampler settings at
    # their defaults add nothing), so outputs started by earlier versions resume.
    provenance = json.loads((out / "meta.json").read_text())["provenance"]
    assert provenance == {"writer": "wpe replay", "run": str(grid_run.resolve()), "data": str(src.path),
                          "split": "test", "ddim_steps": 2, "precision": "fp32"}  # fmt: skip
    ds = open_dataset(out)
    truth = {r.episode_id: r for r in src.records() if r.split == "test"}
    assert {r.episode_id for r in ds.records()} == set(truth)
    for r in ds.records():
        ep = ds.load(r.episode_id)
        # 17 recorded frames at frame skip 2: the first frame and 8 generated ones; 2 actions per frame.
        assert ep.frames.shape == (9, 32, 32, 3) and ep.actions.shape == (9, 4)
        assert r.success == truth[r.episode_id].success and ds.info.fps == src.info.fps / 2
        # It starts from the true frame (both went through lossy H.264 once more or less).
        assert np.abs(ep.frames[0].astype(int) - src.load(r.episode_id).frames[0]).mean() < 3
    # Resumable: a second call replays nothing.
    assert main([*args, "--precision", "fp32", "--ddim-steps", "2"]) == 0
    assert "0 episodes replayed" in capsys.readouterr().out
