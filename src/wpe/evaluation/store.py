"""SQLite store of evaluation episodes: one row per finished episode, written as it ends.

An episode is identified by ``EpisodeKey`` (run, policy, task, seed, env, reward source);
the table holds at most one row per key. A run first records its plan; a run that was
killed and restarted asks ``pending()`` for what is left, so it ends with exactly the
planned episodes, none twice. Each insert is its own transaction in WAL mode, so a killed
process loses at most the episode it was writing.

Extra world-model samples (``wpe evaluate --samples K``: the same start rolled out again under
other sampling noise, to measure the world model's disagreement with itself) live in a table of
their own, ``samples``, one row per (key, sample >= 1); the episode itself is sample 0. Nothing
that reads outcomes (``results``, ``outcomes``, ``compare``, reports) sees them, so they are never
pooled into a value and every start keeps one episode row to pair with its true outcome; only
``samples()`` reads them.

Re-scoring stored videos with another reward model adds rows under the new reward source
(same run, policy, task, seed, env) without re-rolling. An episode whose rollout finished but
whose judge gave no verdict is an error row with a ``reward_error:`` reason and its video: it is
re-judged from that video (``rescore`` under the same reward, ``evaluate --retry-errors``).
Shard stores (``--shard i/n``) merge into one; merging twice adds nothing. Policy and reward
specs are stored scrubbed of credentials.

Keys name runs, rewards and checkpoints by canonical spec (`wpe.identity`): a file is one thing
however a spec typed its path, so stores written from other directories, or by ``wpe demo`` and a
hand-run ``wpe evaluate``, pair their episodes. On disk a path is relative to the store's directory
where the two lie in one checkout or home (`wpe.identity.relative_to`), so a checkout moved with its
stores resumes them. Stores of schema 2 or older kept specs as typed (relative to the writer's
working directory): the first read-write open rewrites their keys and then moves their rollout
files (`_migrate`; the moves are recorded first, so a kill between the two is finished by the next
open); read-only, their keys are read as typed, resolved against the working directory, and their
rollout files other than the video are not found (`rollout_file` names today's layout). A merge
refuses such a source until it is upgraded (`wpe merge-results --into OLD`).

A store is opened read-write by whatever writes it and read-only (``readonly=True``) by
whatever only reads it (``compare``, ``report``, merge sources), so a store on read-only media
or in another user's directory can be read, and reading it changes no file.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import socket
import sqlite3
import threading
import time
import urllib.parse
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import astuple, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from wpe.errors import WpeError
from wpe.identity import absolute_from, canonical, location_free, map_paths, relative_to
from wpe.secrets import scrub_spec

# 2 added the samples and sample_claims tables (created on the first read-write open of a version-1
# store; a version-1 store opened read-only simply has no samples). 3: keys hold canonical specs,
# their paths relative to the store's directory (`wpe.identity`).
SCHEMA_VERSION = 3
_SPECS = ("policy", "env", "reward")  # the key columns that name files
# The reason of an episode whose rollout finished but whose reward model gave no verdict (it
# raised, or a VLM judge got no answer past its retries): the rollout is kept, only the judging
# is retried.
REWARD_ERROR = "reward_error"
_KEY = ("run_id", "policy", "task", "seed", "env", "reward")
_COLUMNS = _KEY + ("episode_index", "status", "success", "score", "video", "timings", "error", "created_at")
_SAMPLE_KEY = _KEY + ("sample",)
_SAMPLE_COLUMNS = _SAMPLE_KEY + _COLUMNS[len(_KEY) :]
_ROW_COLUMNS = """episode_index INTEGER NOT NULL,
    status TEXT NOT NULL CHECK (status IN ('ok', 'error')),
    success INTEGER CHECK (success IN (0, 1)),
    score REAL,
    video TEXT,
    timings TEXT NOT NULL DEFAULT '{}',
    error TEXT,
    created_at TEXT NOT NULL"""
_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS plan (
    run_id TEXT NOT NULL, policy TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL,
    env TEXT NOT NULL, reward TEXT NOT NULL, episode_index INTEGER NOT NULL,
    UNIQUE ({", ".join(_KEY)})
);
CREATE TABLE IF NOT EXISTS episodes (
    id INTEGER PRIMARY KEY,
    run_id TEXT NOT NULL, policy TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL,
    env TEXT NOT NULL, reward TEXT NOT NULL, {_ROW_COLUMNS},
    UNIQUE ({", ".join(_KEY)})
);
CREATE INDEX IF NOT EXISTS episodes_by_cell ON episodes (env, reward, policy, task);
CREATE TABLE IF NOT EXISTS settings (
    run_id TEXT NOT NULL, env TEXT NOT NULL, reward TEXT NOT NULL, value TEXT NOT NULL,
    UNIQUE (run_id, env, reward)
);
CREATE TABLE IF NOT EXISTS claims (
    run_id TEXT NOT NULL, policy TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL,
    env TEXT NOT NULL, reward TEXT NOT NULL,
    owner TEXT NOT NULL, pid INTEGER NOT NULL, host TEXT NOT NULL, heartbeat REAL NOT NULL,
    UNIQUE ({", ".join(_KEY)})
);
CREATE TABLE IF NOT EXISTS samples (
    id INTEGER PRIMARY KEY,
    run_id TEXT NOT NULL, policy TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL,
    env TEXT NOT NULL, reward TEXT NOT NULL, sample INTEGER NOT NULL CHECK (sample >= 1), {_ROW_COLUMNS},
    UNIQUE ({", ".join(_SAMPLE_KEY)})
);
CREATE TABLE IF NOT EXISTS pending_moves (src TEXT NOT NULL, dst TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sample_claims (
    run_id TEXT NOT NULL, policy TEXT NOT NULL, task TEXT NOT NULL, seed INTEGER NOT NULL,
    env TEXT NOT NULL, reward TEXT NOT NULL, sample INTEGER NOT NULL,
    owner TEXT NOT NULL, pid INTEGER NOT NULL, host TEXT NOT NULL, heartbeat REAL NOT NULL,
    UNIQUE ({", ".join(_SAMPLE_KEY)})
);
"""
# A claim whose owner's heartbeat is older than this is taken over (its process is gone or
# hung); on the owner's own host a claim is taken over as soon as its process is gone.
CLAIM_TTL_S = 600.0
HEARTBEAT_S = 30.0


