"""The durable job journal: one SQLite row per job, keyed by `delivery_id` (WAL, synchronous=FULL).

Every state change is committed *before* the agent acts on it (before a motion starts, before the
JobStatus is published), so after a crash or a SIGKILL the journal says what the agent was doing:
`state` (queued … loaded/failed/rejected), the `step` reached inside picking/loading, the reason and
the timestamps. Rows are never deleted; `seq` keeps the arrival order of the deliveries.

The `flags` table keeps the agent's own durable state across restarts: `attention` (the arm needs
an operator; set until an operator clears it, so a crash and restart never forget it).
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
"""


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

    @property
    def cycle_s(self) -> float | None:
        if self.started_ns is None or self.finished_ns is None:
            return None
        return (self.finished_ns - self.started_ns) / 1e9


_COLS = ("seq, delivery_id, job_id, label, state, step, reason, grasp_pose, delivery_ns, created_ns, "
         "updated_ns, started_ns, finished_ns, attempts")


def _row(r: tuple) -> JobRecord:
    return JobRecord(seq=r[0], delivery_id=r[1], job_id=r[2], label=r[3], state=JobState(r[4]), step=r[5],
                     reason=r[6], grasp_pose=json.loads(r[7]) if r[7] else None, delivery_ns=r[8],
                     created_ns=r[9], updated_ns=r[10], started_ns=r[11], finished_ns=r[12], attempts=r[13])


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

    def unfinished(self) -> list[JobRecord]:
        """Jobs not in a terminal state, in arrival order (what a restarted agent must resolve)."""
        return [j for j in self.all() if not j.state.terminal]
