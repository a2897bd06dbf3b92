"""The dispatch keys this server has taken, each with its job: a repeated key is never queued twice,
after a restart too.

A SQLite file of its own beside the spool (`fleet.db`), so that the spool's schema knows nothing
of the fleet. The row is written right after the spooler has committed the job; a crash between
the two commits leaves a job without its key (see the contract's at-least-once note).
"""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path


class Ledger:
    def __init__(self, path: Path) -> None:
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None)
        self._lock = threading.Lock()
        with self._lock:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute(
                "CREATE TABLE IF NOT EXISTS dispatch_keys (key TEXT PRIMARY KEY, "
                "job_id INTEGER NOT NULL, taken_at REAL NOT NULL)"
            )

    def job_of(self, key: str) -> int | None:
        with self._lock:
            row = self._db.execute("SELECT job_id FROM dispatch_keys WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def add(self, key: str, job_id: int, at: float) -> None:
        with self._lock:
            self._db.execute("INSERT INTO dispatch_keys (key, job_id, taken_at) VALUES (?, ?, ?)", (key, job_id, at))

    def keys(self, since: float = 0.0) -> dict[int, str]:
        """job id -> key, of the keys taken since `since`."""
        with self._lock:
            rows = self._db.execute("SELECT job_id, key FROM dispatch_keys WHERE taken_at >= ?", (since,)).fetchall()
        return dict(rows)

    def close(self) -> None:
        with self._lock:
            self._db.close()
