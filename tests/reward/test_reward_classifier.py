"""The learned success classifier: training to well above chance, calibration, threshold, checkpoints."""

from __future__ import annotations

import json
import pickle
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from reward_helpers import TASKS, reach_dataset, reach_video, run_cli

from wpe.data import open_dataset
from wpe.data.formats import open_datasets
from wpe.errors import DatasetError
from wpe.reward import RewardError
from wpe.reward.classifier import (
    ClassifierConfig,
    ClassifierReward,
    choose_threshold,
    choose_thresholds,
    crossfit_task_rates,
    fit_temperature,
    rates,
    source_episode,
    split_train_val,
)
from wpe.reward.factory import make_reward
from wpe.reward.validate import validate_reward

# Small enough to train in seconds on 2 busy cores; frames are resized from the dataset's 64 px.
TEST_CONFIG = "--frames 4 --resolution 32 --width 16 --steps 200 --batch-size 16 --lr 3e-3 --threads 1".split()


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("clf")
    data = reach_dataset(root / "reach", n_train=160, n_test=40)
    ckpt = root / "reward.safetensors"
    assert run_cli(["train-reward", "--data", str(data), "--out", str(ckpt), *TEST_CONFIG]) == 0
    return data, ckpt


def test_trains_well_above_chance_on_held_out_episodes(trained):
    data, ckpt = trained
    col = validate_reward(make_reward(f"classifier:{ckpt}"), [data], split="test")["columns"][0]
    assert col["episodes"] == 40 and col["unknown"] == 0
    assert col["accuracy"]["value"] >= 0.8 and col["fpr"]["value"] <= 0.2, col


def test_validation_is_recorded_per_task(trained):
    """Per task, the decided validation successes and failures: together they are the pooled rates."""
    v = ClassifierReward.load(trained[1]).meta["validation"]
    per_task = v["per_task"]
    assert sorted(per_task) == sorted(TASKS)
    assert sum(t["positives"] for t in per_task.values()) == v["positives"]
    assert sum(t["positives"] + t["negatives"] for t in per_task.values()) == v["episodes"]
    found = sum(t["tpr"] * t["positives"] for t in per_task.values())
    false_alarms = sum(t["fpr"] * t["negatives"] for t in per_task.values())
    assert found == pytest.approx(v["tpr"] * v["positives"])
    assert false_alarms == pytest.approx(v["fpr"] * (v["episodes"] - v["positives"]))


def test_checkpoint_round_trip_and_config(trained):
    data, ckpt = trained
    r1, r2 = ClassifierReward.load(ckpt), ClassifierReward.load(ckpt)
    assert ckpt.read_bytes()[8:9] == b"{"  # safetensors: a length, then a JSON header; no pickle
    assert not list(ckpt.parent.glob(".reward*"))  # the atomic write left no temporary file
    m = r1.meta
    assert m["tasks"] == sorted(TASKS) and (m["frames"], m["resolution"]) == (4, 32)
    assert 0.05 <= m["temperature"] <= 20 and m["validation"]["fpr"] <= m["max_fpr"] == 0.1
    ep = open_dataset(data).load("test/0001")
    v1, v2 = r1.judge(ep.frames, ep.instruction, ep.task), r2.judge(ep.frames, ep.instruction, ep.task)
    assert v1.score == v2.score and 0.0 <= v1.score <= 1.0 and v1.success == (v1.score >= r1.threshold(ep.task))
    assert v1.detail == {"threshold": r1.threshold(ep.task)}
    # the task resolves from its id, its instruction or both
    assert r1.judge(ep.frames, ep.instruction).score == pytest.approx(v1.score)
    assert r1.judge(ep.frames, "", ep.task).score == pytest.approx(v1.score)


def test_frames_at_other_resolutions_and_lengths(trained):
    _, ckpt = trained
    r = ClassifierReward.load(ckpt)
    rng = np.random.default_rng(3)
    small = reach_video(rng, end_x=2)
    big = np.repeat(np.repeat(small, 2, axis=1), 2, axis=2)  # the same rollout at 128 px
    long = np.repeat(small, 5, axis=0)
    verdicts = r.judge_many([small, big, long, small[:2]], [TASKS["reach-left"]] * 4)
    assert all(0.0 <= v.score <= 1.0 for v in verdicts)
    assert abs(verdicts[0].score - verdicts[1].score) < 0.2 and verdicts[0].success == verdicts[2].success