def _upsert(table: str, columns: Sequence[str], key: Sequence[str]) -> str:
    """The insert of a row into ``table``: an error row gives way to a later ok row for the same
    key (a retry); nothing else is ever overwritten, which keeps restarts and merges idempotent."""
    return f"""
INSERT INTO {table} ({", ".join(columns)}) {{source}}
ON CONFLICT ({", ".join(key)}) DO UPDATE SET
    {", ".join(f"{c} = excluded.{c}" for c in columns[len(key) :])}
WHERE {table}.status = 'error' AND excluded.status = 'ok'
"""


_UPSERT = _upsert("episodes", _COLUMNS, _KEY)
_UPSERT_SAMPLE = _upsert("samples", _SAMPLE_COLUMNS, _SAMPLE_KEY)


class StoreError(WpeError, ValueError):
    """The results store file or a row is unusable."""


class SettingsError(StoreError):
    """A run resumed with other settings than it was started with (`ResultStore.check_settings`)."""


@dataclass(frozen=True, order=True)
class EpisodeKey:
    run_id: str
    policy: str  # policy spec, scrubbed of credentials on construction
    task: str
    seed: int
    env: str  # "worldmodel:RUN" or "metaworld"
    reward: str  # reward source: "sim", "vlm:MODEL", ..., scrubbed of credentials on construction

    def __post_init__(self) -> None:
        object.__setattr__(self, "policy", scrub_spec(canonical(self.policy)))
        object.__setattr__(self, "env", canonical(self.env))
        object.__setattr__(self, "reward", scrub_spec(canonical(self.reward)))
        object.__setattr__(self, "seed", int(self.seed))


@dataclass
class EpisodeResult:
    key: EpisodeKey
    episode_index: int
    status: str  # "ok" or "error"
    success: bool | None = None  # None when the reward source gave no verdict, or on error
    score: float | None = None
    video: str | None = None
    timings: dict[str, float] = field(default_factory=dict)  # seconds: policy_s, env_s, reward_s, ...
    error: str | None = None  # "reason: message" of the failure
    created_at: str = ""  # UTC, set when stored
    sample: int = 0  # 0: the episode; k >= 1: an extra world-model sample of its start (the samples table)

    def __post_init__(self) -> None:
        if self.status not in ("ok", "error"):
            raise StoreError(f"episode status must be 'ok' or 'error', got {self.status!r}")
        if self.sample < 0:
            raise StoreError(f"episode sample must be >= 0 (0: the episode itself), got {self.sample}")

    @property
    def outcome(self) -> float | None:
        """1.0 / 0.0, or None for an error or a missing verdict (left out of success rates)."""
        return float(self.success) if self.status == "ok" and self.success is not None else None

    @property
    def reward_error(self) -> bool:
        """An error of the reward model on a finished rollout (not of the rollout itself)."""
        return self.status == "error" and (self.error or "").startswith(f"{REWARD_ERROR}:")


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _row(key: tuple[Any, ...], r: EpisodeResult) -> tuple[Any, ...]:
    """The row of ``r`` in its table, after its ``key`` columns as the store writes them: episodes
    (sample 0) or samples (the sample after the key)."""
    success = None if r.success is None else int(bool(r.success))
    error = None if r.error is None else scrub_spec(r.error)
    sample = (r.sample,) if r.sample else ()
    return (*key, *sample, r.episode_index, r.status, success,
            r.score, r.video, json.dumps(r.timings, sort_keys=True), error, r.created_at or _now())  # fmt: skip


