"""The durable job journal: one SQLite row per job, keyed by `delivery_id` (WAL, synchronous=FULL).

Every state change is committed *before* the agent acts on it (before a motion starts, before the
JobStatus is published), so after a crash or a SIGKILL the journal says what the agent was doing:
`state` (queued … loaded/failed/rejected), the `step` reached inside picking/loading, the reason and
the timestamps. Rows are never deleted; `seq` keeps the arrival order of the deliveries.

The `flags` table keeps the agent's own durable state across restarts: `attention` (the arm needs
an operator; set until an operator clears it, so a crash and restart never forget it) and `paused`
(an operator paused intake).

An operator's retry of a failed or rejected delivery is a new *attempt* of the same job: the row's
`attempt` goes up by one and the attempt that ended is kept, as it was, in `attempts` (never
deleted). `operator_log` keeps every operator action with its time and identity.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from schemas.cell import JobState

_SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    delivery_id  TEXT NOT NULL UNIQUE,
    job_id       TEXT NOT NULL,
    label        TEXT,
    state        TEXT NOT NULL,
    step         TEXT,
    reason       TEXT,
    grasp_pose   TEXT,
    delivery_ns  INTEGER NOT NULL,
    created_ns   INTEGER NOT NULL,
    updated_ns   INTEGER NOT NULL,
    started_ns   INTEGER,
    finished_ns  INTEGER,
    attempts     INTEGER NOT NULL DEFAULT 0
);
CREATE TABLE IF NOT EXISTS flags (
    name         TEXT PRIMARY KEY,
    value        TEXT NOT NULL,
    updated_ns   INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS attempts (
    delivery_id  TEXT NOT NULL,
    attempt      INTEGER NOT NULL,
    state        TEXT NOT NULL,
    step         TEXT,
    reason       TEXT,
    started_ns   INTEGER,
    finished_ns  INTEGER,
    retried_ns   INTEGER NOT NULL,
    retried_by   TEXT NOT NULL,
    PRIMARY KEY (delivery_id, attempt)
);
CREATE TABLE IF NOT EXISTS operator_log (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    stamp_ns     INTEGER NOT NULL,
    identity     TEXT NOT NULL,
    action       TEXT NOT NULL,
    target       TEXT,
    note         TEXT,
    ok           INTEGER NOT NULL,
    detail       TEXT
);
"""
# Added after the first journals were written: a journal without it gets it (every old job: attempt 1).
_MIGRATIONS = {"attempt": "ALTER TABLE jobs ADD COLUMN attempt INTEGER NOT NULL DEFAULT 1"}


@dataclass(frozen=True)
class JobRecord:
    seq: int
    delivery_id: str
    job_id: str
    label: str | None
    state: JobState
    step: str | None
    reason: str | None
    grasp_pose: list[float] | None
    delivery_ns: int
    created_ns: int
    updated_ns: int
    started_ns: int | None
    finished_ns: int | None
    attempts: int
    attempt: int = 1  # 1, then one more for each operator retry

    @property
    def cycle_s(self) -> float | None:
        if self.started_ns is None or self.finished_ns is None:
            return None
        return (self.finished_ns - self.started_ns) / 1e9


_COLS = ("seq, delivery_id, job_id, label, state, step, reason, grasp_pose, delivery_ns, created_ns, "
         "updated_ns, started_ns, finished_ns, attempts, attempt")


def _row(r: tuple) -> JobRecord:
    return JobRecord(seq=r[0], delivery_id=r[1], job_id=r[2], label=r[3], state=JobState(r[4]), step=r[5],
                     reason=r[6], grasp_pose=json.loads(r[7]) if r[7] else None, delivery_ns=r[8],
                     created_ns=r[9], updated_ns=r[10], started_ns=r[11], finished_ns=r[12], attempts=r[13],
                     attempt=r[14])


def job_id_for(delivery_id: str) -> str:
    """Deterministic job id: the same delivery always names the same job (idempotency)."""
    return f"job-{delivery_id}"


