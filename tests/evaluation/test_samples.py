"""Extra world-model samples (`wpe evaluate --samples K`), the executed-action records, and the
store schema they need (version 2), on a tiny trained world model."""

from __future__ import annotations

import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest
from flag_policies import expected

from wpe.data.video import read_video
from wpe.evaluation.evaluate import ACTIONS, EvalConfig, EvaluationError, evaluate, rollout_file, sample_seed
from wpe.evaluation.flags import FlagConfig, compute_flags
from wpe.evaluation.store import SCHEMA_VERSION, EpisodeKey, EpisodeResult, ResultStore, StoreError, pooled_outcomes
from wpe.identity import absolute_from
from wpe.model.run import read_config
from wpe.rollout.config import SamplerConfig

EPISODES = 2
RAMP, NOISY = "flag_policies:ramp", "noise(0.5):random:"
# The columns of a version-1 store's tables: a K = 1 evaluation writes exactly these rows, as before.
V1_EPISODES = ["id", "run_id", "policy", "task", "seed", "env", "reward", "episode_index", "status", "success",
               "score", "video", "timings", "error", "created_at"]  # fmt: skip
V1_TABLES = {"plan", "episodes", "settings", "claims"}
V1_SETTINGS = {"max_steps", "history", "max_calls", "fovy", "context", "horizon", "ddim_steps", "lag",
               "stabilization_t", "use_cache", "rolling_cache", "precision", "compile", "action_guidance",
               "weights", "world_model_step"}  # fmt: skip


@pytest.fixture(scope="module")
def wm(mw_run) -> dict[str, str]:
    """The shared tiny world model and classifier (conftest.mw_run) as env and reward specs."""
    return {"env": f"worldmodel:{mw_run['run']}", "reward": f"classifier:{mw_run['classifier']}"}


def _cfg(wm: dict[str, str], samples: int = 1, **changes) -> EvalConfig:
    base = dict(policies=(RAMP, NOISY), tasks=("reach-v3",), episodes=EPISODES, max_steps=20,
                batch_size=3, sampler=SamplerConfig(precision="fp32"), env=wm["env"], reward=wm["reward"])  # fmt: skip
    return EvalConfig(**{**base, **changes}, samples=samples)


def _episodes(path: Path) -> list[tuple]:
    with ResultStore(path) as s:
        return sorted((r.key, r.episode_index, r.status, r.success, r.score, r.video) for r in s.results())


def _samples(path: Path) -> list[tuple]:
    with ResultStore(path) as s:
        return sorted((r.key, r.sample, r.status, r.success, r.score, r.video) for r in s.samples())


def test_sample_seeds_are_reproducible_and_differ():
    assert sample_seed(1000, 0) == 1000  # the episode keeps its seed: K = 1 is what it always was
    seeds = [sample_seed(s, k) for s in range(1000, 1008) for k in range(1, 4)]
    assert len(set(seeds) | set(range(1000, 1008))) == len(seeds) + 8  # none shared, none an episode's
    assert seeds == [sample_seed(s, k) for s in range(1000, 1008) for k in range(1, 4)]