def _result(key: EpisodeKey, row: sqlite3.Row) -> EpisodeResult:
    success = None if row["success"] is None else bool(row["success"])
    sample = row["sample"] if "sample" in row.keys() else 0
    return EpisodeResult(key, row["episode_index"], row["status"], success, row["score"], row["video"],
                         json.loads(row["timings"]), row["error"], row["created_at"], sample)  # fmt: skip


def _tables(sample: int) -> tuple[str, str, str, tuple[int, ...]]:
    """Where sample ``sample`` of an episode lives: (rows table, claims table, the SQL condition
    that picks the sample, its parameters). Sample 0 is the episode row itself."""
    if sample == 0:
        return "episodes", "claims", "", ()
    return "samples", "sample_claims", " AND sample = ?", (sample,)


class ResultStore:
    """An open results store; use as a context manager or call ``close()``.

    ``readonly``: only read (the file must exist): nothing is created or changed, and a write
    raises StoreError."""

    def __init__(self, path: str | Path, readonly: bool = False):
        self.path = Path(path)
        self.readonly = readonly
        self.as_typed = False  # keys as typed, of a store before schema 3 read read-only
        self._written: dict[str, str] = {}  # canonical spec -> as written here, and back: few distinct specs
        self._read: dict[str, str] = {}
        try:
            if readonly:
                self._db = _connect_readonly(self.path)
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(_uri(self.path), uri=True, timeout=60.0)
        except sqlite3.DatabaseError as exc:
            raise StoreError(f"{self.path}: not a usable results store ({exc})") from None
        self._db.row_factory = sqlite3.Row
        # Who claims episodes through this store (see ``claim``).
        self._owner, self._host = uuid.uuid4().hex, socket.gethostname()
        self._beat: threading.Thread | None = None
        self._stop = threading.Event()
        self.has_samples = True  # a samples table (a version-1 store read read-only has none)
        try:
            version = self._db.execute("PRAGMA user_version").fetchone()[0]
            if version > SCHEMA_VERSION:
                raise StoreError(f"{self.path}: store schema version {version}, this wpe reads <= {SCHEMA_VERSION}")
            if readonly:
                tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
                if missing := sorted({"plan", "episodes", "settings"} - tables):
                    raise StoreError(f"{self.path}: not a results store (no table {', '.join(missing)})")
                self.has_samples = "samples" in tables
                self.as_typed = version < 3
                return
            self._db.execute("PRAGMA journal_mode=WAL")
            # NORMAL is durable against a killed process in WAL mode; only power loss can
            # drop the last commits.
            self._db.execute("PRAGMA synchronous=NORMAL")
            with self._db:
                self._db.executescript(_SCHEMA)
            with self._tx(immediate=True):  # another writer may be migrating: it goes first, once
                if 0 < self._db.execute("PRAGMA user_version").fetchone()[0] < 3:
                    self._migrate()
                self._db.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            self._finish_moves()
        except StoreError:
            self._db.close()
            raise
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise StoreError(f"{self.path}: not a usable results store ({exc})") from None

    def _writing(self) -> None:
        if self.readonly:
            raise StoreError(f"{self.path}: the store was opened read-only")

    # --- keys as written: canonical specs, paths relative to the store ---------------------

    def written(self, spec: str) -> str:
        """A canonical spec as this store writes it (`wpe.identity.relative_to`)."""
        if spec not in self._written:
            self._written[spec] = spec if self.as_typed else relative_to(spec, self.path.parent)
        return self._written[spec]

    def _in(self, spec: str) -> str:
        """The canonical form of a spec this store wrote."""
        if spec not in self._read:
            self._read[spec] = canonical(spec) if self.as_typed else absolute_from(spec, self.path.parent)
        return self._read[spec]

    def _key(self, row: sqlite3.Row) -> EpisodeKey:
        """The key of a row that has the key's columns (`_KEY`)."""
        run_id, policy, task, seed, env, reward = (row[c] for c in _KEY)
        return EpisodeKey(run_id, self._in(policy), task, seed, self._in(env), self._in(reward))

    def _columns(self, k: EpisodeKey) -> tuple[Any, ...]:
        return (k.run_id, self.written(k.policy), k.task, k.seed, self.written(k.env), self.written(k.reward))

    def _filter(self, name: str, value: Any) -> Any:
        """A filter's value as the store writes that column."""
        if name == "env":
            return self.written(canonical(value))
        if name in ("policy", "reward"):
            return self.written(scrub_spec(canonical(value)))
        return value

    def _migrate(self) -> None:
        """Rewrite a store of schema 2 or older to schema 3 (in the open transaction): each key's
        specs as typed become canonical (`_locate`: its writer's working directory is not known)
        and relative to the store; rows that thereby fall on one key merge as `record` merges them
        (an ok row over an error); the moves of the rollout files to their keys' new directories
        (`rollout_dir`) are recorded, for `_finish_moves` after the commit."""
        root, moves = self.path.parent, {}
        typed: dict[str, str] = {}  # spec as typed -> canonical
        for table in ("plan", "settings", "claims", "sample_claims", "episodes", "samples"):
            rows = [dict(r) for r in self._db.execute(f"SELECT * FROM {table}")]
            self._db.execute(f"DELETE FROM {table}")
            for r in rows:
                r.pop("id", None)
                was = dict(r)
                for c in set(_SPECS) & set(r):
                    if r[c] not in typed:
                        typed[r[c]] = map_paths(r[c].strip(), lambda p: _locate(p, root))
                    r[c] = relative_to(typed[r[c]] if c == "env" else scrub_spec(typed[r[c]]), root)
                if "video" in r:
                    old = rollout_dir(was["run_id"], was["env"], was["policy"])
                    new = rollout_dir(r["run_id"], r["env"], r["policy"])
                    moves[old] = new
                    if r["video"] and Path(r["video"]).parts[1:4] == old.parts:
                        parts = Path(r["video"]).parts
                        r["video"] = str(Path(parts[0], new, *parts[4:]))
                values = f"VALUES ({', '.join('?' * len(r))})"
                if table in ("episodes", "samples"):
                    upsert = _UPSERT if table == "episodes" else _UPSERT_SAMPLE
                    self._db.execute(upsert.format(source=values), tuple(r.values()))
                else:
                    self._db.execute(f"INSERT OR IGNORE INTO {table} ({', '.join(r)}) {values}", tuple(r.values()))
        planned = [(str(Path(k, a)), str(Path(k, b))) for a, b in moves.items() if a != b for k in ROLLOUT_KINDS]
        self._db.executemany("INSERT INTO pending_moves VALUES (?, ?)", planned)

    def _finish_moves(self) -> None:
        """Move the rollout files a migration recorded (after its commit: a kill before this
        leaves the moves for the next read-write open)."""
        for src, dst in self._db.execute("SELECT src, dst FROM pending_moves").fetchall():
            _move_tree(self.path.parent / src, self.path.parent / dst)
            with self._tx():
                self._db.execute("DELETE FROM pending_moves WHERE src = ? AND dst = ?", (src, dst))

    @contextmanager
    def _tx(self, immediate: bool = False) -> Iterator[None]:
        """One write transaction; ``immediate`` takes the write lock before reading, so what it
        reads cannot change before it writes. SQLite's own failures (disk full, a read-only file,
        locked past the timeout) become a StoreError naming the store."""
        try:
            if immediate:
                self._db.execute("BEGIN IMMEDIATE")
            with self._db:
                yield
        except sqlite3.OperationalError as exc:
            raise StoreError(f"{self.path}: {exc}") from None

    def close(self) -> None:
        try:
            self.release_claims()
        finally:
            self._db.close()

    def __enter__(self) -> ResultStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- plan -------------------------------------------------------------------------

    def plan(self, entries: Iterable[tuple[EpisodeKey, int]]) -> int:
        """Record (key, episode_index) pairs as planned; returns how many were new."""
        self._writing()
        rows = [(*self._columns(k), int(i)) for k, i in entries]
        with self._tx():
            before = self._db.total_changes
            self._db.executemany(f"INSERT OR IGNORE INTO plan VALUES ({', '.join('?' * 7)})", rows)
            return self._db.total_changes - before

    def run_settings(self, run_id: str, env: str, reward: str) -> dict[str, Any] | None:
        """The settings a run was started with (`check_settings`), None for a run not in the store."""
        row = self._db.execute(
            "SELECT value FROM settings WHERE run_id = ? AND env = ? AND reward = ?",
            (run_id, self._filter("env", env), self._filter("reward", reward)),
        ).fetchone()
        return None if row is None else json.loads(row["value"])

    def check_settings(
        self, run_id: str, env: str, reward: str, settings: dict[str, Any], defaults: dict[str, Any] | None = None
    ) -> None:
        """Record the settings that shape a run's episodes (episode length, sampler, ...), or check
        they match what the run was started with: resuming with other settings would mix two
        experiments in one cell. A setting in ``defaults`` that the stored record lacks (it was
        written before the setting existed) counts as recorded at its default."""
        self._writing()
        env, reward = self._filter("env", env), self._filter("reward", reward)  # as the episode keys store them
        settings = json.loads(json.dumps(settings))
        value = json.dumps(settings, sort_keys=True)
        with self._tx():
            self._db.execute("INSERT OR IGNORE INTO settings VALUES (?, ?, ?, ?)", (run_id, env, reward, value))
        row = self._db.execute(
            "SELECT value FROM settings WHERE run_id = ? AND env = ? AND reward = ?", (run_id, env, reward)
        ).fetchone()
        old = {**json.loads(json.dumps(defaults or {})), **json.loads(row["value"])}
        if old != settings:
            diff = {
                k: (old.get(k), settings.get(k))
                for k in sorted(set(old) | set(settings))
                if old.get(k) != settings.get(k)
            }
            raise SettingsError(
                f"{self.path}: run {run_id!r} ({env}, {reward}) was started with other settings "
                f"(stored, now): {diff}; use another --run-id or store"
            )

    def planned(self, run_id: str) -> list[tuple[EpisodeKey, int]]:
        rows = self._db.execute(
            "SELECT * FROM plan WHERE run_id = ? ORDER BY policy, task, env, reward, episode_index", (run_id,)
        )
        return [(self._key(r), r["episode_index"]) for r in rows]

    def done(self, run_id: str, include_errors: bool = True, sample: int = 0) -> set[EpisodeKey]:
        """Keys of the run's stored episodes (without error rows if ``include_errors`` is False);
        with ``sample`` k >= 1, the keys whose extra sample k is stored."""
        table, _, pick, params = _tables(sample)
        where = pick + ("" if include_errors else " AND status = 'ok'")
        rows = self._db.execute(f"SELECT {', '.join(_KEY)} FROM {table} WHERE run_id = ?{where}", (run_id, *params))
        return {self._key(r) for r in rows}

    def pending(self, run_id: str, retry_errors: bool = False, sample: int = 0) -> list[tuple[EpisodeKey, int]]:
        """Planned episodes not yet stored; with ``retry_errors``, errored ones too. With ``sample``
        k >= 1: the planned episodes whose extra sample k is not stored."""
        done = self.done(run_id, include_errors=not retry_errors, sample=sample)
        return [(k, i) for k, i in self.planned(run_id) if k not in done]

    # --- claims: evaluations of one store split its work -------------------------------

    def claim(
        self, entries: Iterable[tuple[EpisodeKey, int]], retry_errors: bool = False, sample: int = 0
    ) -> tuple[list[tuple[EpisodeKey, int]], dict[str, int]]:
        """Claim, for this store object, the planned ``entries`` that are not stored yet (with
        ``retry_errors``, errored ones count as not stored) and that no other live process holds,
        in one transaction: two processes evaluating one store split its episodes, none run twice.
        Returns the entries claimed and, for the rest still to run, who holds them
        (``{"pid N on HOST": count}``). A claim is held until ``release_claims`` (or ``close``);
        one whose process is gone (on this host: no such pid; elsewhere: no heartbeat for
        CLAIM_TTL_S) is taken over, so a killed run never blocks a later one. With ``sample`` k >= 1
        the same holds for the entries' extra sample k (its own claims, apart from the episodes')."""
        self._writing()
        entries = list(entries)
        if not entries:
            return [], {}
        now, pid = time.time(), os.getpid()
        run_ids = sorted({k.run_id for k, _ in entries})
        _, claims, pick, params = _tables(sample)
        with self._tx(immediate=True):
            self._purge_stale(now)
            held: dict[EpisodeKey, str] = {}
            done: set[EpisodeKey] = set()
            for run_id in run_ids:
                rows = self._db.execute(
                    f"SELECT * FROM {claims} WHERE run_id = ? AND owner != ?{pick}", (run_id, self._owner, *params)
                )
                for r in rows:
                    held[self._key(r)] = _holder(r["pid"], r["host"])
                done |= self.done(run_id, include_errors=not retry_errors, sample=sample)
            mine = [(k, i) for k, i in entries if k not in done and k not in held]
            self._db.executemany(
                f"INSERT OR REPLACE INTO {claims} VALUES ({', '.join('?' * (10 + len(params)))})",
                [(*self._columns(k), *params, self._owner, pid, self._host, now) for k, _ in mine],
            )
            for table in ("claims", "sample_claims"):
                self._db.execute(f"UPDATE {table} SET heartbeat = ? WHERE owner = ?", (now, self._owner))
        others: dict[str, int] = {}
        for k, _ in entries:
            if k in held and k not in done:
                others[held[k]] = others.get(held[k], 0) + 1
        if mine and self._beat is None:
            self._stop.clear()
            self._beat = threading.Thread(target=self._heartbeat, name="wpe-store-heartbeat", daemon=True)
            self._beat.start()
        return mine, others

    @property
    def holder(self) -> str:
        """How `claim` names this process to the other evaluations of the store."""
        return _holder(os.getpid(), self._host)

    def release_claims(self) -> None:
        """Give up this store object's claims (stored or not): a later run takes what is left. The
        claims of holders that are gone go too (`_purge_stale`)."""
        if self._beat is not None:
            self._stop.set()
            self._beat.join()
            self._beat = None
        if self.readonly:
            return
        try:
            with self._db:
                for table in ("claims", "sample_claims"):
                    self._db.execute(f"DELETE FROM {table} WHERE owner = ?", (self._owner,))
            with self._db:
                self._purge_stale(time.time())
        except sqlite3.Error:  # e.g. disk full: the claims of a gone process are taken over anyway
            pass

    def _purge_stale(self, now: float) -> None:
        """Delete the claims of other holders that are gone (`_stale`): a killed process never
        releases its own, and its rows of episodes it stored would otherwise stay for good."""
        pid = os.getpid()
        for table in ("claims", "sample_claims"):
            holders = self._db.execute(
                f"SELECT owner, pid, host, MAX(heartbeat) AS heartbeat FROM {table} WHERE owner != ? GROUP BY owner",
                (self._owner,),
            ).fetchall()
            stale = [(r["owner"],) for r in holders if self._stale(r, now, pid)]
            self._db.executemany(f"DELETE FROM {table} WHERE owner = ?", stale)

    def _stale(self, row: sqlite3.Row, now: float, pid: int) -> bool:
        if now - row["heartbeat"] > CLAIM_TTL_S:
            return True
        if row["host"] != self._host:
            return False
        # On this host: its process is gone, or it is this very process under another store
        # object (an earlier run in this process that did not release).
        return row["pid"] == pid or not _alive(row["pid"])

    def _heartbeat(self) -> None:
        """Keep this object's claims fresh (a thread with its own connection) until released."""
        db = sqlite3.connect(_uri(self.path), uri=True, timeout=60.0)
        try:
            while not self._stop.wait(HEARTBEAT_S):
                try:
                    with db:
                        for table in ("claims", "sample_claims"):
                            db.execute(f"UPDATE {table} SET heartbeat = ? WHERE owner = ?", (time.time(), self._owner))
                except sqlite3.Error:  # a missed beat; the next one tries again
                    pass
        finally:
            db.close()

    # --- episodes ---------------------------------------------------------------------

    def record(self, result: EpisodeResult) -> bool:
        """Store one finished episode (or extra sample, by ``result.sample``) in its own transaction.
        Returns False when it is already stored (a duplicate), True when inserted or when it
        replaced an error row."""
        self._writing()
        upsert, n = (_UPSERT_SAMPLE, len(_SAMPLE_COLUMNS)) if result.sample else (_UPSERT, len(_COLUMNS))
        with self._tx():
            cur = self._db.execute(
                upsert.format(source=f"VALUES ({', '.join('?' * n)})"), _row(self._columns(result.key), result)
            )
            return cur.rowcount > 0

    def results(self, **where: Any) -> list[EpisodeResult]:
        """Stored episodes, filtered by any of run_id, policy, task, seed, env, reward, status.
        Extra world-model samples are not episodes: `samples` reads them."""
        return self._select("episodes", set(_KEY) | {"status"}, where, "episode_index, seed")

    def samples(self, **where: Any) -> list[EpisodeResult]:
        """Stored extra world-model samples (sample >= 1), filtered as `results` and by sample; none
        in a version-1 store opened read-only (it has no samples table)."""
        if not self.has_samples:
            return []
        return self._select("samples", set(_SAMPLE_KEY) | {"status"}, where, "episode_index, seed, sample")

    def _select(self, table: str, allowed: set[str], where: dict[str, Any], order: str) -> list[EpisodeResult]:
        if unknown := sorted(set(where) - allowed):
            raise StoreError(f"unknown filter(s) {unknown}; valid: {sorted(allowed)}")
        where = {c: self._filter(c, v) for c, v in where.items()}
        # Specs as typed (a store before schema 3, read-only) match once read, not as stored.
        late = {c: where.pop(c) for c in _SPECS if c in where} if self.as_typed else {}
        clause = " AND ".join(f"{c} = ?" for c in where) or "1"
        rows = self._db.execute(
            f"SELECT * FROM {table} WHERE {clause} ORDER BY policy, task, env, reward, {order}", tuple(where.values())
        )
        results = [_result(self._key(r), r) for r in rows]
        return [r for r in results if all(getattr(r.key, c) == v for c, v in late.items())]

    def outcomes(self, env: str, reward: str, run_id: str | None = None) -> dict[tuple[str, str], list[float | None]]:
        """Success per episode (None for errors or no verdict) by (policy, task), in episode order."""
        where: dict[str, Any] = {"env": env, "reward": reward} | ({"run_id": run_id} if run_id else {})
        out: dict[tuple[str, str], list[float | None]] = {}
        for r in self.results(**where):
            out.setdefault((r.key.policy, r.key.task), []).append(r.outcome)
        return out

    # --- re-scoring and merging -------------------------------------------------------

    def rescore(
        self,
        scorer: Callable[[EpisodeResult], tuple[bool | None, float | None]],
        reward: str,
        source_reward: str,
        **where: Any,
    ) -> int:
        """Judge stored videos with ``scorer`` and store the verdicts under ``reward``; returns the
        rows added or turned from error to ok. Judged are the videos of ``source_reward`` episodes
        whose rollout finished (ok rows, and rows whose only error was the reward model's) that
        ``reward`` has no row for, and those of ``reward``'s own reward errors, each judged again
        from its own video. So an interrupted re-score resumes, and with ``reward`` equal to
        ``source_reward`` only the failed judgements are retried. A raising scorer gives (or keeps)
        an error row."""
        self._writing()
        reward, source_reward = scrub_spec(canonical(reward)), scrub_spec(canonical(source_reward))
        have = {r.key: r for r in self.results(**where, reward=reward)}
        todo = [(r, r.key) for r in have.values() if r.reward_error and r.video is not None]
        if reward != source_reward:
            for src in self.results(**where, reward=source_reward):
                key = replace(src.key, reward=reward)
                if src.video is not None and (src.status == "ok" or src.reward_error) and key not in have:
                    todo.append((src, key))
        added = 0
        for src, key in todo:
            start = time.perf_counter()
            try:
                success, score = scorer(src)
                row = EpisodeResult(key, src.episode_index, "ok", success, score, src.video)
            except Exception as exc:  # one bad video must not stop a re-score of thousands
                row = EpisodeResult(key, src.episode_index, "error", video=src.video,
                                    error=f"{REWARD_ERROR}: {type(exc).__name__}: {exc}")  # fmt: skip
            # A re-judged row keeps its rollout's timings.
            row.timings = {**(src.timings if src.key == key else {}), "reward_s": time.perf_counter() - start}
            added += self.record(row)
        return added

    def merge(self, sources: Iterable[str | Path]) -> int:
        """Copy plans, settings, episodes and extra samples of other stores (e.g. shards) into this
        one, their keys rewritten as this store writes them; returns the number of episode and
        sample rows added or upgraded from error to ok. Rollout files stay where they are: a
        row's video is found relative to this store's directory, as shards beside it write them."""
        self._writing()
        added = 0
        for src in sources:
            src = Path(src)
            if not src.is_file():
                raise StoreError(f"{src}: no such results store")
            with ResultStore(src, readonly=True) as source, self._tx():  # checks it is a store of a schema we read
                if source.as_typed:
                    raise StoreError(
                        f"{src}: a store from before canonical keys (schema < 3); upgrade it first with "
                        f"`wpe merge-results --into {src}` (rewrites its keys and moves its rollout files)"
                    )
                plan = source._db.execute("SELECT * FROM plan").fetchall()
                self._db.executemany(
                    "INSERT OR IGNORE INTO plan VALUES (?, ?, ?, ?, ?, ?, ?)",
                    [(*self._columns(source._key(r)), r["episode_index"]) for r in plan],
                )
                for r in source._db.execute("SELECT * FROM settings").fetchall():
                    env, reward = (self.written(source._in(r[c])) for c in ("env", "reward"))
                    self._db.execute(
                        "INSERT OR IGNORE INTO settings VALUES (?, ?, ?, ?)", (r["run_id"], env, reward, r["value"])
                    )
                before = self._db.total_changes
                for row in source.results() + source.samples():
                    upsert, n = (_UPSERT_SAMPLE, len(_SAMPLE_COLUMNS)) if row.sample else (_UPSERT, len(_COLUMNS))
                    self._db.execute(
                        upsert.format(source=f"VALUES ({', '.join('?' * n)})"), _row(self._columns(row.key), row)
                    )
                added += self._db.total_changes - before
        return added


