"""The typed run config reads every run written before it existed, and writes the same layout."""

import json
import shutil
from pathlib import Path

import pytest

from wpe.data.actions import ActionNormalizer
from wpe.model.run import CheckpointError, RunConfig, load_world_model, read_config

SHIPPED = Path(__file__).resolve().parents[2] / "artifacts" / "metaworld-5" / "world_model"
PREVIOUS_FORMAT = Path(__file__).resolve().parents[1] / "data" / "previous_format" / "world_model_config.json"

# config.json as the first wpe releases wrote it: no camera, action names, paths or action encoding.
OLD = {
    "format": "wpe-world-model",
    "version": 1,
    "model": {
        "in_channels": 3,
        "latent_size": 32,
        "patch_size": 4,
        "dim": 32,
        "depth": 1,
        "num_heads": 2,
        "mlp_ratio": 4.0,
        "action_dim": 4,
        "max_frames": 6,
    },
    "schedule": {"num_timesteps": 1000, "start": -3.0, "end": 3.0, "tau": 1.0},
    "data": {
        "path": "/data/grid",
        "fps": 10.0,
        "height": 32,
        "width": 32,
        "action_dim": 2,
        "frame_skip": 2,
        "action_norm": {"mean": [0.0, 0.1], "std": [1.0, 0.5]},
        "action_low": [-1.0, -1.0],
        "action_high": [1.0, 1.0],
    },
    "codec": "codec",
    "train": {"preset": "cpu", "steps": 2, "lr": 8e-05},
}


def test_a_run_written_by_the_previous_format_loads(tmp_path):
    """The suite's world model until 2026-12-21 was exported before RunConfig existed (config.json
    by hand-built dict, kept in tests/data): with it, the shipped weights load as before."""
    run = tmp_path / "world_model"
    shutil.copytree(SHIPPED, run)
    shutil.copyfile(PREVIOUS_FORMAT, run / "config.json")
    raw = json.loads((run / "config.json").read_text())
    cfg = read_config(run)
    assert cfg.model.dim == raw["model"]["dim"] and cfg.model.action_encoding == "linear"
    assert (
        cfg.data.frame_skip == 4
        and cfg.data.camera == "corner2"
        and cfg.data.action_names == ("dx", "dy", "dz", "gripper")
    )
    assert cfg.data.action_norm == ActionNormalizer(
        tuple(raw["data"]["action_norm"]["mean"]), tuple(raw["data"]["action_norm"]["std"])
    )
    assert cfg.action_dropout == 0.0 and cfg.train["init_from"] == "runs/wm_mw5"
    wm = load_world_model(run)
    assert wm.frame_skip == 4 and wm.action_dim == 4 and wm.step == 1500
    # Written back, it is the same JSON but for the keys the old writer left out.
    again = cfg.to_json()
    parts = ("model", "data", "schedule")
    assert {k: again[k] for k in raw if k not in parts} == {k: raw[k] for k in raw if k not in parts}
    for part in parts:
        assert {k: again[part][k] for k in raw[part]} == raw[part]


def test_older_configs_get_defaults_and_round_trip():
    cfg = RunConfig.from_json(OLD)
    assert cfg.data.camera is None and cfg.data.action_names == () and cfg.data.paths == ()
    assert cfg.data.action_low == (-1.0, -1.0) and cfg.model.action_bins == 21
    assert RunConfig.from_json(json.loads(json.dumps(cfg.to_json()))) == cfg


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d: d.pop("model"), "missing field 'model'"),
        (lambda d: d["data"].pop("frame_skip"), "frame_skip"),
        (lambda d: d["data"].update(colour="red"), "colour"),
        (lambda d: d.update(version=2), "version 2"),
    ],
)
def test_bad_configs_are_refused_by_name(change, message):
    raw = json.loads(json.dumps(OLD))
    change(raw)
    with pytest.raises(CheckpointError, match=message):
        RunConfig.from_json(raw, "RUN/config.json")
