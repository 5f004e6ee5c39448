"""Trust flags (`wpe.evaluation.flags`, `wpe flags`, the report's section) on stores built by hand,
where every flag's value and AUROC is known."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import save_file

from wpe.cli.main import main
from wpe.data.dataset import DatasetInfo
from wpe.data.episode import Episode
from wpe.data.native import NativeWriter
from wpe.evaluation.evaluate import ACTIONS, rollout_file
from wpe.evaluation.flags import (
    ActionReference,
    FlagConfig,
    FlagsError,
    auroc,
    blind_tasks,
    compute_flags,
    judge_threshold,
    score_flag,
)
from wpe.evaluation.store import EpisodeKey, EpisodeResult, ResultStore
from wpe.io import atomic_path
from wpe.model.run import read_config
from wpe.report import write_report
from wpe.reward.classifier import FORMAT, META_KEY, VideoClassifier

SHIPPED_RUN = Path(__file__).parents[2] / "artifacts" / "metaworld-5" / "world_model"
TASK, VLM = "reach-v3", "vlm:judge"


def test_auroc_known_answers():
    # Wrong verdicts' risks 0.35 and 0.8 against right ones' 0.1 and 0.4: 3 of 4 pairs ordered.
    assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1])[0] == 0.75
    assert auroc([1, 2, 3, 4], [0, 0, 1, 1])[0] == 1.0
    assert auroc([4, 3, 2, 1], [0, 0, 1, 1])[0] == 0.0
    assert auroc([5, 5, 5, 5], [0, 1, 0, 1])[0] == 0.5  # ties count half
    assert auroc([1, 5, 5, 9], [0, 1, 0, 1])[0] == 0.875  # one tied pair of four: (3 + 0.5) / 4
    assert math.isnan(auroc([1, 2], [1, 1])[0])  # one kind only
    batch = auroc([[1, 2, 3, 4], [4, 3, 2, 1]], [[0, 0, 1, 1], [0, 0, 1, 1]])
    assert batch.tolist() == [1.0, 0.0]
    # The interval holds the value; a flag that separates 20 + 20 rollouts is far from chance.
    risk, wrong = np.arange(40.0), np.arange(40) >= 20
    estimate, p = score_flag(risk, wrong, FlagConfig(n_boot=200))
    assert estimate.value == 1.0 and estimate.low <= 1.0 == estimate.high and p < 1e-6
    shuffled = np.random.default_rng(0).permutation(40)
    estimate, p = score_flag(risk[shuffled], np.arange(40) % 2 == 0, FlagConfig(n_boot=200))
    assert estimate.low < 0.5 < estimate.high and p > 0.05


def _classifier(
    path: Path, threshold: float, per_task: dict | None = None, task_thresholds: dict | None = None
) -> None:
    """A classifier checkpoint (untrained weights) whose metadata holds ``threshold`` and, if given,
    validation rates ``per_task`` and thresholds of its own for some tasks."""
    net = VideoClassifier(n_tasks=1, frames=2, resolution=16, width=8)
    meta = {"format": FORMAT, "tasks": [TASK], "instructions": {}, "frames": 2, "resolution": 16, "width": 8,
            "temperature": 1.0, "threshold": threshold, "bf16": False,
            "validation": {} if per_task is None else {"per_task": per_task}}  # fmt: skip
    if task_thresholds is not None:
        meta["task_thresholds"] = task_thresholds
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(path), {META_KEY: json.dumps(meta)})


def test_judge_threshold(tmp_path):
    _classifier(tmp_path / "c.safetensors", 0.3)
    threshold, how = judge_threshold(f"classifier:{tmp_path / 'c.safetensors'}")
    assert threshold.at(TASK) == pytest.approx(0.3) and "0.300" in how
    _classifier(tmp_path / "own.safetensors", 0.3, task_thresholds={TASK: 0.6})
    threshold, how = judge_threshold(f"classifier:{tmp_path / 'own.safetensors'}")
    assert threshold.at(TASK) == 0.6 and threshold.at("other-v3") == 0.3 and f"{TASK} 0.600" in how
    assert judge_threshold("vlm:gpt-4o@http://h:1/v1")[0].default == 0.5
    assert judge_threshold("vlm[paper]:m")[0].default == 0.5
    assert judge_threshold("vlm[worldgym,threshold=0.5]:m")[0] is None
    assert judge_threshold("sim")[0] is None
    threshold, why = judge_threshold(f"classifier:{tmp_path / 'missing.safetensors'}")
    assert threshold is None and "missing.safetensors" in why


def test_blind_tasks_are_those_whose_validation_successes_the_classifier_missed(tmp_path, capsys):
    per_task = {
        TASK: {"positives": 12, "negatives": 100, "tpr": 0.0, "fpr": 0.01},
        "push-v3": {"positives": 6, "negatives": 50, "tpr": 0.5, "fpr": 0.0},  # at the bar: not blind
        "drawer-open-v3": {"positives": 0, "negatives": 50, "tpr": None, "fpr": 0.1},
    }
    _classifier(tmp_path / "c.safetensors", 0.5, per_task)
    clf = f"classifier:{tmp_path / 'c.safetensors'}"
    notes = blind_tasks(clf, [TASK, "push-v3", "drawer-open-v3", "pick-place-v3"])
    assert len(notes) == 3 and notes[0].startswith(f"{TASK}: the classifier found 0 of its 12 validation successes")
    assert notes[1].startswith("drawer-open-v3: the classifier's validation held no success")
    assert notes[2].startswith("pick-place-v3: the classifier's validation held no success")
    assert blind_tasks(clf, ["push-v3"], min_tpr=0.6)[0].startswith("push-v3: the classifier found 3 of its 6")
    assert blind_tasks(VLM, [TASK]) == [] and blind_tasks("sim", [TASK]) == []
    _classifier(tmp_path / "old.safetensors", 0.5)  # a checkpoint from before the per-task rates
    assert "records no validation per task" in blind_tasks(f"classifier:{tmp_path / 'old.safetensors'}", [TASK])[0]
    assert "missing.safetensors" in blind_tasks(f"classifier:{tmp_path / 'missing.safetensors'}", [TASK])[0]
    # `wpe compare`, its agreement.md and the report say so under the agreement figures.
    path, env = _store(tmp_path / "s", clf)
    argv = ["compare", "--store", str(path), "--wpe-env", env, "--wpe-reward", clf, "--true-reward", "sim"]
    assert main([*argv, "--n-boot", "10", "--out", str(tmp_path / "cmp")]) == 0
    assert (
        f"Tasks the reward cannot judge (its own validation):\n\n- {TASK}: the classifier found 0"
        in capsys.readouterr().out
    )
    assert f"- {TASK}: the classifier found 0 of its 12" in (tmp_path / "cmp" / "agreement.md").read_text()
    html = write_report(tmp_path / "report", [path], env, clf, run_id="r", n_boot=10).read_text()
    assert f"cannot judge (its own validation):</p><ul><li>{TASK}: the classifier found 0 of its 12" in html
    path, env = _store(tmp_path / "v")
    assert "cannot judge" not in write_report(tmp_path / "vlm", [path], env, VLM, run_id="r", n_boot=10).read_text()


def _run(tmp_path: Path) -> Path:
    """A world-model run directory as far as flags read it: the shipped run's config.json."""
    run = tmp_path / "run"
    run.mkdir(parents=True)
    shutil.copyfile(SHIPPED_RUN / "config.json", run / "config.json")
    return run


