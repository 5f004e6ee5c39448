"""Start images in the WorldGym harness's layout: tasks, trials, instructions and clear refusals."""

import json

import numpy as np
import pytest
from PIL import Image

from wpe.evaluation.starts import StartImages, StartsError


def trial(root, name, instruction="put the carrot on the plate", size=(40, 30), value=0):
    root.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((*size, 3), value, np.uint8)).save(root / f"{name}.png")
    (root / f"{name}.json").write_text(json.dumps({"instruction": instruction, "partial_credit_criteria": "x"}))


def test_tasks_are_folders_and_episodes_cycle_through_their_trials_in_name_order(tmp_path):
    trial(tmp_path / "carrot", "b", value=20)
    trial(tmp_path / "carrot", "a", value=10)
    trial(tmp_path / "kitchen" / "eggplant", "t0", "put the eggplant in the pot", value=30)
    starts = StartImages(tmp_path)
    assert sorted(starts.tasks) == ["carrot", "kitchen/eggplant"]
    assert [starts.trial("carrot", i).image.name for i in range(3)] == ["a.png", "b.png", "a.png"]
    assert starts.trial("kitchen/eggplant", 5).instruction == "put the eggplant in the pot"
    frame = starts.frame("carrot", 1, 64, 48)
    assert frame.shape == (64, 48, 3) and frame.dtype == np.uint8 and (frame == 20).all()
    with pytest.raises(StartsError, match=r"no task 'plate'; its tasks are \['carrot', 'kitchen/eggplant'\]"):
        starts.trial("plate", 0)


def test_bad_start_directories_are_refused_naming_the_file(tmp_path):
    with pytest.raises(StartsError, match="nowhere: no such directory"):
        StartImages(tmp_path / "nowhere")
    with pytest.raises(StartsError, match="no start images"):
        StartImages(tmp_path)
    trial(tmp_path / "t", "a")
    (tmp_path / "t" / "a.json").unlink()
    with pytest.raises(StartsError, match=r"a.json: missing; every start image needs its JSON"):
        StartImages(tmp_path)
    (tmp_path / "t" / "a.json").write_text("{not json")
    with pytest.raises(StartsError, match="a.json: not JSON"):
        StartImages(tmp_path)
    (tmp_path / "t" / "a.json").write_text(json.dumps({"instruction": " "}))
    with pytest.raises(StartsError, match="a.json: expected an object with a non-empty string 'instruction'"):
        StartImages(tmp_path)
    (tmp_path / "t" / "a.json").write_text(json.dumps({"instruction": "go"}))
    (tmp_path / "t" / "a.png").write_bytes(b"not a png")
    with pytest.raises(StartsError, match="a.png: not a readable image"):
        StartImages(tmp_path).frame("t", 0, 8, 8)
