"""A render other than the default (zoom, goal marker) travels from `wpe collect` through a world
model trained on the data to every simulator that must match its frames."""

from __future__ import annotations

import numpy as np
import pytest

from tiny_runs import TINY, train_tiny
from wpe.cli.main import main
from wpe.data import open_dataset
from wpe.data.video import read_video
from wpe.evaluation.store import ResultStore
from wpe.model.run import read_config

RENDER = {"fovy": 25.0, "goal_marker": 0.05}


def _blue(frame: np.ndarray) -> int:
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((b > r + 60) & (b > g + 30)).sum())


def _collect(out, *flags: str) -> list[str]:
    args = ["collect", "--tasks", "reach-v3", "--episodes", "2", "--max-steps", "24", "--workers", "1"]
    return [*args, "--no-masks", "--test-fraction", "0.5", *flags, "--out", str(out)]


@pytest.fixture(scope="module")
def zoomed_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("render")
    assert main(_collect(root / "data", "--fovy", "25", "--goal-marker", "0.05")) == 0
    run = train_tiny(root / "data", root, clip_length=6, frame_skip=4, model_overrides={**TINY, "patch_size": 8})
    return root, run


def test_collect_records_the_render_and_a_resume_must_match_it(zoomed_run, tmp_path, capsys):
    root, _ = zoomed_run
    ds = open_dataset(root / "data")
    assert ds.info.render == RENDER
    assert {k: ds.provenance["collect"][k] for k in RENDER} == RENDER
    first = ds.load(ds.records()[0].episode_id).frames[0]
    assert _blue(first) > 0  # the goal sphere shows
    # The default render records nothing, as datasets from before it was an option.
    assert main(_collect(tmp_path / "plain")) == 0
    plain = open_dataset(tmp_path / "plain")
    assert plain.info.render == {} and "fovy" not in plain.provenance["collect"]
    assert _blue(plain.load(plain.records()[0].episode_id).frames[0]) == 0
    assert main([*_collect(tmp_path / "plain"), "--goal-marker", "0.05"]) == 2
    assert "existing dataset was made with" in capsys.readouterr().err
    # Nor does a world model train on frames of two renders.
    with pytest.raises(Exception, match="render="):
        train_tiny([root / "data", tmp_path / "plain"], tmp_path, clip_length=6, frame_skip=4)


def test_the_world_model_carries_the_render_to_its_evaluations(zoomed_run, mw_run, tmp_path):
    _, run = zoomed_run
    assert read_config(run).data.render == RENDER
    store = tmp_path / "results.db"
    common = ["--policy", "random:", "--tasks", "reach-v3", "--episodes", "1", "--max-steps", "8", "--store"]
    # No --fovy or --goal-marker: the world model's start frames are rendered as its training data.
    judge = f"classifier:{mw_run['classifier']}"
    assert main(["evaluate", "--env", f"worldmodel:{run}", "--reward", judge, *common, str(store)]) == 0
    with ResultStore(store) as s:
        (row,) = s.results()
        settings = s.run_settings("eval", row.key.env, row.key.reward)
    assert settings["fovy"] == 25.0 and settings["goal_marker"] == 0.05
    assert _blue(read_video(store.parent / row.video)[0]) > 0
    # A true evaluation asked for the same render records it with its episodes.
    flags = ["--fovy", "25", "--goal-marker", "0.05", "--record", str(tmp_path / "true")]
    assert main(["evaluate", "--env", "metaworld", *flags, *common, str(tmp_path / "true.db")]) == 0
    recorded = open_dataset(tmp_path / "true")
    assert recorded.info.render == RENDER
    assert recorded.provenance["goal_marker"] == 0.05
