"""OS and SQLite failures (disk full, ...) in `wpe data convert` and `wpe evaluate` end in one
`wpe: error:` line naming the path and a non-zero exit, and leave only whole episodes behind."""

from __future__ import annotations

import errno
import os
import sqlite3
from pathlib import Path

import numpy as np

from wpe.cli.main import main
from wpe.data import Episode, native, open_dataset
from wpe.data.native import write_episode_files
from wpe.evaluation.store import ResultStore

FULL = os.strerror(errno.ENOSPC)


def _one_error_line(err: str) -> str:
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.startswith("wpe:")]
    assert len(lines) == 1, err
    return lines[0]


def _source(root: Path, n: int = 4) -> Path:
    for i in range(n):
        frames = np.full((6, 16, 16, 3), 40 * i, np.uint8)
        actions = np.random.default_rng(i).standard_normal((6, 3)).astype(np.float32)
        write_episode_files(root, f"train/ep{i}", Episode(frames=frames, actions=actions, task="push-v3"), fps=10)
    return root


def test_convert_on_a_full_disk_is_one_line_and_keeps_whole_episodes(tmp_path, monkeypatch, capsys):
    src, dst = _source(tmp_path / "src"), tmp_path / "dst"
    save, calls = np.savez_compressed, []

    def savez(path, **arrays):  # the third episode's npz finds the disk full
        calls.append(path)
        if len(calls) == 3:
            raise OSError(errno.ENOSPC, FULL, str(path))
        save(path, **arrays)

    monkeypatch.setattr(np, "savez_compressed", savez)
    assert main(["data", "convert", str(src), str(dst)]) == 1
    assert _one_error_line(capsys.readouterr().err) == f"wpe: error: {calls[2]}: {FULL}"
    # What was committed is whole and readable; the failed write left no temporary file.
    ds = open_dataset(dst)
    assert [r.episode_id for r in ds.records()] == ["train/ep0", "train/ep1"]
    assert all(ds.load(r.episode_id).frames.shape == (6, 16, 16, 3) for r in ds.records())
    assert not [p for p in dst.rglob(".*")]
    monkeypatch.setattr(np, "savez_compressed", save)
    assert main(["data", "convert", str(src), str(dst)]) == 0  # space freed: the convert resumes
    assert len(open_dataset(dst).records()) == 4


EVALUATE = ["evaluate", "--env", "metaworld", "--policy", "random:", "--tasks", "reach-v3", "--episodes", "4",
            "--max-steps", "8", "--batch-size", "2", "--no-videos"]  # fmt: skip


class _FullDisk:
    """A store connection on a full disk: SQLite refuses to add an episode row."""

    def __init__(self, db: sqlite3.Connection):
        self._db = db

    def execute(self, sql: str, *args):
        if "INSERT INTO episodes" in sql:
            raise sqlite3.OperationalError("database or disk is full")
        return self._db.execute(sql, *args)

    def __getattr__(self, name: str):
        return getattr(self._db, name)

    def __enter__(self):
        return self._db.__enter__()

    def __exit__(self, *exc):
        return self._db.__exit__(*exc)


def test_evaluate_with_a_full_store_disk_is_one_line_and_resumes(tmp_path, monkeypatch, capsys):
    store = tmp_path / "s.db"
    record, calls = ResultStore.record, []

    def full_record(self, result):  # the disk is full from the third episode on
        calls.append(result.key)
        if len(calls) == 3:
            self._db = _FullDisk(self._db)
        return record(self, result)

    monkeypatch.setattr(ResultStore, "record", full_record)
    assert main([*EVALUATE, "--store", str(store)]) != 0
    assert _one_error_line(capsys.readouterr().err) == f"wpe: error: {store}: database or disk is full"
    with ResultStore(store, readonly=True) as s:
        rows = s.results()
        assert [r.key for r in rows] == calls[:2] and all(r.status == "ok" for r in rows)
        assert s._db.execute("SELECT count(*) FROM claims").fetchone()[0] == 0  # released on the way out
    monkeypatch.setattr(ResultStore, "record", record)
    assert main([*EVALUATE, "--store", str(store)]) == 0
    with ResultStore(store, readonly=True) as s:
        assert len(s.results()) == 4


def test_evaluate_record_dataset_on_a_full_disk_is_one_line(tmp_path, monkeypatch, capsys):
    store, data = tmp_path / "s.db", tmp_path / "data"
    write_json = native.write_json

    def full_meta(path, obj):  # the episodes are written; completing the dataset's meta.json finds the disk full
        if obj["complete"]:
            raise OSError(errno.ENOSPC, FULL, str(path))
        write_json(path, obj)

    monkeypatch.setattr(native, "write_json", full_meta)
    assert main([*EVALUATE, "--store", str(store), "--record", str(data)]) == 1
    assert _one_error_line(capsys.readouterr().err) == f"wpe: error: {data / 'meta.json'}: {FULL}"
    with ResultStore(store, readonly=True) as s:
        assert len(s.results()) == 4 and all(r.status == "ok" for r in s.results())
    ds = open_dataset(data)  # the dataset's episodes are whole, it is only not marked complete
    assert len(ds.records()) == 4 and all(len(ds.load(r.episode_id)) == 9 for r in ds.records())
