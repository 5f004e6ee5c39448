"""One identity for a run, a reward and a checkpoint, however they are named: specs, stores and the
rollout files of stores that move or were written before keys were canonical."""

from __future__ import annotations

import shutil
import sqlite3
from dataclasses import replace
from pathlib import Path

from wpe.evaluation.calibrate import paired_cells
from wpe.evaluation.store import (
    ACTIONS,
    FRAMES,
    VIDEOS,
    EpisodeKey,
    EpisodeResult,
    ResultStore,
    plan_grid,
    rollout_dir,
    rollout_file,
)
from wpe.identity import absolute_from, canonical, relative_to


def test_a_path_typed_any_way_is_one_identity(tmp_path, monkeypatch):
    (tmp_path / "artifacts" / "wm").mkdir(parents=True)
    (tmp_path / "link").symlink_to(tmp_path / "artifacts")
    monkeypatch.chdir(tmp_path)
    wm = f"worldmodel:{tmp_path.resolve() / 'artifacts' / 'wm'}"
    for typed in ("worldmodel:artifacts/wm", "worldmodel:./artifacts/wm/", " worldmodel:link/wm", f"{wm}"):
        assert canonical(typed) == wm, typed
    assert canonical("worldmodel:artifacts/wm?guidance=2") == f"{wm}?guidance=2"
    bc = tmp_path.resolve() / "p" / "bc.safetensors"
    assert canonical("noise(0.3,seed=1):chunk(4):bc:p/bc.safetensors?device=cpu") == (
        f"noise(0.3,seed=1):chunk(4):bc:{bc}?device=cpu"
    )
    assert canonical("classifier:p/r.safetensors") == f"classifier:{tmp_path.resolve() / 'p' / 'r.safetensors'}"
    assert canonical("suite:bc-3000?root=s") == f"suite:bc-3000?root={tmp_path.resolve() / 's'}"
    # Specs that name no file are left as they are.
    for spec in (
        "metaworld",
        "sim",
        "random:",
        "suite:bc-3000",
        "openpi:ws://h:8000?timeout=5",
        "vlm:gpt-4o@http://h/v1",
    ):
        assert canonical(spec) == spec
    # A store beside the file writes it relative to itself; one with no directory in common, absolute.
    store_dir = tmp_path / "runs" / "demo"
    assert relative_to(wm, store_dir) == "worldmodel:../../artifacts/wm"
    assert absolute_from("worldmodel:../../artifacts/wm", store_dir) == wm
    assert relative_to("worldmodel:/opt/wm", store_dir) == "worldmodel:/opt/wm"


def _checkout(root: Path) -> tuple[str, str]:
    """A checkout's world model and classifier (stand-ins: only their paths matter to a store)."""
    (root / "artifacts" / "wm").mkdir(parents=True)
    (root / "artifacts" / "reward.safetensors").write_bytes(b"x")
    return f"worldmodel:{root / 'artifacts' / 'wm'}", f"classifier:{root / 'artifacts' / 'reward.safetensors'}"


def _record(store: ResultStore, key: EpisodeKey, index: int, success: bool) -> None:
    """An episode with its video and actions files, as `wpe evaluate` writes them."""
    video = rollout_file(key, 0, VIDEOS, store.path.parent)
    for kind in (VIDEOS, FRAMES, ACTIONS):
        path = store.path.parent / rollout_file(key, 0, kind, store.path.parent)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"{key.policy} {key.seed}")
    store.record(EpisodeResult(key, index, "ok", success, float(success), str(video)))


def test_the_demo_store_and_a_hand_run_evaluation_combine(tmp_path, monkeypatch):
    """The demo names the world model by its absolute path, a user by the path typed from the
    checkout: both stores' episodes of it pair with the demo's true ones."""
    wm, cls = _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    demo, mine = tmp_path / "runs" / "demo" / "results.db", tmp_path / "runs" / "mine.db"
    with ResultStore(demo) as store:
        for i, seed in enumerate(range(1000, 1004)):
            store.record(
                EpisodeResult(EpisodeKey("demo", "suite:bc-3000", "reach-v3", seed, "metaworld", "sim"), i, "ok", i < 2)
            )
            store.record(EpisodeResult(EpisodeKey("demo", "suite:bc-3000", "reach-v3", seed, wm, cls), i, "ok", i < 3))
    with ResultStore(mine) as store:
        typed = ("worldmodel:artifacts/wm", "classifier:artifacts/reward.safetensors")
        for i, seed in enumerate(range(1000, 1004)):
            store.record(EpisodeResult(EpisodeKey("mine", "suite:bc-1000", "reach-v3", seed, *typed), i, "ok", i < 1))
    for named in (typed, (wm, cls)):
        cells = paired_cells([demo, mine], named, ("metaworld", "sim"))
        assert sorted(cells) == [("suite:bc-1000", "reach-v3"), ("suite:bc-3000", "reach-v3")]
        assert cells["suite:bc-3000", "reach-v3"].paired == [1000, 1001, 1002, 1003]
        assert len(cells["suite:bc-1000", "reach-v3"].wpe) == 4
    # The store writes the world model relative to itself and reads it back absolute.
    raw = sqlite3.connect(mine).execute("SELECT DISTINCT env, reward FROM episodes").fetchall()
    assert raw == [("worldmodel:../artifacts/wm", "classifier:../artifacts/reward.safetensors")]
    with ResultStore(mine, readonly=True) as store:
        assert {r.key.env for r in store.results()} == {wm} and len(store.results(env=typed[0])) == 4