def file_slug(text: str) -> str:
    """A readable, collision-free file name for a spec string."""
    digest = hashlib.sha256(text.encode()).hexdigest()[:8]
    return f"{re.sub(r'[^A-Za-z0-9.-]+', '_', text)[-48:].strip('_')}-{digest}"


VIDEOS, FRAMES, ACTIONS = "videos", "frames", "actions"
ROLLOUT_KINDS = (VIDEOS, FRAMES, ACTIONS)


def rollout_dir(run_id: str, env: str, policy: str) -> Path:
    """The directory of a run's rollouts of one env and policy, under each kind's (`rollout_file`),
    from the specs as the store writes them."""
    return Path(file_slug(run_id), file_slug(env), file_slug(policy))


def rollout_file(key: EpisodeKey, sample: int, kind: str, root: Path) -> Path:
    """Where a rollout's file lies, relative to its store's directory ``root``: ``kind`` VIDEOS (its
    video, an H.264 mp4 that players and the report read), FRAMES (the same frames, lossless: what a
    judge is given, `judged_video`) or ACTIONS (the raw actions a world-model rollout executed:
    ``actions`` float32 (n*k, A), n generated frames of frame skip k, and ``frame_skip``). Sample
    k >= 1 of a start adds its index. Named from the key as the store writes it, so the files move
    with the store."""
    suffix = f"-sample{sample}" if sample else ""
    ext = {VIDEOS: ".mp4", FRAMES: ".mkv", ACTIONS: ".npz"}[kind]
    where = rollout_dir(key.run_id, relative_to(key.env, root), relative_to(key.policy, root))
    return Path(kind, where, key.task, f"seed{key.seed}{suffix}{ext}")


