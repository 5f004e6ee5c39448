"""validate-reward: agreement numbers against hand-computed values, unknowns, two dataset columns."""

from __future__ import annotations

import json
from collections.abc import Sequence

import numpy as np
import pytest
from reward_helpers import GREEN, RED, colour_video, episode, run_cli, write_dataset

from wpe.data import Episode
from wpe.errors import DatasetError
from wpe.reward import RewardModel, Verdict
from wpe.reward.validate import agreement, format_table, validate_reward

LABELS = [True, True, True, False, False, False, True, False, True, False]
PREDS = [True, False, None, False, True, False, True, None, True, False]


class TableReward(RewardModel):
    """Verdicts looked up by episode id: a reward whose every answer the test fixes."""

    spec = "table"

    def __init__(self, table: dict[str, bool | None]):
        self.table = table

    def judge(self, frames: np.ndarray, instruction: str, task: str = "") -> Verdict:
        raise AssertionError("validation judges episodes")

    def judge_episodes(self, episodes: Sequence[Episode]) -> list[Verdict]:
        return [Verdict(self.table[ep.episode_id]) for ep in episodes]


def test_agreement_matches_hand_computed_values():
    a = agreement(LABELS, PREDS, group_size=4)
    # decided: TP at 0, 6, 8; FN at 1; TN at 3, 5, 9; FP at 4; unknown at 2 (positive), 7 (negative)
    assert a["confusion"] == {"tp": 3, "fn": 1, "tn": 3, "fp": 1}
    assert (a["episodes"], a["decided"], a["unknown"], a["unknown_positive"], a["unknown_negative"]) == (10, 8, 2, 1, 1)
    assert a["accuracy"]["value"] == 6 / 8 and a["accuracy_unknown_as_wrong"]["value"] == 6 / 10
    assert a["tpr"]["value"] == a["tnr"]["value"] == 3 / 4 and a["fpr"]["value"] == a["fnr"]["value"] == 1 / 4
    # groups [0:4], [4:8], [8:10]: accuracy 2/3, 2/3, 1 -> SE 1/9; TPR 1/2, 1, 1 -> SE 1/6 (and alike)
    assert a["groups"] == 3 and a["accuracy"]["se"] == pytest.approx(1 / 9)
    for name in ("tpr", "tnr", "fpr", "fnr", "accuracy_unknown_as_wrong"):
        assert a[name]["se"] == pytest.approx(1 / 6), name


def test_unknowns_are_never_successes_and_undefined_rates_are_none():
    a = agreement([True, False], [None, None])
    assert a["confusion"] == {"tp": 0, "fn": 0, "tn": 0, "fp": 0} and a["unknown"] == 2
    assert a["accuracy"]["value"] is None and a["accuracy_unknown_as_wrong"]["value"] == 0.0
    b = agreement([True] * 3, [True] * 3, group_size=8)
    assert b["tnr"] == {"value": None, "se": None} and b["tpr"] == {"value": 1.0, "se": None}  # one group: no SE


def test_validate_dataset_on_a_tiny_fixed_set(tmp_path):
    eps = [(f"test/{i:02d}", episode(colour_video(GREEN, t=4), y, task=f"t{i % 2}")) for i, y in enumerate(LABELS)]
    eps += [("test/99", episode(colour_video(GREEN, t=4), None)), ("train/00", episode(colour_video(RED, t=4), False))]
    data = write_dataset(tmp_path / "tiny", eps)
    reward = TableReward({f"test/{i:02d}": p for i, p in enumerate(PREDS)})
    out = tmp_path / "res.json"
    res = validate_reward(reward, [data], split="test", group_size=4, out=out)
    col = res["columns"][0]
    assert (col["episodes_in_split"], col["unlabelled"], col["episodes"]) == (11, 1, 10)
    assert col["confusion"] == agreement(LABELS, PREDS)["confusion"] and col["accuracy"]["se"] == pytest.approx(1 / 9)
    # per task: t0 = episodes 0,2,4,6,8 -> correct 0,6,8, unknown 2; t1 = 1,3,5,7,9 -> correct 3,5,9, unknown 7
    # and its rates: t0 finds its 3 decided successes and calls its 1 failure a success, t1 the reverse
    assert col["per_task"] == {
        "t0": {"episodes": 5, "correct": 3, "unknown": 1, "tp": 3, "fn": 0, "tn": 0, "fp": 1, "tpr": 1.0, "fpr": 1.0},
        "t1": {"episodes": 5, "correct": 3, "unknown": 1, "tp": 0, "fn": 1, "tn": 3, "fp": 0, "tpr": 0.0, "fpr": 0.0},
    }
    table = format_table(res).splitlines()
    assert [line.split()[-3:] for line in table if "TPR / FPR" in line] == [["3/3", "/", "1/1"], ["0/1", "/", "0/3"]]
    assert json.loads(out.read_text())["columns"][0]["confusion"] == col["confusion"]
    assert [v["success"] for v in col["verdicts"]] == PREDS
    with pytest.raises(DatasetError, match="no episodes in split 'val'"):
        validate_reward(reward, [data], split="val")


def test_cli_prints_real_and_generated_side_by_side(tmp_path, capsys):
    real = write_dataset(tmp_path / "real", [(f"test/{i}", episode(colour_video(GREEN), True)) for i in range(3)])
    gen = write_dataset(tmp_path / "generated", [(f"test/{i}", episode(colour_video(RED), i == 0)) for i in range(5)])
    out = tmp_path / "out" / "oracle.json"
    argv = ["validate-reward", "--reward", "oracle", "--data", str(real), "--data", str(gen), "--out", str(out)]
    assert run_cli(argv) == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if "real" in line and "generated" in line)
    assert header.index("real") < header.index("generated")
    res = json.loads(out.read_text())
    assert [c["episodes"] for c in res["columns"]] == [3, 5] and res["reward"] == "oracle"
    assert all(c["accuracy"]["value"] == 1.0 and c["unknown"] == 0 for c in res["columns"])
    assert res["columns"][1]["confusion"] == {"tp": 1, "fn": 0, "tn": 4, "fp": 0}