def test_a_moved_checkout_resumes_its_stores(tmp_path, monkeypatch):
    old, new = tmp_path / "old" / "repo", tmp_path / "new" / "repo"
    wm, cls = _checkout(old)
    monkeypatch.chdir(old)
    plan = plan_grid("run", ["bc:artifacts/bc.safetensors"], ["reach-v3"], [0, 1, 2], "worldmodel:artifacts/wm", cls)
    with ResultStore(old / "runs" / "s.db") as store:
        store.plan(plan)
        for key, index in store.pending("run")[:2]:
            _record(store, key, index, True)
    new.parent.mkdir()
    shutil.move(old, new)
    monkeypatch.chdir(new)
    with ResultStore(new / "runs" / "s.db") as store:
        pending = store.pending("run")
        assert [k.seed for k, _ in pending] == [2]  # what was done stays done
        assert pending[0][0].env == f"worldmodel:{new / 'artifacts' / 'wm'}"
        for r in store.results():
            assert r.key.policy == f"bc:{new / 'artifacts' / 'bc.safetensors'}"
            for kind in (FRAMES, ACTIONS):  # the rollout's files are where its key says
                assert (store.path.parent / rollout_file(r.key, 0, kind, store.path.parent)).is_file()
            assert (store.path.parent / r.video).is_file()


def _version_2_store(path: Path, rows: list[tuple[str, str, int, bool]]) -> None:
    """A store as wpe wrote it before canonical keys (schema 2): specs as typed, rollout files
    named from them. rows: (policy, env, seed, success)."""
    ResultStore(path).close()  # today's tables, then the keys and version of schema 2
    db = sqlite3.connect(path)
    for i, (policy, env, seed, success) in enumerate(rows):
        video = Path(VIDEOS, rollout_dir("run", env, policy), "reach-v3", f"seed{seed}.mp4")
        for kind, ext in ((VIDEOS, ".mp4"), (FRAMES, ".mkv"), (ACTIONS, ".npz")):
            f = path.parent / kind / video.relative_to(VIDEOS).with_suffix(ext)
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_text(f"{policy} {seed}")
        key = ("run", policy, "reach-v3", seed, env, "sim")
        db.execute("INSERT OR IGNORE INTO plan VALUES (?, ?, ?, ?, ?, ?, ?)", (*key, i))
        db.execute(
            "INSERT INTO episodes (run_id, policy, task, seed, env, reward, episode_index, status, success, score,"
            " video, timings, error, created_at) VALUES (?, ?, ?, ?, ?, ?, ?, 'ok', ?, ?, ?, '{}', NULL, 'then')",
            (*key, i, int(success), float(success), str(video)),
        )
    db.execute("PRAGMA user_version = 2")
    db.commit()
    db.close()


def test_a_store_from_before_canonical_keys_is_read_and_migrated(tmp_path, monkeypatch):
    wm, _ = _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "runs" / "old.db"
    # Seed 0 named relative, seed 1 absolute, and seed 2 twice (the old store's two identities of one
    # episode): one row per episode after the migration.
    typed = "worldmodel:artifacts/wm"
    _version_2_store(path, [("random:", typed, 0, True), ("random:", wm, 1, False), ("random:", typed, 2, True),
                            ("random:", wm, 2, True)])  # fmt: skip
    with ResultStore(path, readonly=True) as store:  # read as typed, resolved against the working directory
        assert sorted(r.key.seed for r in store.results(env=wm)) == [0, 1, 2, 2]
    with ResultStore(path) as store:
        rows = store.results(env=typed)
        assert [(r.key.seed, r.success) for r in rows] == [(0, True), (1, False), (2, True)]
        assert {r.key.env for r in rows} == {wm} and store.pending("run") == []
        for r in rows:
            assert (path.parent / r.video).read_text() == f"random: {r.key.seed}"
            for kind in (FRAMES, ACTIONS):
                assert (path.parent / rollout_file(r.key, 0, kind, path.parent)).read_text() == f"random: {r.key.seed}"
    assert sqlite3.connect(path).execute("PRAGMA user_version").fetchone()[0] == 3
    assert not (path.parent / VIDEOS / rollout_dir("run", typed, "random:")).exists()


