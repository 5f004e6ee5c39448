"""An on-disk verdict cache, so re-scoring the same videos costs no requests.

SQLite gives the consistency needed for free: each put is one transaction, so a crash
leaves the old or the new row, never half of one, and several threads or processes can
share the file. The key hash covers every input of a verdict, the judge protocol and its
threshold included, so protocols never share rows. Rows hold only the key hash, the model
name, n and the verdict; never a URL or a key: every text of a verdict (a server's answers,
which may echo what it was sent) is scrubbed of credentials before it is written.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import threading
import time
from pathlib import Path
from typing import Any

from wpe.reward.base import RewardError
from wpe.secrets import scrub_spec

_SCHEMA = """
CREATE TABLE IF NOT EXISTS verdicts (
    key TEXT PRIMARY KEY,
    model TEXT NOT NULL,
    n INTEGER NOT NULL,
    created REAL NOT NULL,
    verdict TEXT NOT NULL
)
"""


def scrub_texts(obj: Any) -> Any:
    """``obj`` (JSON-like) with every string scrubbed of credentials (`wpe.secrets.scrub_spec`)."""
    if isinstance(obj, str):
        return scrub_spec(obj)
    if isinstance(obj, dict):
        return {scrub_texts(k): scrub_texts(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [scrub_texts(v) for v in obj]
    return obj


def cache_key(*parts: bytes | str) -> str:
    """SHA-256 over length-prefixed parts, so no two part lists collide by concatenation."""
    h = hashlib.sha256()
    for p in parts:
        b = p.encode() if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


class VerdictCache:
    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()  # one connection shared by judge_many's worker threads
        try:
            self._db = sqlite3.connect(self.path, timeout=30, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(_SCHEMA)
            self._db.commit()
        except sqlite3.DatabaseError as e:
            raise RewardError(f"{self.path}: not a usable verdict cache (SQLite): {e}") from e

    def get(self, key: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT verdict FROM verdicts WHERE key = ?", (key,)).fetchone()
        return None if row is None else json.loads(row[0])

    def put(self, key: str, model: str, n: int, verdict: dict[str, Any]) -> None:
        with self._lock, self._db:
            self._db.execute(
                "INSERT OR REPLACE INTO verdicts (key, model, n, created, verdict) VALUES (?, ?, ?, ?, ?)",
                (key, scrub_spec(model), n, time.time(), json.dumps(scrub_texts(verdict))),
            )

    def __len__(self) -> int:
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM verdicts").fetchone()[0])

    def close(self) -> None:
        with self._lock:
            self._db.close()
