"""The durable spool: jobs, their documents, state changes, events and printer state in SQLite.

WAL journal with `synchronous=FULL`: every COMMIT fsyncs the WAL, so a call returns only after its
transaction is on disk and the service layer may acknowledge what it has stored (a 201 after the
commit): neither a SIGKILL nor a power cut loses what was acknowledged. `synchronous=NORMAL` would
save that fsync (the largest single cost of a submission, about 1 to 2 ms on a shared disk) and
still survive any crash of the process, but not a power cut or an OS crash: the last transactions
before it could be rolled back, among them a job's start, so after the power returns that job
would be pending again and start by itself. Every state change of a job is written together with
its history row in one transaction (the row written comes back by RETURNING, no second SELECT),
so nothing is ever half-stored.

The schema is versioned with `PRAGMA user_version`: `MIGRATIONS[i]` takes a database from version
i to i + 1, each step in its own transaction. A database newer than this code is refused rather
than guessed at.
"""

from __future__ import annotations

import json
import sqlite3
import threading
from collections.abc import Sequence
from contextlib import closing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from printserver.contract import ACTIVE_STATES, JobState


class StoreError(RuntimeError):
    """The spool database cannot be used; the message names the file and why."""


MIGRATIONS: tuple[str, ...] = (
    # 0 -> 1
    """
    CREATE TABLE jobs (
        id            INTEGER PRIMARY KEY AUTOINCREMENT,
        name          TEXT NOT NULL,
        printer       TEXT NOT NULL,
        state         TEXT NOT NULL,
        state_reason  TEXT,
        priority      INTEGER NOT NULL,
        progress      REAL NOT NULL DEFAULT 0.0,
        submitted_at  REAL NOT NULL,
        started_at    REAL,
        ended_at      REAL,
        report        TEXT
    );
    CREATE INDEX jobs_queue ON jobs (printer, state, priority DESC, id);
    CREATE INDEX jobs_state ON jobs (state);
    CREATE TABLE documents (
        job_id  INTEGER PRIMARY KEY REFERENCES jobs (id) ON DELETE CASCADE,
        body    TEXT NOT NULL
    );
    CREATE TABLE history (
        id       INTEGER PRIMARY KEY AUTOINCREMENT,
        at       REAL NOT NULL,
        printer  TEXT NOT NULL,
        job_id   INTEGER REFERENCES jobs (id) ON DELETE CASCADE,
        kind     TEXT NOT NULL,
        state    TEXT,
        message  TEXT NOT NULL,
        data     TEXT
    );
    CREATE INDEX history_job ON history (job_id, id);
    CREATE TABLE printers (
        name      TEXT PRIMARY KEY,
        paused    INTEGER NOT NULL DEFAULT 0,
        reason    TEXT,
        override  REAL NOT NULL DEFAULT 1.0
    );
    """,
    # 1 -> 2: a job's idempotency key (the Idempotency-Key header or the document's `key`)
    """
    ALTER TABLE jobs ADD COLUMN idem_key TEXT;
    CREATE UNIQUE INDEX jobs_idem_key ON jobs (idem_key) WHERE idem_key IS NOT NULL
    """,
)


@dataclass(frozen=True, slots=True)
class JobRow:
    id: int
    name: str
    printer: str
    state: JobState
    state_reason: str | None
    priority: int
    progress: float
    submitted_at: float
    started_at: float | None
    ended_at: float | None
    report: dict[str, Any] | None


@dataclass(frozen=True, slots=True)
class HistoryRow:
    id: int
    at: float
    printer: str
    job_id: int | None
    kind: str  # "state" for a job's state change, else the event kind
    state: JobState | None
    message: str
    data: dict[str, Any] | None


@dataclass(frozen=True, slots=True)
class PrinterRow:
    name: str
    paused: bool
    reason: str | None
    override: float


_JOB_COLS = "id, name, printer, state, state_reason, priority, progress, submitted_at, started_at, ended_at, report"
_UPDATABLE = frozenset({"state", "state_reason", "progress", "started_at", "ended_at", "report"})


def _job(row: tuple) -> JobRow:
    return JobRow(
        row[0],
        row[1],
        row[2],
        JobState(row[3]),
        row[4],
        row[5],
        row[6],
        row[7],
        row[8],
        row[9],
        None if row[10] is None else json.loads(row[10]),
    )


def _dump(obj: Any) -> str | None:
    # allow_nan=False: a report with NaN would be unreadable by every JSON client later.
    return None if obj is None else json.dumps(obj, allow_nan=False, separators=(",", ":"))