class Journal:
    """Thread-safe (one connection behind a lock). Use as a context manager or call `close()`."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        if str(path) != ":memory:":
            self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(path), check_same_thread=False, isolation_level=None, timeout=10.0)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.executescript(_SCHEMA)
        have = {row[1] for row in self._db.execute("PRAGMA table_info(jobs)")}
        for column, sql in _MIGRATIONS.items():
            if column not in have:
                self._db.execute(sql)

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def get(self, delivery_id: str) -> JobRecord | None:
        with self._lock:
            r = self._db.execute(f"SELECT {_COLS} FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchone()
        return _row(r) if r else None

    def create(self, delivery_id: str, label: str | None, delivery_ns: int, *, state: JobState = JobState.QUEUED,
               reason: str | None = None) -> tuple[JobRecord, bool]:
        """Insert a job (queued, or already rejected with `reason`: one commit) unless the delivery is
        known; return (the row, whether it is new)."""
        t = time.time_ns()
        finished = t if state.terminal else None
        with self._lock:
            cur = self._db.execute(
                "INSERT OR IGNORE INTO jobs (delivery_id, job_id, label, state, reason, delivery_ns, created_ns, "
                "updated_ns, finished_ns) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (delivery_id, job_id_for(delivery_id), label, state.value, reason, delivery_ns, t, t, finished))
            created = cur.rowcount == 1
            r = self._db.execute(f"SELECT {_COLS} FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchone()
        return _row(r), created

    def update(self, delivery_id: str, *, state: JobState | None = None, step: str | None = None,
               reason: str | None = None, grasp_pose: list[float] | None = None,
               started: bool = False) -> JobRecord:
        """Commit a change (durably) and return the new row. A terminal state sets `finished_ns`."""
        t = time.time_ns()
        sets, args = ["updated_ns = ?"], [t]
        if state is not None:
            sets.append("state = ?")
            args.append(state.value)
            if state.terminal:
                sets.append("finished_ns = ?")
                args.append(t)
        if step is not None:
            sets.append("step = ?")
            args.append(step)
        if reason is not None:
            sets.append("reason = ?")
            args.append(reason)
        if grasp_pose is not None:
            sets.append("grasp_pose = ?")
            args.append(json.dumps([float(v) for v in grasp_pose]))
        if started:
            sets.append("started_ns = ?")
            args.append(t)
            sets.append("attempts = attempts + 1")
        with self._lock:
            cur = self._db.execute(f"UPDATE jobs SET {', '.join(sets)} WHERE delivery_id = ?", (*args, delivery_id))
            if cur.rowcount != 1:
                raise KeyError(delivery_id)
            r = self._db.execute(f"SELECT {_COLS} FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchone()
        return _row(r)

    def flag(self, name: str) -> str | None:
        with self._lock:
            r = self._db.execute("SELECT value FROM flags WHERE name = ?", (name,)).fetchone()
        return r[0] if r else None

    def set_flag(self, name: str, value: str | None) -> None:
        """Set (durably) or, with None, clear a flag."""
        with self._lock:
            if value is None:
                self._db.execute("DELETE FROM flags WHERE name = ?", (name,))
            else:
                self._db.execute("INSERT INTO flags (name, value, updated_ns) VALUES (?, ?, ?) ON CONFLICT(name) "
                                 "DO UPDATE SET value = excluded.value, updated_ns = excluded.updated_ns",
                                 (name, value, time.time_ns()))

    def all(self) -> list[JobRecord]:
        with self._lock:
            rows = self._db.execute(f"SELECT {_COLS} FROM jobs ORDER BY seq").fetchall()
        return [_row(r) for r in rows]

    def recent(self, limit: int) -> list[JobRecord]:
        """The newest `limit` jobs, newest (latest arrival) first."""
        with self._lock:
            rows = self._db.execute(f"SELECT {_COLS} FROM jobs ORDER BY seq DESC LIMIT ?", (int(limit),)).fetchall()
        return [_row(r) for r in rows]

    def retry(self, delivery_id: str, identity: str) -> JobRecord:
        """A new attempt of a failed or rejected job, in one commit: the attempt that ended is kept
        in `attempts`; the row is queued again with `attempt` + 1, its step, reason, grasp and
        start/finish stamps cleared. Raises KeyError (unknown) or ValueError (not failed/rejected)."""
        t = time.time_ns()
        with self._lock:
            r = self._db.execute(f"SELECT {_COLS} FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchone()
            if r is None:
                raise KeyError(delivery_id)
            rec = _row(r)
            if rec.state not in (JobState.FAILED, JobState.REJECTED):
                raise ValueError(f"{rec.job_id} is {rec.state.value}: only a failed or rejected job can be retried")
            self._db.execute("BEGIN IMMEDIATE")
            try:
                self._db.execute(
                    "INSERT INTO attempts (delivery_id, attempt, state, step, reason, started_ns, finished_ns, "
                    "retried_ns, retried_by) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (delivery_id, rec.attempt, rec.state.value, rec.step, rec.reason, rec.started_ns, rec.finished_ns,
                     t, identity))
                self._db.execute(
                    "UPDATE jobs SET state = ?, step = NULL, reason = NULL, grasp_pose = NULL, started_ns = NULL, "
                    "finished_ns = NULL, updated_ns = ?, attempt = attempt + 1 WHERE delivery_id = ?",
                    (JobState.QUEUED.value, t, delivery_id))
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            r = self._db.execute(f"SELECT {_COLS} FROM jobs WHERE delivery_id = ?", (delivery_id,)).fetchone()
        return _row(r)

    def past_attempts(self, delivery_id: str) -> list[dict]:
        """The attempts of a job that ended before a retry, oldest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT attempt, state, step, reason, started_ns, finished_ns, retried_ns, retried_by FROM attempts "
                "WHERE delivery_id = ? ORDER BY attempt", (delivery_id,)).fetchall()
        names = ("attempt", "state", "step", "reason", "started_ns", "finished_ns", "retried_ns", "retried_by")
        return [dict(zip(names, row, strict=True)) for row in rows]

    def log_operator(self, identity: str, action: str, target: str | None, note: str | None, ok: bool,
                     detail: str) -> None:
        """Keep one operator action (durably), with its time and who asked."""
        with self._lock:
            self._db.execute("INSERT INTO operator_log (stamp_ns, identity, action, target, note, ok, detail) "
                             "VALUES (?, ?, ?, ?, ?, ?, ?)", (time.time_ns(), identity, action, target, note,
                                                              int(ok), detail))

    def operator_log(self) -> list[dict]:
        with self._lock:
            rows = self._db.execute("SELECT stamp_ns, identity, action, target, note, ok, detail FROM operator_log "
                                    "ORDER BY seq").fetchall()
        names = ("stamp_ns", "identity", "action", "target", "note", "ok", "detail")
        return [dict(zip(names, row, strict=True)) for row in rows]

    def unfinished(self) -> list[JobRecord]:
        """Jobs not in a terminal state, in arrival order (what a restarted agent must resolve)."""
        return [j for j in self.all() if not j.state.terminal]
