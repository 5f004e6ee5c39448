"""`wpe study data-size`: nested training subsets, and the study end to end on a tiny gridworld dataset."""

from __future__ import annotations

import json

import pytest
from PIL import Image

from wpe.cli.main import main
from wpe.collect import CollectConfig, collect
from wpe.data import open_dataset
from wpe.model.codecs import IdentityCodec
from wpe.training.config import TrainConfig, TrainingError, subset_episodes


@pytest.fixture(scope="module")
def grid_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasize")
    collect(
        CollectConfig(
            env="gridworld",
            tasks=("a", "b"),
            noise=(0.3,),
            episodes=8,
            max_steps=6,
            resolution=32,
            test_fraction=0.25,
            workers=1,
        ),
        root / "data",
        progress=False,
    )
    IdentityCodec().save(root / "codec")
    return root


def test_subsets_are_per_task_nested_and_never_empty(grid_data):
    ds = open_dataset(grid_data / "data")
    train = ds.episode_ids("train")
    tasks = {r.episode_id: r.task for r in ds.records()}
    small, half, full = (subset_episodes(ds, train, f, seed=0) for f in (0.01, 0.5, 1.0))
    assert full == train
    assert set(small) <= set(half) <= set(full)
    for task in ("a", "b"):
        n = sum(tasks[i] == task for i in train)
        assert sum(tasks[i] == task for i in small) == 1  # at least one per task
        assert sum(tasks[i] == task for i in half) == round(n / 2)
    assert subset_episodes(ds, train, 0.5, seed=1) != half  # the seed draws them
    with pytest.raises(TrainingError, match=r"train_fraction must be in \(0, 1\]"):
        TrainConfig(train_fraction=0)


def test_study_end_to_end_writes_table_and_plot_and_resumes(grid_data, capsys):
    out = grid_data / "study"
    args = [
        "study",
        "data-size",
        "--data",
        str(grid_data / "data"),
        "--codec",
        str(grid_data / "codec"),
        "--fractions",
        "0.5,1",
        "--steps",
        "2",
        "--batch-size",
        "2",
        "--clip-length",
        "4",
        "--context",
        "1",
        "--frames",
        "3",
        "--ddim-steps",
        "2",
        "--precision",
        "fp32",
        "--episodes-per-task",
        "1",
        "--out",
        str(out),
        "--model",
        json.dumps({"dim": 32, "depth": 1, "num_heads": 2, "patch_size": 8}),
    ]
    assert main(args) == 0
    result = json.loads((out / "data_size.json").read_text())
    rows = result["rows"]
    assert [r["fraction"] for r in rows] == [0.5, 1.0] and len(result["test_episodes"]) == 2
    assert (
        rows[0]["train_episodes"] < rows[1]["train_episodes"] == len(open_dataset(grid_data / "data").splits()["train"])
    )
    assert rows[0]["train_frames"] < rows[1]["train_frames"]
    for r in rows:
        assert r["train_steps"] == 2 and r["summary"]["model/mse"] > 0 and len(r["per_frame"]["model/mse"]) == 3
        config = json.loads((out / "runs" / f"fraction-{r['fraction']:g}" / "config.json").read_text())
        assert config["train"]["train_fraction"] == r["fraction"]
    assert "| 0.5 |" in (out / "data_size.md").read_text()
    assert Image.open(out / "data_size.png").format == "PNG"
    capsys.readouterr()
    assert main(args) == 0  # re-running trains nothing and scores the same
    again = json.loads((out / "data_size.json").read_text())
    assert [r["train_seconds"] for r in again["rows"]] == [r["train_seconds"] for r in rows]
    assert again["rows"][1]["summary"] == rows[1]["summary"]
    assert main([*args[:-2], "--lr", "1e-3", *args[-2:]]) == 2  # another recipe is not resumed silently
    assert "was trained with lr 8e-05; this study asks for lr 0.001" in capsys.readouterr().err