def _actions(run: Path, z: float | list[float], frames: int = 3) -> np.ndarray:
    """Raw actions of ``frames`` world-model frames whose normalised values are ``z`` (per dimension)."""
    norm = read_config(run).data.action_norm
    return np.tile(np.asarray(norm.mean) + z * np.asarray(norm.std), (frames * 4, 1)).astype(np.float32)


def _save_actions(store: Path, key: EpisodeKey, actions: np.ndarray) -> None:
    with atomic_path(store.parent / rollout_file(key, 0, ACTIONS, store.parent)) as tmp:
        np.savez(tmp, actions=actions, frame_skip=np.int64(4))


def _store(tmp_path: Path, reward: str = VLM) -> tuple[Path, str]:
    """Policy "p": 4 starts, judge scores 0.95, 0.55, 0.3, 0.45 (verdicts at 0.5: yes, yes, no, no)
    against true outcomes yes, no, no, yes: the wrong verdicts (seeds 1 and 3) are exactly the two
    of margin 0.05. Seed 0 has two extra samples (one disagrees), seed 1 one (it disagrees); seeds 0
    and 1 recorded actions at z = 0 and z = (4, 0, 0, 0) (RMS z 2). Policy "q": 4 sure, right verdicts at z = 0, no
    samples. Seed 4 of "p" errored (no verdict) and has no true episode."""
    run = _run(tmp_path)
    env, path = f"worldmodel:{run}", tmp_path / "s.db"
    with ResultStore(path) as s:
        for seed, (score, truth) in enumerate([(0.95, True), (0.55, False), (0.3, False), (0.45, True)]):
            key = EpisodeKey("r", "p", TASK, seed, env, reward)
            s.record(EpisodeResult(key, seed, "ok", score >= 0.5, score))
            s.record(EpisodeResult(EpisodeKey("r", "p", TASK, seed, "metaworld", "sim"), seed, "ok", truth, 1.0))
            q = EpisodeKey("r", "q", TASK, seed, env, reward)
            s.record(EpisodeResult(q, seed, "ok", True, 0.99))
            s.record(EpisodeResult(EpisodeKey("r", "q", TASK, seed, "metaworld", "sim"), seed, "ok", True, 1.0))
            _save_actions(path, q, _actions(run, 0.0))
        s.record(EpisodeResult(EpisodeKey("r", "p", TASK, 4, env, reward), 4, "error", error="raised: x"))
        key = EpisodeKey("r", "p", TASK, 0, env, reward)
        s.record(EpisodeResult(key, 0, "ok", True, 0.9, sample=1))
        s.record(EpisodeResult(key, 0, "ok", False, 0.2, sample=2))
        s.record(EpisodeResult(EpisodeKey("r", "p", TASK, 1, env, reward), 1, "ok", False, 0.1, sample=1))
        s.record(EpisodeResult(EpisodeKey("r", "p", TASK, 2, env, reward), 2, "error", error="raised", sample=1))
        _save_actions(path, key, _actions(run, 0.0))
        _save_actions(path, EpisodeKey("r", "p", TASK, 1, env, reward), _actions(run, [4.0, 0.0, 0.0, 0.0]))
    return path, env