def _locate(path: str, root: Path) -> str:
    """The file a path typed before schema 3 named: relative to the working directory its writer
    ran in, which is unknown; the first of the working directory, the store's directory and its
    ancestors where it exists, else the working directory's."""
    p = Path(path).expanduser()
    if p.is_absolute():
        return str(p.resolve())
    for base in (Path.cwd(), root, *root.resolve().parents):
        if (base / p).exists():
            return str((base / p).resolve())
    return str((Path.cwd() / p).resolve())


def _move_tree(src: Path, dst: Path) -> None:
    """Move the files under ``src`` to the same places under ``dst``. A file whose place is taken
    stays where it is (nothing is deleted); emptied directories go."""
    if not src.is_dir():
        return
    for f in sorted(p for p in src.rglob("*") if p.is_file()):
        target = dst / f.relative_to(src)
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(f, target)
    for d in sorted((p for p in src.rglob("*") if p.is_dir()), key=lambda p: len(p.parts), reverse=True) + [src]:
        with contextlib.suppress(OSError):
            d.rmdir()


def pooled_outcomes(
    stores: Iterable[str | Path], env: str, reward: str, run_id: str | None = None
) -> dict[tuple[str, str], list[float | None]]:
    """`ResultStore.outcomes` over several stores, one outcome per episode key: a merged store
    passed beside its shards counts each episode once."""
    where: dict[str, Any] = {"env": env, "reward": reward} | ({"run_id": run_id} if run_id else {})
    rows: list[EpisodeResult] = []
    for path in stores:
        if not Path(path).is_file():
            raise StoreError(f"{path}: no such results store")
        with ResultStore(path, readonly=True) as store:
            rows += store.results(**where)
    return pool_outcomes(rows)