def test_unknown_task_and_missing_text_are_clear_errors(trained):
    _, ckpt = trained
    r = ClassifierReward.load(ckpt)
    video = reach_video(np.random.default_rng(0), end_x=2)
    with pytest.raises(RewardError, match="unknown task 'fold the towel'.*reach-left"):
        r.judge(video, "fold the towel")
    with pytest.raises(RewardError, match="missing task text"):
        r.judge(video, "")
    with pytest.raises(RewardError, match="at least 2"):
        r.judge(video[:1], TASKS["reach-left"])


def test_bad_checkpoints_are_refused_without_unpickling(tmp_path):
    class Boom:
        def __reduce__(self):
            return (pytest.fail, ("unpickled!",))

    evil = tmp_path / "evil.safetensors"
    evil.write_bytes(pickle.dumps(Boom()))
    with pytest.raises(RewardError, match="not a wpe-reward-classifier checkpoint"):
        make_reward(f"classifier:{evil}")
    with pytest.raises(RewardError, match="not found"):
        make_reward(f"classifier:{tmp_path / 'missing.safetensors'}")


def test_training_needs_both_outcomes(tmp_path):
    data = reach_dataset(tmp_path / "d", n_train=4, n_test=1)
    meta = json.loads((data / "meta.json").read_text())
    for e in meta["episodes"]:  # relabel: every episode a success
        e["success"] = True
    (data / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="both successes and failures"):
        run_cli(["train-reward", "--data", str(data), "--out", str(tmp_path / "c.safetensors"), *TEST_CONFIG])


def _replays_of(true: Path, out: Path, success: bool | None = None) -> Path:
    """A world-model replay dataset of ``true``'s episodes as `wpe replay` writes it: the same ids,
    frames at a quarter of the rate with k actions per frame; labels as the source's unless given."""
    from wpe.data.dataset import DatasetInfo
    from wpe.data.native import NativeWriter

    ds = open_dataset(true)
    replay = NativeWriter(out, DatasetInfo(fps=2.5, height=64, width=64, action_dim=8))
    for r in ds.records():
        ep = ds.load(r.episode_id)
        frames = ep.frames[::4]
        replay.add(r.episode_id, replace(ep, frames=frames, actions=np.zeros((len(frames), 8), np.float32)))
    replay.finalize()
    if success is not None:
        _relabel(out, success)
    return out


def _relabel(data: Path, success: bool) -> None:
    meta = json.loads((data / "meta.json").read_text())
    for e in meta["episodes"]:
        e["success"] = success
    (data / "meta.json").write_text(json.dumps(meta))


def test_trains_on_true_videos_and_world_model_replays_together(tmp_path):
    """Replays come at the world model's frame rate with k actions per frame: a part the
    classifier reads beside true videos (only frames and labels matter), here the only failures."""
    true = reach_dataset(tmp_path / "true", n_train=12, n_test=2)
    _relabel(true, True)  # the true videos: successes only
    replay = _replays_of(true, tmp_path / "replay", success=False)
    ckpt = tmp_path / "c.safetensors"
    data = ["--data", str(true), "--data", str(replay)]
    assert run_cli(["train-reward", *data, "--out", str(ckpt), *TEST_CONFIG, "--steps", "20"]) == 0
    validation = ClassifierReward.load(ckpt).meta["validation"]
    assert validation["episodes"] > 0 and 0 < validation["positives"] < validation["episodes"]


def test_hold_out_keeps_an_episode_and_its_replays_on_one_side(tmp_path):
    """A replay shows its source episode: were one in training and the other in validation, the
    early-stopping step and the threshold would be chosen on videos the network has learnt."""
    true = reach_dataset(tmp_path / "true", n_train=40, n_test=2)
    replays = [_replays_of(true, tmp_path / f"replay{i}") for i in range(2)]
    ds = open_datasets([true, *replays], match=())
    train, val = split_train_val(ds, ClassifierConfig(val_fraction=0.25))
    sources = [{source_episode(r.episode_id) for r in part} for part in (train, val)]
    assert not sources[0] & sources[1]
    assert len(val) == 3 * len(sources[1]) and 8 <= len(sources[1]) <= 12  # each held out with both replays
    assert source_episode("2:train/0001") == source_episode("train/0001") == "train/0001"