def test_rollout_and_cell_flags_of_a_known_store(tmp_path):
    path, env = _store(tmp_path)
    flags = compute_flags([path], env, VLM, config=FlagConfig(n_boot=50))
    p = {r.seed: r for r in flags.rollouts if r.policy == "p"}
    assert sorted(p) == [0, 1, 2, 3]  # the errored seed 4 has no verdict to flag
    assert [p[s].margin for s in range(4)] == pytest.approx([0.45, 0.05, 0.2, 0.05])
    assert [p[s].wrong for s in range(4)] == [False, True, False, True]
    assert [(p[s].samples, p[s].disagreement) for s in range(4)] == [(2, 0.5), (1, 1.0), (0, None), (0, None)]
    # z distance: the RMS z-score of the normalised frame actions: sqrt(4^2 / 4) for seed 1.
    assert [p[s].distance for s in range(4)] == [pytest.approx(0.0, abs=1e-6), pytest.approx(2.0), None, None]
    assert flags.distance_kind == "z" and flags.thresholds["judge"] == 0.5
    scores = flags.scores
    # Over all 8 paired rollouts, the 2 wrong verdicts have the two lowest margins (tied with nothing).
    assert scores["margin"].auroc.value == 1.0 and (scores["margin"].n, scores["margin"].n_wrong) == (8, 2)
    # Disagreement: seed 1 (wrong) 1.0 against seed 0 (right) 0.5; distance: seed 1 (wrong) 2 against 0s.
    assert scores["disagreement"].n == 2 and scores["disagreement"].auroc.value == 1.0
    assert scores["distance"].n == 6 and scores["distance"].auroc.value == 1.0
    cells = {c.policy: c for c in flags.cells}
    assert (cells["p"].rollouts, cells["p"].paired, cells["p"].wrong) == (4, 4, 2)
    assert cells["p"].means["margin"] == pytest.approx(0.1875)
    assert cells["p"].raised == {"margin": 0.5, "disagreement": 1.0, "distance": 0.5}
    assert cells["p"].flagged == ["margin", "disagreement", "distance"] and cells["q"].flagged == []
    table = flags.table()
    assert "| judge margin (low) | 8 | 2 | 1.000" in table and "| p | reach-v3 | 2 / 4 |" in table
    assert "| q |" not in table  # only flagged cells are listed
    # The classifier's margin is measured from its own threshold.
    _classifier(tmp_path / "c.safetensors", 0.3)
    clf = f"classifier:{tmp_path / 'c.safetensors'}"
    path, env = _store(tmp_path / "clf", clf)
    flags = compute_flags([path], env, clf, config=FlagConfig(n_boot=10))
    assert [r.margin for r in flags.rollouts if r.policy == "p"] == pytest.approx([0.65, 0.25, 0.0, 0.15])


