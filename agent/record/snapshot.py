"""The failed-job snapshot: a ring buffer of the last `[record] snapshot_s` seconds of the cell's
traffic, written to `<journal dir>/jobs/job-<id>.mcap` when a job fails or is rejected (the window
before the JobStatus that says so, and `[record] after_s` after it), as rosbag2's snapshot mode
does for a trigger.

Pure bookkeeping plus one file write per failed job: `offer()` takes every entry in arrival order,
`tick(now_ns)` writes the snapshots that are due. A job is written once (its JobStatus is
re-published as an acknowledgement; a snapshot already on disk is kept). The file appears under
its final name only when complete (written beside it, then renamed).
"""

from __future__ import annotations

import collections
import json
import logging
import os
from collections.abc import Callable
from pathlib import Path

from agent.record.channels import Entry, cell_of
from agent.record.writer import McapSink
from schemas.bus import key_matches
from schemas.cell import JobState
from schemas.errors import PickcellError

log = logging.getLogger(__name__)

TRIGGERS = (JobState.FAILED.value, JobState.REJECTED.value)


def snapshot_name(job_id: str) -> str:
    """`job-<id>.mcap`; job ids already read `job-<delivery_id>`."""
    return f"{job_id}.mcap" if job_id.startswith("job-") else f"job-{job_id}.mcap"


def failed_job(entry: Entry) -> str | None:
    """The job id when `entry` is a JobStatus saying failed or rejected, else None."""
    cell = cell_of(entry.key)
    if entry.kind != "data" or cell is None or not key_matches(f"pickcell/{cell}/jobs/*", entry.key):
        return None
    try:
        d = json.loads(entry.data)
    except ValueError:
        return None
    if not isinstance(d, dict) or d.get("state") not in TRIGGERS or not isinstance(d.get("job_id"), str):
        return None
    return d["job_id"]


class Snapshotter:
    def __init__(self, directory: Path, *, snapshot_s: float, after_s: float,
                 describe: Callable[[McapSink], None] = lambda _s: None, frame_id: str = "camera") -> None:
        self.directory = Path(directory)
        self.window_ns = int(snapshot_s * 1e9)
        self.after_ns = int(after_s * 1e9)
        self._describe, self._frame_id = describe, frame_id
        self._buf: collections.deque[Entry] = collections.deque()
        self._pending: dict[str, int] = {}  # job id -> log time of the status that failed it
        self._done: set[str] = set()
        self.written: list[Path] = []

    def path(self, job_id: str) -> Path:
        return self.directory / snapshot_name(job_id)

    def offer(self, entry: Entry) -> None:
        self._buf.append(entry)
        job = failed_job(entry)
        if job is not None and job not in self._done and job not in self._pending:
            self._pending[job] = entry.log_ns
            log.info("%s failed or was rejected: snapshot of the last %.0f s in %.1f s", job, self.window_ns / 1e9,
                     self.after_ns / 1e9)

    def tick(self, now_ns: int) -> None:
        for job, t_ns in sorted(self._pending.items(), key=lambda kv: kv[1]):
            if now_ns >= t_ns + self.after_ns:
                self._write(job, t_ns)
        oldest_needed = min(self._pending.values(), default=now_ns) - self.window_ns
        horizon = min(now_ns - self.window_ns - self.after_ns, oldest_needed)
        while self._buf and self._buf[0].log_ns < horizon:
            self._buf.popleft()

    def flush(self) -> None:
        """Write every pending snapshot now (the service is stopping)."""
        for job, t_ns in sorted(self._pending.items(), key=lambda kv: kv[1]):
            self._write(job, t_ns)

    def _write(self, job: str, t_ns: int) -> None:
        self._pending.pop(job, None)
        self._done.add(job)
        path = self.path(job)
        if path.exists():
            log.info("%s: snapshot %s is already there, kept", job, path)
            return
        lo, hi = t_ns - self.window_ns, t_ns + self.after_ns
        tmp = path.with_name(path.name + ".part")
        try:
            sink = McapSink(tmp, frame_id=self._frame_id, chunk_flush_s=3600.0)
            try:
                self._describe(sink)
                for e in list(self._buf):
                    if lo <= e.log_ns <= hi:
                        sink.write(e)
            finally:
                sink.close()
            os.replace(tmp, path)
        except (OSError, PickcellError) as e:
            log.error("%s: cannot write the snapshot %s: %s", job, path, e)
            return
        self.written.append(path)
        log.warning("%s: snapshot of %.1f s written to %s (%d messages)", job, (hi - lo) / 1e9, path, sink.messages)