def test_validation_data_replaces_the_hold_out(tmp_path):
    """--val-data: every labelled episode there validates (rollouts of unseen scenes and their
    replays, say), and all of --data trains."""
    data = reach_dataset(tmp_path / "d", n_train=24, n_test=4)
    val = reach_dataset(tmp_path / "v", n_train=6, n_test=5, seed=1)
    ckpt = tmp_path / "c.safetensors"
    base = ["train-reward", "--data", str(data), "--val-data", str(val), *TEST_CONFIG, "--steps", "20"]
    args = [*base, "--out", str(ckpt)]
    assert run_cli(args) == 0
    meta = ClassifierReward.load(ckpt).meta
    assert meta["validation"]["episodes"] == 11 and meta["train"]["episodes"] == 24
    assert meta["train"]["val_data"] == [str(val)]
    # the default random shift is applied in training: without it the same seed learns other weights
    unshifted = tmp_path / "u.safetensors"
    assert run_cli([*base, "--out", str(unshifted), "--shift", "0"]) == 0
    a, b = ClassifierReward.load(ckpt).net.state_dict(), ClassifierReward.load(unshifted).net.state_dict()
    assert meta["train"]["shift"] == 4 and any(not torch.equal(a[k], b[k]) for k in a)
    _relabel(val, None)
    with pytest.raises(DatasetError, match="no validation episodes: need labelled episodes"):
        run_cli(args)


def test_random_shift_moves_all_frames_of_a_sample_together():
    from wpe.torch_utils import random_shift

    x = torch.arange(2 * 3 * 1 * 8 * 8, dtype=torch.float32).view(2, 3, 1, 8, 8)
    assert torch.equal(random_shift(x, 0, torch.Generator()), x)
    moved = random_shift(x, 2, torch.Generator().manual_seed(0))
    assert moved.shape == x.shape and not torch.equal(moved, x)
    for i in range(2):  # one offset for all frames of a sample, so their differences keep their meaning
        padded = F.pad(x[i].flatten(0, 1), (2,) * 4, mode="replicate")
        crops = [padded[:, y : y + 8, z : z + 8] for y in range(5) for z in range(5)]
        assert sum(torch.equal(c, moved[i].flatten(0, 1)) for c in crops) == 1
    with pytest.raises(RewardError, match="shift >= 0"):
        ClassifierConfig(shift=-1)


def test_temperature_recovers_a_known_scale():
    rng = np.random.default_rng(0)
    z = rng.normal(0, 4, 20000)
    labels = rng.random(20000) < 1 / (1 + np.exp(-z / 2.5))
    assert fit_temperature(z, labels) == pytest.approx(2.5, rel=0.05)
    separable = np.array([-5.0, -4, 4, 5])  # Platt targets keep T finite on a separated set
    assert 0.05 < fit_temperature(separable, separable > 0) < 20


def test_threshold_rule_keeps_fpr_low():
    probs = np.array([0.1, 0.2, 0.35, 0.4, 0.6, 0.7, 0.8, 0.9, 0.3, 0.65])
    labels = np.array([0, 0, 0, 1, 1, 1, 1, 1, 1, 0], dtype=bool)
    # Unconstrained, the cut at 0.375 has the best balanced accuracy, (5/6 + 3/4) / 2 (0.25 finds
    # every success at FPR 2/4: 0.75). FPR <= 0.1 allows no false positive on 4 negatives: the cut
    # moves above 0.65, (3/6 + 1) / 2.
    assert choose_threshold(probs, labels, max_fpr=1.0) == pytest.approx(0.375)
    assert choose_threshold(probs, labels, max_fpr=0.3) == pytest.approx(0.375)
    t = choose_threshold(probs, labels, max_fpr=0.1)
    assert t == pytest.approx(0.675)
    assert rates(probs >= t, labels) == {"accuracy": 0.7, "tpr": 0.5, "fpr": 0.0}
    assert choose_threshold(np.array([0.2, 1.0]), np.array([True, False]), 0.0) > 1.0  # "never" is feasible