def test_nearest_neighbour_distance_to_training_actions(tmp_path):
    run = _run(tmp_path)
    norm = read_config(run).data.action_norm
    info = DatasetInfo(fps=80.0, height=64, width=64, action_dim=4)
    writer = NativeWriter(tmp_path / "train_data", info)
    for i in range(11):
        # Every training action at the mean, but episode 0 at +1 std: its frame actions are all-ones
        # vectors (after the zero padding of the first k - 1 rows).
        actions = np.tile(np.asarray(norm.mean) + (i == 0) * np.asarray(norm.std), (8, 1)).astype(np.float32)
        writer.add(f"train/e{i:02d}", Episode(np.zeros((8, 64, 64, 3), np.uint8), actions, task=TASK))
    writer.add("test/held", Episode(np.zeros((8, 64, 64, 3), np.uint8), _actions(run, 2.0, 2), task=TASK))
    writer.finalize()
    ref = ActionReference(run, [tmp_path / "train_data"])
    assert ref.kind == "nn"
    # z = 2 everywhere: nearest is the all-ones vector, at sqrt(16 * (2 - 1)^2) = 4; z = 0.5: the zero
    # vector and the all-ones one are both at sqrt(16 * 0.25) = 2. The test split is not training data.
    assert ref.distance(_actions(run, 2.0), tmp_path) == pytest.approx(4.0, rel=1e-5)
    assert ref.distance(_actions(run, 0.5), tmp_path) == pytest.approx(2.0, rel=1e-5)
    assert ref.distance(_actions(run, -1.0), tmp_path) == pytest.approx(4.0, rel=1e-5)
    # Held out (episodes 0 and 10) against the rest (all zero vectors): episode 10 at 0; episode 0's
    # 8 rows hold 0, 4, 8, 12 and then four times 16 ones (the padding of the first rows):
    # mean (0 + 2 + sqrt 8 + sqrt 12 + 4 * 4) / 8.
    own = (2 + np.sqrt(8) + np.sqrt(12) + 16) / 8
    assert ref.threshold == pytest.approx(0.95 * own)
    with pytest.raises(FlagsError, match=r"expected raw actions \(n\*4, 4\)"):
        ref.distance(np.zeros((6, 4), np.float32), tmp_path / "x.npz")
    # The store's flags use it when the training data is named.
    path, env = _store(tmp_path / "s")
    flags = compute_flags([path], env, VLM, train_data=[tmp_path / "train_data"], config=FlagConfig(n_boot=10))
    assert flags.distance_kind == "nn" and flags.thresholds["distance"] == ref.threshold
    # Seed 1's z = (4, 0, 0, 0) per step: nearest the all-ones vector, at sqrt(4 * (3^2 + 3 * 1^2)).
    assert {r.seed: r.distance for r in flags.rollouts if r.policy == "p"}[1] == pytest.approx(np.sqrt(48), rel=1e-5)


