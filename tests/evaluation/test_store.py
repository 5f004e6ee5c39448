"""The SQLite results store: plan/done/pending, crash-restart, re-scoring, shard merges."""

from __future__ import annotations

import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from crash_worker import POLICIES, SEEDS, TASKS, outcome

from wpe.evaluation.store import (
    CLAIM_TTL_S,
    EpisodeKey,
    EpisodeResult,
    ResultStore,
    StoreError,
    parse_shard,
    plan_grid,
    select_shard,
)

WORKER = Path(__file__).with_name("crash_worker.py")


def _content(path: Path) -> list[tuple]:
    """Everything a result means (not timings or timestamps), in a canonical order."""
    with ResultStore(path) as store:
        return sorted((r.key, r.episode_index, r.status, r.success, r.score, r.video, r.error) for r in store.results())


def _run_all(path: Path) -> None:
    with ResultStore(path) as store:
        store.plan(plan_grid("run1", POLICIES, TASKS, SEEDS, "worldmodel:wm1", "sim"))
        for key, index in store.pending("run1"):
            store.record(outcome(key, index))


def test_plan_done_pending(tmp_path):
    with ResultStore(tmp_path / "r.db") as store:
        grid = plan_grid("r", ["a", "b"], ["reach"], [3, 4, 5], "metaworld", "sim")
        assert store.plan(grid) == 6 and store.plan(grid) == 0  # planning is idempotent
        assert store.planned("r") == grid
        key, index = grid[0]
        assert store.record(EpisodeResult(key, index, "ok", success=True, score=1.0, timings={"env_s": 0.5}))
        assert not store.record(EpisodeResult(key, index, "ok", success=False))  # duplicate ignored
        err_key, err_index = grid[1]
        assert store.record(EpisodeResult(err_key, err_index, "error", error="timeout: slow"))
        assert store.done("r") == {key, err_key}
        assert len(store.pending("r")) == 4 and len(store.pending("r", retry_errors=True)) == 5
        assert store.record(EpisodeResult(err_key, err_index, "ok", success=True))  # a retry replaces the error
        assert not store.record(EpisodeResult(err_key, err_index, "error", error="late"))
        rows = store.results(policy="a")
        assert [(r.key.seed, r.status, r.success) for r in rows] == [(3, "ok", True), (4, "ok", True)]
        assert rows[0].timings == {"env_s": 0.5} and rows[0].created_at.endswith("+00:00")
        assert store.outcomes("metaworld", "sim") == {("a", "reach"): [1.0, 1.0]}
        with pytest.raises(StoreError, match="unknown filter"):
            store.results(colour="red")
    with sqlite3.connect(tmp_path / "r.db") as db:
        assert db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_secrets_are_not_stored(tmp_path):
    spec = "openpi:ws://h:1?api_key=s3cr3t&image_key=img"
    with ResultStore(tmp_path / "r.db") as store:
        key = EpisodeKey("r", spec, "reach", 0, "metaworld", "sim")
        store.plan([(key, 0)])
        store.record(EpisodeResult(key, 0, "error", error=f"policy {spec}: timeout"))
        assert store.pending("r") == []  # the scrubbed key still matches its plan entry
    files = [p for p in tmp_path.iterdir() if p.name.startswith("r.db")]
    assert files and not any(b"s3cr3t" in p.read_bytes() for p in files)
    assert _content(tmp_path / "r.db")[0][0].policy == "openpi:ws://h:1?api_key=***&image_key=img"


def test_killed_run_restarts_to_exactly_the_plan(tmp_path):
    path = tmp_path / "crash.db"
    child = subprocess.Popen([sys.executable, str(WORKER), str(path), "0.005"], stdout=subprocess.PIPE, text=True)
    for _ in range(17):
        assert child.stdout.readline() == "stored\n"
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    child.stdout.close()
    assert child.returncode == -signal.SIGKILL
    with ResultStore(path) as store:
        partial = len(store.results())
        assert 17 <= partial < len(store.planned("run1"))
    subprocess.run([sys.executable, str(WORKER), str(path), "0"], check=True, capture_output=True)
    reference = tmp_path / "reference.db"
    _run_all(reference)
    content = _content(path)
    assert len(content) == len(POLICIES) * len(TASKS) * len(SEEDS)
    assert len({row[0] for row in content}) == len(content)  # no key twice
    assert content == _content(reference)