def test_k_samples_are_stored_apart_and_leave_the_episodes_as_they_were(wm, tmp_path):
    one, three = tmp_path / "one.db", tmp_path / "three.db"
    first = evaluate(_cfg(wm), one, progress=False)
    assert first.ran == 4 and first.samples == 0 and _samples(one) == []
    with sqlite3.connect(one) as db:
        assert [r[1] for r in db.execute("PRAGMA table_info(episodes)")] == V1_EPISODES
        # samples is no setting; the device, the start images and the solver are (a store without them
        # ran on the CPU from the simulator's frames, with DDIM)
        assert set(json.loads(db.execute("SELECT value FROM settings").fetchone()[0])) == V1_SETTINGS | {
            "device",
            "starts",
            "solver",
        }
    # Every world-model episode recorded the raw actions it executed: 20 steps = 5 frames of 4, as
    # clipped to the training data's range; the ramp's third chunk of 8 ran past the end after 4.
    data = read_config(wm["env"].removeprefix("worldmodel:")).data
    low, high = np.asarray(data.action_low, np.float32), np.asarray(data.action_high, np.float32)
    assert high[3] < 2.0  # the ramp's gripper is clipped
    with ResultStore(one) as s:
        keys = [r.key for r in s.results()]
    for key in keys:
        with np.load(one.parent / rollout_file(key, 0, ACTIONS, one.parent)) as z:
            assert z["actions"].shape == (20, 4) and int(z["frame_skip"]) == 4 and z["actions"].dtype == np.float32
            if key.policy == RAMP:
                np.testing.assert_array_equal(z["actions"], expected(20, low, high))
            assert (z["actions"] >= low).all() and (z["actions"] <= high).all()

    summary = evaluate(_cfg(wm, samples=3), three, progress=False)
    assert summary.ran == 12 and summary.samples == 8
    assert _episodes(three) == _episodes(one)  # sample 0 is the K = 1 episode, value for value
    extra = _samples(three)
    assert sorted((k.seed, k.policy, s) for k, s, *_ in extra) == sorted(
        (seed, p, s) for seed in (1000, 1001) for p in (RAMP, NOISY) for s in (1, 2)
    )
    assert all(status == "ok" and 0 <= score <= 1 for _, _, status, _, score, _ in extra)
    # Another noise: each sample's video differs from its episode's after the shared first frame.
    videos = {(r[0], 0): r[5] for r in _episodes(three)} | {(r[0], r[1]): r[5] for r in extra}
    for key in keys:
        clips = [read_video(three.parent / videos[key, s]) for s in range(3)]
        assert all(np.array_equal(clips[0][0], c[0]) for c in clips)
        assert not np.array_equal(clips[0], clips[1]) and not np.array_equal(clips[1], clips[2])
        assert (three.parent / rollout_file(key, 2, ACTIONS, three.parent)).is_file()
    # Values never see the samples: one outcome per start, as with K = 1.
    assert pooled_outcomes([three], wm["env"], wm["reward"]) == pooled_outcomes([one], wm["env"], wm["reward"])
    assert {len(x) for x in pooled_outcomes([three], wm["env"], wm["reward"]).values()} == {EPISODES}
    # Reproducible: the same samples again in a fresh store.
    evaluate(_cfg(wm, samples=3), tmp_path / "again.db", progress=False)
    assert [r[1:5] for r in _samples(tmp_path / "again.db")] == [r[1:5] for r in extra]
    # Raising K on the K = 1 store adds only the samples; a finished one runs nothing.
    more = evaluate(_cfg(wm, samples=3), one, progress=False)
    assert (more.ran, more.samples) == (8, 8) and _episodes(one) == _episodes(three)
    assert [r[1:5] for r in _samples(one)] == [r[1:5] for r in extra]
    assert evaluate(_cfg(wm, samples=3), one, progress=False).ran == 0
    # The flags read the samples: every rollout has two, and a disagreement share.
    with ResultStore(one) as s:
        for r in s.results():  # the true side: here, every start a failure
            true = EpisodeKey(r.key.run_id, r.key.policy, r.key.task, r.key.seed, "metaworld", "sim")
            s.record(EpisodeResult(true, r.episode_index, "ok", False, 0.0))
    flags = compute_flags([one], wm["env"], wm["reward"], config=FlagConfig(n_boot=10))
    assert all(f.samples == 2 and f.disagreement in (0.0, 0.5, 1.0) for f in flags.rollouts)
    assert all(f.distance is not None and f.margin is not None for f in flags.rollouts)


def test_only_world_models_take_samples(wm):
    with pytest.raises(EvaluationError, match="samples: only world-model rollouts"):
        EvalConfig(policies=("random:",), tasks=("reach-v3",), samples=2)
    with pytest.raises(EvaluationError, match="samples must be >= 1"):
        _cfg(wm, samples=0)


def _version_1(path: Path) -> None:
    """Make a store what wpe wrote before extra samples: no sample tables, user_version 1, and
    specs as typed (here: absolute), not relative to the store."""
    with sqlite3.connect(path) as db:
        for table, cols in (("plan", ("policy", "env", "reward")), ("episodes", ("policy", "env", "reward")),
                            ("settings", ("env", "reward"))):  # fmt: skip
            for rowid, *specs in db.execute(f"SELECT rowid, {', '.join(cols)} FROM {table}").fetchall():
                typed = [absolute_from(v, path.parent) for v in specs]
                db.execute(f"UPDATE {table} SET {', '.join(f'{c} = ?' for c in cols)} WHERE rowid = ?", (*typed, rowid))
        db.execute("DROP TABLE samples")
        db.execute("DROP TABLE sample_claims")
        db.execute("DROP TABLE pending_moves")
        db.execute("PRAGMA user_version = 1")
        assert {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")} == V1_TABLES
    sqlite3.connect(path).execute("PRAGMA wal_checkpoint(TRUNCATE)").connection.close()


def test_a_version_1_store_opens_resumes_and_merges(wm, tmp_path):
    old = tmp_path / "old.db"
    cfg = _cfg(wm, episodes=1)
    evaluate(cfg, old, progress=False)
    before = _episodes(old)
    _version_1(old)
    with ResultStore(old, readonly=True) as s:
        assert not s.has_samples and s.samples() == [] and len(s.results()) == 2
    # Read-only readers (flags, compare) take it as it is; a merge asks for it to be upgraded first.
    with ResultStore(tmp_path / "merged.db") as merged, pytest.raises(StoreError, match="upgrade it first"):
        merged.merge([old])
    # Opened to write, it becomes today's version and its runs resume: only the new samples run.
    summary = evaluate(_cfg(wm, episodes=1, samples=2), old, progress=False)
    assert (summary.ran, summary.samples) == (2, 2) and _episodes(old) == before
    with sqlite3.connect(old) as db:
        assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION == 3
    assert len(_samples(old)) == 2
    # A merge carries the samples along.
    with ResultStore(tmp_path / "merged.db") as merged:
        assert merged.merge([old]) == 4 and len(merged.samples()) == 2 and len(merged.results()) == 2