def test_the_threshold_weighs_a_rare_success_like_the_many_failures():
    """Plain accuracy would call nothing a success with 2 successes among 22 videos (accuracy 0.91,
    against 0.86 for the cut that finds both at 3 false alarms); balanced accuracy finds them."""
    probs = np.array([0.5, 0.6] + [0.025 * i for i in range(17)] + [0.7, 0.8, 0.9])
    labels = np.array([True, True] + [False] * 20)
    r = rates(probs >= choose_threshold(probs, labels, max_fpr=0.2), labels)
    assert r["tpr"] == 1.0 and r["fpr"] == pytest.approx(0.15)


def test_each_task_with_enough_validation_videos_gets_its_own_threshold():
    """Task 0's videos all score high, task 1's low: no one cut separates both, one per task does;
    task 2, with too few validation successes, takes the pooled one."""
    rng = np.random.default_rng(0)
    p0 = np.r_[rng.uniform(0.8, 0.9, 10), rng.uniform(0.6, 0.7, 10)]
    p1 = np.r_[rng.uniform(0.3, 0.4, 10), rng.uniform(0.1, 0.2, 10)]
    p2 = np.r_[0.95, rng.uniform(0.0, 0.5, 10)]
    probs = np.r_[p0, p1, p2]
    labels = np.r_[[True] * 10, [False] * 10, [True] * 10, [False] * 10, True, [False] * 10]
    ids = np.r_[[0] * 20, [1] * 20, [2] * 11]
    pooled, own = choose_thresholds(probs, labels, ids, ["a", "b", "c"], max_fpr=0.1)
    assert sorted(own) == ["a", "b"] and 0.7 < own["a"] < 0.8 and 0.2 < own["b"] < 0.3
    cut = np.array([own.get("abc"[i], pooled) for i in ids])
    assert ((probs >= cut) == labels)[:40].all()
    assert not ((probs >= pooled) == labels).all()

    # Cross-fitted, a task whose scores carry nothing is not credited with the in-sample luck of its
    # own threshold, while a separable task keeps its rates.
    noise = rng.uniform(0, 1, 40)
    probs, labels, ids = np.r_[p0, noise], np.r_[labels[:20], rng.random(40) < 0.5], np.r_[[0] * 20, [1] * 40]
    groups = [f"ep{i}" for i in range(60)]
    fitted = crossfit_task_rates(probs, labels, ids, groups, ["a", "b"], max_fpr=0.1, seed=0)
    assert fitted["a"]["tpr"] == 1.0 and fitted["a"]["fpr"] == 0.0
    pooled, own = choose_thresholds(probs, labels, ids, ["a", "b"], max_fpr=0.1)
    b = ids == 1
    in_sample = rates(probs[b] >= own["b"], labels[b])
    assert fitted["b"]["tpr"] - fitted["b"]["fpr"] < in_sample["tpr"] - in_sample["fpr"]
    # Given the source episodes, a task keeps its own threshold only where cross-fitting says it
    # beats the pooled one: the separable task keeps it, the one of noise falls back to the pooled.
    pooled_g, own_g = choose_thresholds(probs, labels, ids, ["a", "b"], max_fpr=0.1, groups=groups)
    assert pooled_g == pooled and own_g == {"a": own["a"]}


def test_bf16_autocast_forward_runs():
    from wpe.reward.classifier import VideoClassifier

    net = VideoClassifier(2, 4, 32, 8)
    x = torch.randint(0, 255, (2, 4, 3, 32, 32), dtype=torch.uint8)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(x, torch.tensor([0, 1]))
    assert out.shape == (2,) and torch.isfinite(out.float()).all()
    with pytest.raises(RewardError, match="multiples of 16 and 8"):
        ClassifierConfig(resolution=40)


def test_a_task_with_its_own_threshold_is_judged_at_it(trained):
    """A task's own threshold decides its videos; tasks without one keep the pooled threshold."""
    base = ClassifierReward.load(trained[1])
    meta = {**base.meta, "threshold": 0.0, "task_thresholds": {"reach-left": 1.5}}  # never / always
    r = ClassifierReward(base.net, meta)
    video = reach_video(np.random.default_rng(0), end_x=2)
    left, right = r.judge_many(
        [video, video], [TASKS["reach-left"], TASKS["reach-right"]], ["reach-left", "reach-right"]
    )
    assert (left.success, right.success) == (False, True)
    assert (left.detail, right.detail) == ({"threshold": 1.5}, {"threshold": 0.0})