def test_rescore_adds_rows_without_rerolling(tmp_path):
    path = tmp_path / "r.db"
    _run_all(path)
    with ResultStore(path) as store:
        source = store.results(reward="sim", status="ok")
        calls = []

        def scorer(r: EpisodeResult) -> tuple[bool, float]:
            calls.append(r.video)
            if r.key.seed == 9:
                raise RuntimeError("unreadable video")
            return r.key.seed % 2 == 0, 0.5

        added = store.rescore(scorer, reward="vlm:test", source_reward="sim")
        assert added == len(source) == len(calls)
        assert store.rescore(scorer, reward="vlm:test", source_reward="sim") == 0  # nothing re-scored twice
        new = store.results(reward="vlm:test")
        assert len(new) == len(source) and len(store.results(reward="sim")) == 60  # originals untouched
        bad = [r for r in new if r.status == "error"]
        assert bad and all(r.key.seed == 9 and "unreadable video" in r.error for r in bad)
        assert all(r.success == (r.key.seed % 2 == 0) for r in new if r.status == "ok")
        assert {r.video for r in new} == {r.video for r in source}


def test_shard_merge_is_idempotent(tmp_path):
    grid = plan_grid("run1", POLICIES, TASKS, SEEDS, "worldmodel:wm1", "sim")
    shards = [list(select_shard(grid, f"{i}/3")) for i in range(3)]
    assert sorted(e for s in shards for e in s) == sorted(grid) and all(shards)  # a partition
    assert list(select_shard(reversed(grid), "1/3")) == list(reversed(shards[1]))  # order-free
    paths = []
    for i, shard in enumerate(shards):
        paths.append(tmp_path / f"shard{i}.db")
        with ResultStore(paths[-1]) as store:
            store.plan(shard)
            for key, index in shard:
                store.record(outcome(key, index))
    merged = tmp_path / "merged.db"
    with ResultStore(merged) as store:
        assert store.merge(paths) == len(grid)
        assert store.merge(paths) == 0
        assert store.merge(paths[:1]) == 0
        assert store.pending("run1") == [] and len(store.planned("run1")) == len(grid)
    reference = tmp_path / "reference.db"
    _run_all(reference)
    assert _content(merged) == _content(reference)
    with ResultStore(merged) as store, pytest.raises(StoreError, match="no such results store"):
        store.merge([tmp_path / "missing.db"])


def test_parse_shard():
    assert parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "-1/2", "1", "a/b", "1/0"):
        with pytest.raises(StoreError, match="shard must be i/n"):
            parse_shard(bad)


def test_reward_errors_are_judged_again_from_their_video(tmp_path):
    with ResultStore(tmp_path / "r.db") as store:
        grid = plan_grid("r", ["a"], ["reach"], [0, 1, 2, 3], "metaworld", "vlm:m")
        store.plan(grid)
        (k0, i0), (k1, i1), (k2, i2), (k3, i3) = grid
        store.record(EpisodeResult(k0, i0, "ok", success=True, video="videos/0.mp4"))
        store.record(EpisodeResult(k1, i1, "error", video="videos/1.mp4", error="reward_error: no verdict: HTTP 500",
                                   timings={"policy_s": 2.0}))  # fmt: skip
        store.record(EpisodeResult(k2, i2, "error", error="raised: policy crashed"))  # no rollout to judge
        store.record(EpisodeResult(k3, i3, "error", error="reward_error: RuntimeError: no video kept"))
        assert [r.reward_error for r in store.results()] == [False, True, False, True]
        judged = []

        def scorer(r: EpisodeResult) -> tuple[bool, float]:
            judged.append(r.key.seed)
            return False, 0.0

        assert store.rescore(scorer, reward="vlm:m", source_reward="vlm:m") == 1  # the same reward: its errors
        assert judged == [1]
        row = store.results(seed=1)[0]
        assert (row.status, row.success, row.video, row.error) == ("ok", False, "videos/1.mp4", None)
        assert row.timings["policy_s"] == 2.0 and "reward_s" in row.timings  # the rollout's timings are kept
        assert store.rescore(scorer, reward="vlm:m", source_reward="vlm:m") == 0 and judged == [1]
        # Another reward judges the finished rollouts: the ok one and a reward error's, not a policy error.
        assert store.rescore(scorer, reward="classifier:c", source_reward="vlm:m") == 2
        assert {r.key.seed for r in store.results(reward="classifier:c")} == {0, 1}