def test_pairing_is_one_to_one_and_errors_name_what_is_missing(tmp_path):
    path, env = _store(tmp_path)
    with ResultStore(path) as s:  # the same start in another run
        s.record(EpisodeResult(EpisodeKey("other", "p", TASK, 0, env, VLM), 0, "ok", True, 0.9))
    with pytest.raises(FlagsError, match=r"several runs, e.g. \('p', 'reach-v3', 0\) from \['other', 'r'\]"):
        compute_flags([path], env, VLM, config=FlagConfig(n_boot=10))
    assert len(compute_flags([path], env, VLM, run_id="r", config=FlagConfig(n_boot=10)).rollouts) == 8
    with pytest.raises(FlagsError, match="no episodes of env"):
        compute_flags([path], env, "vlm:other", config=FlagConfig(n_boot=10))
    with pytest.raises(FlagsError, match="must be 'worldmodel:RUN'"):
        compute_flags([path], "metaworld", "sim")
    shutil.rmtree(tmp_path / "run")  # action records, but no run to normalise them with
    with pytest.raises(FlagsError, match="action distance needs the world-model run"):
        compute_flags([path], env, VLM, run_id="r")


def test_flags_cli_and_report(tmp_path, capsys):
    path, env = _store(tmp_path)
    out = tmp_path / "out"
    argv = ["flags", "--store", str(path), "--wpe-env", env, "--wpe-reward", VLM, "--n-boot", "20", "--out", str(out)]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "| judge margin (low) | 8 | 2 | 1.000" in printed and "Flagged cells (1 of 2)" in printed
    saved = json.loads((out / "flags.json").read_text())
    assert saved["scores"]["margin"]["auroc"]["value"] == 1.0 and len(saved["rollouts"]) == 8
    html = write_report(tmp_path / "report", [path], env, VLM, run_id="r", n_boot=20).read_text()
    assert "<h2>Trust flags</h2>" in html
    assert html.count('class="flagged"') == 1 and 'data-flags="margin,disagreement,distance"' in html
    # A comparison of two simulator sources has no world-model rollouts to flag; the report says so.
    with ResultStore(path) as s:
        for r in s.results(env="metaworld"):
            s.record(EpisodeResult(EpisodeKey(r.key.run_id, r.key.policy, TASK, r.key.seed, "metaworld", "oracle"),
                                   r.episode_index, "ok", r.success, r.score))  # fmt: skip
    html = write_report(tmp_path / "report2", [path], "metaworld", "oracle", n_boot=20).read_text()
    assert "No trust flags: trust flags are of world-model rollouts" in html


def test_a_store_without_samples_or_action_records_gives_no_such_flags(tmp_path):
    path, env = _store(tmp_path)
    shutil.rmtree(tmp_path / ACTIONS)
    with ResultStore(path) as s:
        s._db.execute("DELETE FROM samples")
        s._db.commit()
    flags = compute_flags([path], env, VLM, config=FlagConfig(n_boot=10))
    assert all(r.disagreement is None and r.distance is None for r in flags.rollouts)
    assert math.isnan(flags.scores["distance"].auroc.value) and flags.scores["distance"].n == 0
    assert "--samples" in flags.notes["disagreement"] and "no action records" in flags.notes["distance"]
    assert flags.scores["margin"].auroc.value == 1.0
