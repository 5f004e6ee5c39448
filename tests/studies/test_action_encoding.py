"""`wpe study action-encoding`: the square-position score on real gridworld frames, and the whole
study end to end on tiny settings."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from wpe.cli.main import main
from wpe.sim.gridworld import GridWorld, GridWorldConfig
from wpe.studies.action_encoding import ActionEncodingStudyConfig, ActionEncodingStudyError, position_errors, score


def _frames(grid: GridWorldConfig, positions: list) -> tuple[np.ndarray, np.ndarray]:
    """Rendered frames (T, H, W, 3) with the squares at ``positions`` (T, n, 2), and the true positions."""
    env = GridWorld(grid)
    env.reset(0)
    frames, truth = [], []
    for pos in positions:
        env._pos[:] = pos
        obs = env._observe()
        frames.append(obs.frame)
        truth.append(obs.state[: 2 * grid.n_squares].reshape(grid.n_squares, 2))
    return np.stack(frames), np.stack(truth).astype(np.float64)


def test_position_error_on_rendered_frames():
    grid = GridWorldConfig(n_squares=3)
    frames, truth = _frames(grid, [[[10, 12], [30, 40], [50, 5]], [[20, 20], [40, 28], [4, 44]]])
    error, missed = position_errors(frames, truth, grid)
    assert error.shape == (2, 3) and not missed.any()
    np.testing.assert_array_equal(error, 0.0)

    # The frames drawn 3 px right and 4 px down: every square is 5 px off.
    shifted = np.zeros_like(frames)
    shifted[:, 4:, 3:] = frames[:, :-4, :-3]
    error, missed = position_errors(shifted, truth, grid)
    np.testing.assert_allclose(error, 5.0)

    # Square 1 erased from frame 0: a miss, scored as the frame diagonal; the others are unaffected.
    erased = frames.copy()
    erased[0, 40:48, 30:38] = 0
    error, missed = position_errors(erased, truth, grid)
    assert missed.tolist() == [[False, True, False], [False, False, False]]
    assert error[0, 1] == pytest.approx(64 * math.sqrt(2)) and error[0, [0, 2]].tolist() == [0, 0]

    # Episodes (B, T): mean over squares and frames, SE over episodes, per-frame curve, miss rate.
    s = score(np.stack([erased, shifted]), np.stack([truth, truth]), grid)
    per_episode = np.array([64 * math.sqrt(2) / 6, 5.0])
    assert s["position_error"] == pytest.approx(per_episode.mean())
    assert s["position_error_se"] == pytest.approx(per_episode.std(ddof=1) / math.sqrt(2))
    np.testing.assert_allclose(s["per_frame"], [(64 * math.sqrt(2) + 15) / 6, 5.0 / 2])
    assert s["miss_rate"] == pytest.approx(1 / 12) and s["found_error"] == pytest.approx(30 / 11)


def test_bad_settings_fail_before_any_work():
    with pytest.raises(ActionEncodingStudyError, match=r"encodings must be a non-empty list of \['linear'"):
        ActionEncodingStudyConfig(encodings=("linear", "text"))
    with pytest.raises(ActionEncodingStudyError, match="exceeds the episodes' 31 frames"):
        ActionEncodingStudyConfig(frames=40)
    with pytest.raises(ValueError, match="action_bins must be >= 2"):
        ActionEncodingStudyConfig(action_bins=1)


TINY = [
    "--squares",
    "1,2",
    "--episodes",
    "5",
    "--max-steps",
    "6",
    "--resolution",
    "32",
    "--steps",
    "2",
    "--batch-size",
    "2",
    "--clip-length",
    "3",
    "--dim",
    "32",
    "--depth",
    "1",
    "--num-heads",
    "2",
    "--patch-size",
    "8",
    "--frames",
    "4",
    "--ddim-steps",
    "2",
    "--precision",
    "fp32",
    "--workers",
    "1",
    "--test-episodes",
    "2",
]


def test_study_end_to_end_writes_json_table_and_plot_and_resumes(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["study", "action-encoding", "--out", str(out), *TINY]) == 0
    result = json.loads((out / "action_encoding.json").read_text())
    assert [e["n_squares"] for e in result["squares"]] == [1, 2]
    assert result["miss_error_px"] == pytest.approx(32 * math.sqrt(2))
    keys = {"position_error", "position_error_se", "per_frame", "miss_rate", "found_error"}
    for entry in result["squares"]:
        assert list(entry["encodings"]) == ["linear", "bins", "digits"]
        assert len(entry["test_episodes"]) == 3  # 2 expert noise levels + random, 1 test scene each
        for x in [*entry["encodings"].values(), entry["baseline"], entry["true_frames"]]:
            assert keys <= set(x) and len(x["per_frame"]) == 4
            assert all(
                math.isfinite(v) for v in [x["position_error"], x["position_error_se"], x["miss_rate"], *x["per_frame"]]
            )
        for x in entry["encodings"].values():
            assert x["train_steps"] == 2 and x["train_seconds"] > 0 and x["params"] > 0 and math.isfinite(x["mse"])
        # digits and bins tables: more parameters than the linear map, different per encoding
        params = [x["params"] for x in entry["encodings"].values()]
        assert len(set(params)) == 3
        assert entry["true_frames"]["position_error"] < 1.0  # the measurement is near exact on true frames
    models = json.loads((out / "runs" / "n2-digits" / "config.json").read_text())["model"]
    assert models["action_encoding"] == "digits" and models["action_dim"] == 4
    table = (out / "action_encoding.md").read_text()
    assert "| 2 | digits |" in table and "repeat first frame" in table and "true frames" in table
    assert Image.open(out / "action_encoding.png").format == "PNG"
    assert "wrote" in capsys.readouterr().out

    # Re-running trains nothing (every run has its steps) and scores the same.
    assert main(["study", "action-encoding", "--out", str(out), *TINY]) == 0
    again = json.loads((out / "action_encoding.json").read_text())
    for a, b in zip(result["squares"], again["squares"]):
        for enc in a["encodings"]:
            assert b["encodings"][enc]["train_seconds"] == a["encodings"][enc]["train_seconds"]
            assert b["encodings"][enc]["per_frame"] == a["encodings"][enc]["per_frame"]

    # A run started with another recipe is not resumed with this one.
    assert main(["study", "action-encoding", "--out", str(out), *TINY, "--lr", "1e-3"]) == 2
    assert "runs/n1-linear was trained with lr 0.0005; this study asks for lr 0.001" in capsys.readouterr().err