def test_reward_credentials_are_not_stored(tmp_path):
    reward = "vlm:gpt-4o@https://user:pa55word@host/v1?api_key=s3cr3t"
    with ResultStore(tmp_path / "r.db") as store:
        grid = plan_grid("r", ["a"], ["reach"], [0], "metaworld", reward)
        store.plan(grid)
        store.check_settings("r", "metaworld", reward, {"max_steps": 8})
        store.check_settings("r", "metaworld", reward, {"max_steps": 8})  # the stored record matches
        store.record(EpisodeResult(grid[0][0], 0, "error", error=f"reward_error: {reward}: HTTP 500"))
        assert grid[0][0].reward == "vlm:gpt-4o@https://***@host/v1?api_key=***"
        assert store.pending("r") == [] and len(store.results(reward=reward)) == 1  # queried by the raw spec
        assert list(store.outcomes("metaworld", reward)) == [("a", "reach")]
    files = [p for p in tmp_path.iterdir() if p.name.startswith("r.db")]
    assert files and not any(b"pa55word" in p.read_bytes() or b"s3cr3t" in p.read_bytes() for p in files)


def test_read_only_open_changes_nothing(tmp_path):
    path = tmp_path / "r.db"
    _run_all(path)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    assert list(before) == ["r.db"]
    with ResultStore(path, readonly=True) as store:
        assert len(store.results()) == 60 and store.readonly
        with pytest.raises(StoreError, match="opened read-only"):
            store.plan([])
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store._db.execute("UPDATE episodes SET success = 1")
    merged = tmp_path / "sub" / "merged.db"
    with ResultStore(merged) as store:
        assert store.merge([path]) == 60  # a merge only reads its sources
    assert {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir() if p.is_file()} == before
    # A store a run is writing (its WAL not yet checkpointed) is read through the WAL.
    with ResultStore(tmp_path / "live.db") as live:
        key, index = plan_grid("r", ["a"], ["reach"], [7], "metaworld", "sim")[0]
        live.record(EpisodeResult(key, index, "ok", success=True))
        assert (tmp_path / "live.db-wal").stat().st_size > 0
        with ResultStore(tmp_path / "live.db", readonly=True) as reader:
            assert [r.key for r in reader.results()] == [key]
    # Nothing is created where a store was only to be read; a file that is not a store is refused.
    with pytest.raises(StoreError, match="no such results store"):
        ResultStore(tmp_path / "none.db", readonly=True)
    assert not (tmp_path / "none.db").exists()
    (tmp_path / "junk.db").write_bytes(b"not a database" * 100)
    with pytest.raises(StoreError, match="not a usable results store"):
        ResultStore(tmp_path / "junk.db", readonly=True)
    sqlite3.connect(tmp_path / "other.db").execute("CREATE TABLE t (x)").connection.close()
    with pytest.raises(StoreError, match="not a results store"):
        ResultStore(tmp_path / "other.db", readonly=True)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_claims_split_the_work_and_a_dead_process_blocks_nothing(tmp_path):
    path = tmp_path / "s.db"
    plan = plan_grid("run1", POLICIES, TASKS, SEEDS, "metaworld", "sim")
    with ResultStore(path) as a, ResultStore(path) as b:
        a.plan(plan)
        first, second = plan[:3], plan[3:]
        assert a.claim(first) == (first, {})
        # b is another live claimant (here: another store object of this process, as of a live pid).
        a._db.execute("UPDATE claims SET pid = ?", (os.getppid(),))
        a._db.commit()
        claimed, others = b.claim(plan)
        assert claimed == second and others == {f"pid {os.getppid()} on {a._host}": 3}
        for key, index in first[:2]:
            a.record(outcome(key, index))
        a.release_claims()
        # Released: what a did not store is free again, what it stored is done (b's own claims stay b's).
        assert b.claim(plan) == ([first[2], *second], {})
    with ResultStore(path) as c:
        # Claims of a process that is gone (here, killed on this host) are taken over.
        c._db.execute(
            "INSERT INTO claims VALUES (?, ?, ?, ?, ?, ?, 'x', ?, ?, ?)",
            (*(getattr(first[2][0], f) for f in ("run_id", "policy", "task", "seed", "env", "reward")),
             _dead_pid(), c._host, time.time()),
        )  # fmt: skip
        c._db.commit()
        assert c.claim([first[2]]) == ([first[2]], {})
        # Another host's claim holds while its heartbeat is fresh, and is taken over once it is not.
        c._db.execute("UPDATE claims SET owner = 'y', pid = 1, host = 'elsewhere'")
        c._db.commit()
        assert c.claim([first[2]]) == ([], {"pid 1 on elsewhere": 1})
        c._db.execute("UPDATE claims SET heartbeat = ?", (time.time() - CLAIM_TTL_S - 1,))
        c._db.commit()
        assert c.claim([first[2]]) == ([first[2]], {})
    with ResultStore(path) as d:  # closing released every claim
        assert d._db.execute("SELECT count(*) FROM claims").fetchone()[0] == 0