def test_a_merge_rewrites_keys_for_the_store_it_merges_into(tmp_path, monkeypatch):
    wm, cls = _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    shard = tmp_path / "shards" / "a" / "s.db"
    with ResultStore(shard) as store:
        store.plan(plan_grid("run", ["random:"], ["reach-v3"], [0], "worldmodel:artifacts/wm", cls))
        store.check_settings("run", wm, cls, {"max_steps": 10})
        store.record(EpisodeResult(EpisodeKey("run", "random:", "reach-v3", 0, wm, cls), 0, "ok", True))
    merged = tmp_path / "merged.db"
    with ResultStore(merged) as store:
        assert store.merge([shard]) == 1 and store.merge([shard]) == 0
        assert [r.key.env for r in store.results()] == [wm] and store.pending("run") == []
        assert store.run_settings("run", "worldmodel:artifacts/wm", cls) == {"max_steps": 10}
    assert sqlite3.connect(merged).execute("SELECT env FROM plan").fetchall() == [("worldmodel:artifacts/wm",)]


def test_a_policy_named_by_a_relative_path_is_evaluated_and_resumed_by_its_absolute_one(tmp_path, monkeypatch):
    from wpe.evaluation.evaluate import EvalConfig, evaluate
    from wpe.policies.suite import SUITE_DIR

    (tmp_path / "p").mkdir()
    shutil.copyfile(SUITE_DIR / "policies" / "bc-0150.safetensors", tmp_path / "p" / "bc.safetensors")
    shutil.copyfile(SUITE_DIR / "policies" / "bc-0150.json", tmp_path / "p" / "bc.json")
    monkeypatch.chdir(tmp_path)
    cfg = EvalConfig(policies=("noise(0.1):bc:p/bc.safetensors",), tasks=("reach-v3",), episodes=1, max_steps=8,
                     save_videos=False)  # fmt: skip
    summary = evaluate(cfg, tmp_path / "s.db", progress=False)
    assert (summary.ran, summary.errors) == (1, 0), summary.error_reasons
    with ResultStore(tmp_path / "s.db", readonly=True) as store:
        assert [r.key.policy for r in store.results()] == [
            f"noise(0.1):bc:{tmp_path.resolve() / 'p' / 'bc.safetensors'}"
        ]
    again = replace(cfg, policies=(f"noise(0.1):bc:{tmp_path / 'p' / 'bc.safetensors'}",))
    assert evaluate(again, tmp_path / "s.db", progress=False).ran == 0


def test_a_migration_killed_before_its_file_moves_finishes_them_at_the_next_open(tmp_path, monkeypatch):
    wm, _ = _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "runs" / "old.db"
    _version_2_store(path, [("random:", "worldmodel:artifacts/wm", 0, True)])

    def killed(self):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(ResultStore, "_finish_moves", killed)
        try:
            ResultStore(path)
        except KeyboardInterrupt:
            pass
    with ResultStore(path) as store:  # the keys were migrated; the files move now
        (r,) = store.results()
        assert r.key.env == wm and (path.parent / r.video).is_file()
        assert (path.parent / rollout_file(r.key, 0, FRAMES, path.parent)).is_file()
        assert store._db.execute("SELECT count(*) FROM pending_moves").fetchone()[0] == 0


def test_a_store_from_before_canonical_keys_is_upgraded_before_a_merge_takes_it(tmp_path, monkeypatch, capsys):
    from wpe.cli.main import main

    _checkout(tmp_path)
    monkeypatch.chdir(tmp_path)
    old = tmp_path / "runs" / "shard.db"
    _version_2_store(old, [("random:", "worldmodel:artifacts/wm", 0, True)])
    assert main(["merge-results", "--into", str(tmp_path / "all.db"), str(old)]) == 2
    assert f"wpe merge-results --into {old}" in capsys.readouterr().err
    assert main(["merge-results", "--into", str(old)]) == 0
    assert main(["merge-results", "--into", str(tmp_path / "all.db"), str(old)]) == 0
    with ResultStore(tmp_path / "all.db", readonly=True) as store:
        assert len(store.results(env="worldmodel:artifacts/wm")) == 1


def test_shards_split_alike_from_checkouts_at_other_paths_and_far_paths_stay_absolute(tmp_path):
    from wpe.evaluation.store import select_shard

    def plan(root: str) -> list:
        return plan_grid("r", [f"bc:{root}/p/bc.safetensors"], ["reach-v3"], range(40), f"worldmodel:{root}/wm", "sim")

    for shard in ("0/3", "1/3", "2/3"):
        here = [i for _, i in select_shard(plan("/home/a/wpe"), shard)]
        assert here == [i for _, i in select_shard(plan("/scratch/job7/wpe"), shard)] and 5 < len(here) < 25
    store_dir = Path("/scratch/alice/wpe/runs")
    assert relative_to("worldmodel:/scratch/shared/wm", store_dir) == "worldmodel:/scratch/shared/wm"
    assert relative_to("worldmodel:/scratch/alice/data/wm", store_dir) == "worldmodel:../../data/wm"