class Store:
    """One SQLite spool database. Thread-safe: every call holds the store's lock."""

    def __init__(self, path: str | Path, migrations: Sequence[str] = MIGRATIONS) -> None:
        self.path = Path(path)
        self._lock = threading.RLock()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # isolation_level=None: transactions are explicit (BEGIN IMMEDIATE ... COMMIT).
            self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.execute("PRAGMA busy_timeout=5000")
        except (OSError, sqlite3.Error) as e:
            raise StoreError(f"{self.path}: cannot open the spool database: {e}") from None
        try:
            problem = self._db.execute("PRAGMA quick_check").fetchone()[0]
            if problem != "ok":
                raise sqlite3.DatabaseError(problem)
            self._migrate(migrations)
        except sqlite3.DatabaseError as e:
            self._db.close()
            raise StoreError(
                f"{self.path}: the spool database is damaged ({e}); restore it from a backup "
                "(printserver backup), or move it away to start with an empty spool"
            ) from None
        self._inode = self.path.stat().st_ino
        self._check_writable()

    def _check_writable(self) -> None:
        """A spool that starts must be able to store jobs: a read-only file or directory is refused
        at start, not at the first submission."""

        def tx(db: sqlite3.Connection) -> None:
            db.execute(f"PRAGMA user_version = {self.version}")

        try:
            self._write(tx)
        except StoreError as e:
            self._db.close()
            raise StoreError(
                f"{e}; the spool must be writable (check the file's and its directory's permissions)"
            ) from None

    # --- schema ---------------------------------------------------------------------------------

    @property
    def version(self) -> int:
        with self._lock:
            return self._db.execute("PRAGMA user_version").fetchone()[0]

    def _migrate(self, migrations: Sequence[str]) -> None:
        with self._lock:
            have = self.version
            if have > len(migrations):
                raise StoreError(
                    f"{self.path}: spool database schema version {have} is newer than "
                    f"this server knows ({len(migrations)}); use a newer server"
                )
            for v in range(have, len(migrations)):
                try:
                    self._db.execute("BEGIN IMMEDIATE")
                    # executescript would commit on its own; run the statements one by one instead.
                    for stmt in migrations[v].split(";"):
                        if stmt.strip():
                            self._db.execute(stmt)
                    self._db.execute(f"PRAGMA user_version = {v + 1}")
                    self._db.execute("COMMIT")
                except sqlite3.Error as e:
                    self._db.execute("ROLLBACK")
                    raise StoreError(f"{self.path}: migration to schema version {v + 1} failed: {e}") from None

    @staticmethod
    def backup(src: Path, dest: Path) -> None:
        """Copy the database at `src` to the new file `dest` through SQLite's online backup API:
        a consistent copy while a server writes to it. StoreError names what went wrong."""
        if dest.exists():
            raise StoreError(f"{dest}: exists already; give a new file")
        try:
            with (
                closing(sqlite3.connect(f"file:{src}?mode=ro", uri=True)) as db,
                closing(sqlite3.connect(dest)) as copy,
            ):
                db.backup(copy)
        except (OSError, sqlite3.Error) as e:
            dest.unlink(missing_ok=True)
            raise StoreError(f"{src}: cannot copy the spool database to {dest}: {e}") from None

    def close(self) -> None:
        with self._lock:
            self._db.close()

    # --- transactions ---------------------------------------------------------------------------

    def _write(self, fn):
        """`fn(db)` in one transaction; StoreError when the spool cannot be written (a read-only or
        full disk, a database file gone): nothing is acknowledged that is not stored."""
        with self._lock:
            try:
                # A database file deleted (or replaced) under the running server would take
                # writes that no restart finds again.
                if self.path.stat().st_ino != self._inode:
                    raise FileNotFoundError("the file was replaced")
            except OSError as e:
                raise StoreError(
                    f"{self.path}: the spool database file is gone ({e}); restart the server "
                    "with its data directory back in place"
                ) from None
            try:
                self._db.execute("BEGIN IMMEDIATE")
                try:
                    out = fn(self._db)
                except BaseException:
                    self._db.execute("ROLLBACK")
                    raise
                self._db.execute("COMMIT")
            except sqlite3.IntegrityError:
                raise
            except sqlite3.Error as e:
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise StoreError(f"{self.path}: cannot write the spool database: {e}") from None
            return out

    @staticmethod
    def _history(
        db: sqlite3.Connection,
        at: float,
        printer: str,
        job_id: int | None,
        kind: str,
        state: JobState | None,
        message: str,
        data: dict[str, Any] | None,
    ) -> None:
        db.execute(
            "INSERT INTO history (at, printer, job_id, kind, state, message, data) VALUES (?, ?, ?, ?, ?, ?, ?)",
            (at, printer, job_id, kind, None if state is None else state.value, message, _dump(data)),
        )

    # --- jobs -----------------------------------------------------------------------------------

    def insert_job(
        self,
        *,
        name: str,
        printer: str,
        priority: int,
        state: JobState,
        state_reason: str | None,
        document: str,
        report: dict[str, Any] | None,
        at: float,
        key: str | None = None,
    ) -> JobRow:
        """Store a new job with its document and its first history row, in one transaction."""
        report_text = _dump(report)

        def tx(db: sqlite3.Connection) -> JobRow:
            # RETURNING: the stored row comes back with the insert, no second SELECT.
            job = _job(
                db.execute(
                    "INSERT INTO jobs (name, printer, state, state_reason, priority, "
                    "submitted_at, report, idem_key) VALUES (?, ?, ?, ?, ?, ?, ?, ?) "
                    f"RETURNING {_JOB_COLS}",
                    (name, printer, state.value, state_reason, priority, at, report_text, key),
                ).fetchall()[0]
            )
            db.execute("INSERT INTO documents (job_id, body) VALUES (?, ?)", (job.id, document))
            self._history(db, at, printer, job.id, "state", state, state_reason or "submitted", None)
            return job

        return self._write(tx)

    def get_job(self, job_id: int) -> JobRow | None:
        with self._lock:
            row = self._db.execute(f"SELECT {_JOB_COLS} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else _job(row)

    def job_by_key(self, key: str) -> JobRow | None:
        """The job submitted with this idempotency key, if any."""
        with self._lock:
            row = self._db.execute(f"SELECT {_JOB_COLS} FROM jobs WHERE idem_key = ?", (key,)).fetchone()
        return None if row is None else _job(row)

    def get_document(self, job_id: int) -> str | None:
        with self._lock:
            row = self._db.execute("SELECT body FROM documents WHERE job_id = ?", (job_id,)).fetchone()
        return None if row is None else row[0]

    def list_jobs(
        self, *, states: Sequence[JobState] = (), printer: str | None = None, limit: int | None = None, offset: int = 0
    ) -> list[JobRow]:
        """Jobs in submission order, optionally only those in `states` and on `printer`."""
        where, args = [], []
        if states:
            where.append(f"state IN ({', '.join('?' * len(states))})")
            args.extend(s.value for s in states)
        if printer is not None:
            where.append("printer = ?")
            args.append(printer)
        sql = f"SELECT {_JOB_COLS} FROM jobs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY id LIMIT ? OFFSET ?"
        args.extend((-1 if limit is None else limit, offset))
        with self._lock:
            return [_job(r) for r in self._db.execute(sql, args)]

    def queue(self, printer: str) -> list[JobRow]:
        """The pending jobs of a printer in the order they will run: priority, then submission."""
        with self._lock:
            rows = self._db.execute(
                f"SELECT {_JOB_COLS} FROM jobs WHERE printer = ? AND state = ? ORDER BY priority DESC, id",
                (printer, JobState.PENDING.value),
            )
            return [_job(r) for r in rows]

    def next_pending(self, printer: str) -> JobRow | None:
        """The pending job of a printer that runs first."""
        return self._pending_at(printer, "priority DESC, id")

    def last_pending(self, printer: str) -> JobRow | None:
        """The pending job of a printer that runs last."""
        return self._pending_at(printer, "priority, id DESC")

    def _pending_at(self, printer: str, order: str) -> JobRow | None:
        with self._lock:
            row = self._db.execute(
                f"SELECT {_JOB_COLS} FROM jobs WHERE printer = ? AND state = ? ORDER BY {order} LIMIT 1",
                (printer, JobState.PENDING.value),
            ).fetchone()
        return None if row is None else _job(row)

    def update_job(self, job_id: int, *, at: float, message: str | None = None, **fields: Any) -> JobRow:
        """Change a job's fields; a change of `state` also writes a history row (same transaction).

        `message` is the history text (default: the new state_reason or the state's name).
        """
        unknown = set(fields) - _UPDATABLE
        if unknown:
            raise ValueError(f"update_job: not updatable: {sorted(unknown)}")
        if "state" in fields:
            fields["state"] = JobState(fields["state"])
        cols = {
            k: (v.value if isinstance(v, JobState) else _dump(v) if k == "report" else v) for k, v in fields.items()
        }

        def tx(db: sqlite3.Connection) -> JobRow:
            # fetchall: a RETURNING statement left unfinished would keep the COMMIT from running.
            if cols:
                rows = db.execute(
                    f"UPDATE jobs SET {', '.join(f'{k} = ?' for k in cols)} WHERE id = ? RETURNING {_JOB_COLS}",
                    (*cols.values(), job_id),
                ).fetchall()
            else:
                rows = db.execute(f"SELECT {_JOB_COLS} FROM jobs WHERE id = ?", (job_id,)).fetchall()
            if not rows:
                raise KeyError(job_id)
            job = _job(rows[0])
            if "state" in fields:
                text = message or fields.get("state_reason") or fields["state"].value
                self._history(db, at, job.printer, job_id, "state", fields["state"], text, None)
            return job

        return self._write(tx)

    def set_progress(self, job_id: int, progress: float) -> None:
        self._write(lambda db: db.execute("UPDATE jobs SET progress = ? WHERE id = ?", (progress, job_id)))

    def delete_job(self, job_id: int) -> bool:
        """Remove a job, its document and its history; False when there was no such job."""
        return self._write(lambda db: db.execute("DELETE FROM jobs WHERE id = ?", (job_id,)).rowcount) > 0

    def abort_interrupted(self, *, at: float, reason: str) -> list[JobRow]:
        """After a restart: every job that was on a machine becomes `aborted` with `reason`,
        keeping its progress and report, and its printer is paused with a reason naming the job.

        One transaction, so a second crash during recovery cannot leave a printer free to start
        the next job on its own with the interrupted job already forgotten.
        """

        def tx(db: sqlite3.Connection) -> list[int]:
            rows = db.execute(
                "SELECT id, printer FROM jobs WHERE state IN (?, ?) ORDER BY id", tuple(s.value for s in ACTIVE_STATES)
            ).fetchall()
            for job_id, printer in rows:
                db.execute(
                    "UPDATE jobs SET state = ?, state_reason = ?, ended_at = ? WHERE id = ?",
                    (JobState.ABORTED.value, reason, at, job_id),
                )
                self._history(db, at, printer, job_id, "state", JobState.ABORTED, reason, None)
                db.execute(
                    "INSERT INTO printers (name, paused, reason) VALUES (?, 1, ?) "
                    "ON CONFLICT (name) DO UPDATE SET paused = 1, reason = excluded.reason",
                    (printer, f"job {job_id} was interrupted ({reason}); resume the printer to go on"),
                )
            return [r[0] for r in rows]

        return [j for j in map(self.get_job, self._write(tx)) if j is not None]

    # --- history and events ---------------------------------------------------------------------

    def add_event(
        self,
        *,
        at: float,
        printer: str,
        kind: str,
        message: str,
        job_id: int | None = None,
        data: dict[str, Any] | None = None,
    ) -> None:
        self._write(lambda db: self._history(db, at, printer, job_id, kind, None, message, data))

    def history(self, *, job_id: int | None = None, printer: str | None = None, limit: int = 1000) -> list[HistoryRow]:
        where, args = [], []
        if job_id is not None:
            where.append("job_id = ?")
            args.append(job_id)
        if printer is not None:
            where.append("printer = ?")
            args.append(printer)
        sql = "SELECT id, at, printer, job_id, kind, state, message, data FROM history"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY id LIMIT ?"
        args.append(limit)
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        return [
            HistoryRow(
                r[0],
                r[1],
                r[2],
                r[3],
                r[4],
                None if r[5] is None else JobState(r[5]),
                r[6],
                None if r[7] is None else json.loads(r[7]),
            )
            for r in rows
        ]

    # --- printers -------------------------------------------------------------------------------

    def get_printer(self, name: str) -> PrinterRow:
        """A printer's persisted state; a printer never seen before is running at override 1."""
        with self._lock:
            row = self._db.execute(
                "SELECT name, paused, reason, override FROM printers WHERE name = ?", (name,)
            ).fetchone()
        if row is None:
            return PrinterRow(name, False, None, 1.0)
        return PrinterRow(row[0], bool(row[1]), row[2], row[3])

    def save_printer(self, row: PrinterRow) -> None:
        self._write(
            lambda db: db.execute(
                "INSERT INTO printers (name, paused, reason, override) VALUES (?, ?, ?, ?) "
                "ON CONFLICT (name) DO UPDATE SET paused = excluded.paused, reason = excluded.reason, "
                "override = excluded.override",
                (row.name, int(row.paused), row.reason, row.override),
            )
        )