def test_sqlite_failures_name_the_store(tmp_path):
    path = tmp_path / "s.db"
    key, index = plan_grid("run1", POLICIES, TASKS, SEEDS, "metaworld", "sim")[0]
    with ResultStore(path) as holder, ResultStore(path) as store:
        holder._db.execute("BEGIN IMMEDIATE")  # holds the write lock
        store._db.execute("PRAGMA busy_timeout = 10")
        with pytest.raises(StoreError, match=rf"^{re.escape(str(path))}: database is locked$"):
            store.record(outcome(key, index))
        holder._db.rollback()
        assert store.record(outcome(key, index))


# Claims the first three planned episodes of run1, stores the first two, says so and waits to be killed.
CLAIMER = """
import sys, time
from crash_worker import outcome
from wpe.evaluation.store import ResultStore

with ResultStore(sys.argv[1]) as store:
    mine, _ = store.claim(store.planned("run1")[:3])
    for key, index in mine[:2]:
        store.record(outcome(key, index))
    print("claimed", flush=True)
    time.sleep(600)
"""


def _killed_claimer(path: Path) -> subprocess.Popen:
    """A process that claimed episodes of the store at ``path``, killed by SIGKILL and not reaped: a
    zombie, as a killed evaluation stays under a parent (or a container's init) that reaps nothing."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(WORKER.parent), *sys.path])}
    proc = subprocess.Popen([sys.executable, "-c", CLAIMER, str(path)], stdout=subprocess.PIPE, text=True, env=env)
    assert proc.stdout.readline() == "claimed\n"
    proc.kill()
    os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOWAIT)  # it has exited; left unreaped
    return proc


@pytest.mark.skipif(not hasattr(os, "waitid") or not Path("/proc/self/stat").exists(), reason="Linux only")
def test_a_killed_holder_that_is_not_reaped_yet_blocks_nothing(tmp_path):
    path = tmp_path / "s.db"
    plan = plan_grid("run1", POLICIES, TASKS, SEEDS, "metaworld", "sim")
    with ResultStore(path) as store:
        store.plan(plan)
        plan = store.planned("run1")  # in the order the claimer took its three
    proc = _killed_claimer(path)
    try:
        with ResultStore(path) as store:
            # Today its pid answers os.kill, and its one unstored claim is left to it "as it finishes".
            assert store.claim(plan) == (plan[2:], {})
    finally:
        proc.wait()
        proc.stdout.close()


def test_claims_of_a_gone_holder_do_not_outlive_the_run(tmp_path):
    path = tmp_path / "s.db"
    plan = plan_grid("run1", POLICIES, TASKS, SEEDS, "metaworld", "sim")
    with ResultStore(path) as a, ResultStore(path) as live:
        a.plan(plan)
        assert live.claim(plan[-1:]) == (plan[-1:], {})
        live._db.execute("UPDATE claims SET pid = ?", (os.getppid(),))  # as of another live process
        live._db.commit()
        # A gone process (killed on this host) claimed three episodes and stored two of them.
        dead = _dead_pid()
        a._db.executemany(
            "INSERT INTO claims VALUES (?, ?, ?, ?, ?, ?, 'x', ?, ?, ?)",
            [(*(getattr(k, f) for f in ("run_id", "policy", "task", "seed", "env", "reward")), dead, a._host,
              time.time()) for k, _ in plan[:3]],
        )  # fmt: skip
        a._db.commit()
        for key, index in plan[:2]:
            a.record(outcome(key, index))
        claimed, _ = a.claim(plan)
        assert claimed == plan[2:-1]
        for key, index in claimed:
            a.record(outcome(key, index))
        a.release_claims()
        # The run is complete: no claim of the gone process is left; the live one's stays its own.
        rows = a._db.execute("SELECT owner, pid FROM claims").fetchall()
        assert [tuple(r) for r in rows] == [(live._owner, os.getppid())]
    with ResultStore(path) as store:
        assert store._db.execute("SELECT count(*) FROM claims").fetchone()[0] == 0