def pool_outcomes(results: Iterable[EpisodeResult]) -> dict[tuple[str, str], list[float | None]]:
    """Outcomes by (policy, task), one per episode key (the first row of a key wins)."""
    seen: dict[EpisodeKey, float | None] = {}
    for r in results:
        seen.setdefault(r.key, r.outcome)
    out: dict[tuple[str, str], list[float | None]] = {}
    for key in sorted(seen, key=lambda k: (k.policy, k.task, k.run_id, k.seed)):
        out.setdefault((key.policy, key.task), []).append(seen[key])
    return out


def _holder(pid: int, host: str) -> str:
    return f"pid {pid} on {host}"


def _alive(pid: int) -> bool:
    """Whether process ``pid`` of this host runs. A zombie does not: it has exited, and only waits
    for its parent to reap it (which a container's init that reaps nothing never does)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    except OSError:
        return False
    try:  # Linux: the state follows the command name in parentheses, which may hold any character
        state = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0]
    except (OSError, IndexError):  # no /proc (macOS): no way to tell
        return True
    return state not in ("Z", "X")


def _uri(path: Path) -> str:
    return "file:" + urllib.parse.quote(str(path.absolute()))


def _readonly_uri(path: Path) -> str:
    """A URI that opens the store only to read. A store whose content is all in its main file (no
    -wal or -journal beside it: no writer has it open and none was killed mid-write) is opened
    immutable: no lock is taken and no -shm or -wal is created, so it reads from read-only media
    and leaves its directory as it was. Otherwise ``mode=ro`` reads through the WAL with SQLite's
    locking, as the store of a running (or killed) evaluation needs."""
    live = any(Path(f"{path}{suffix}").exists() for suffix in ("-wal", "-journal"))
    return _uri(path) + ("?mode=ro" if live else "?mode=ro&immutable=1")


def _connect_readonly(path: Path) -> sqlite3.Connection:
    if not path.is_file():  # never create a store where one was only to be read
        raise StoreError(f"{path}: no such results store")
    db = sqlite3.connect(_readonly_uri(path), uri=True, timeout=60.0)
    try:
        db.execute("SELECT count(*) FROM sqlite_master").fetchone()
    except sqlite3.OperationalError as exc:
        db.close()
        if Path(f"{path}-wal").exists():
            raise StoreError(
                f"{path}: cannot be read read-only ({exc}): the -wal file beside it holds commits that "
                "SQLite reads only with a writable -shm file; copy the store with its -wal to writable storage"
            ) from None
        raise
    return db


# --- planning helpers ---------------------------------------------------------------------


def plan_grid(
    run_id: str, policies: Sequence[str], tasks: Sequence[str], seeds: Sequence[int], env: str, reward: str
) -> list[tuple[EpisodeKey, int]]:
    """Every (policy, task, seed) of a run; a seed's episode index is its position in ``seeds``."""
    return [(EpisodeKey(run_id, p, t, s, env, reward), i) for p in policies for t in tasks for i, s in enumerate(seeds)]


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/n"`` (0 <= i < n) -> (i, n)."""
    i, slash, n = text.partition("/")
    try:
        index, count = int(i), int(n)
    except ValueError:
        index, count = -1, 0
    if not slash or not 0 <= index < count:
        raise StoreError(f"shard must be i/n with 0 <= i < n, e.g. 0/4, got {text!r}")
    return index, count


def select_shard(entries: Iterable[tuple[EpisodeKey, int]], shard: str) -> Iterator[tuple[EpisodeKey, int]]:
    """The entries shard ``i/n`` owns: chosen by a hash of the key, so every shard sees the
    same split whatever order or subset of the plan it was handed."""
    index, count = parse_shard(shard)
    for key, i in entries:
        # Paths cut to their names: shards run from checkouts at other paths split alike.
        where = tuple(location_free(v) if c in _SPECS else v for c, v in zip(_KEY, astuple(key), strict=True))
        digest = hashlib.sha256(repr(where).encode()).digest()
        if int.from_bytes(digest[:8], "big") % count == index:
            yield key, i
