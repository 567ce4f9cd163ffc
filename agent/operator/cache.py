"""The view's picture of the cell: the newest RobotState, DetectionFrame and preview, the jobs, the
agents' liveliness, the alarms and the calibration — fed by Zenoh callbacks, read by the HTTP app.

Every `on_*` method is a bus callback: it stores (a reference swap or a dict update under one
lock) and hands the change to `emit(kind, data)` (the event fan-out); nothing here blocks. `tick()`
runs a few times a second for what only time reveals: a camera that stopped sending, an agent
whose token is gone, a changed calibration in the config file.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from agent.operator.alarms import AlarmBook, robot_conditions
from agent.operator.stats import job_stats
from schemas.cell import JobState, JobStatus
from schemas.config import CellConfig, load_config
from schemas.operator import JobHistory
from schemas.robot import RobotState
from schemas.vision import DetectionFrame

log = logging.getLogger(__name__)

CAMERA_LOST_S = 2.0  # no DetectionFrame for this long while the vision agent lives: the camera is lost
AGENT_GRACE_S = 1.5  # at start, the tokens alive now arrive within this (liveliness history)
CONFIG_LOOK_S = 5.0  # the config file's calibration is looked at again this often
MAX_JOBS = 500  # the view keeps the newest jobs only
PICTURE_STATES = (JobState.LOADING, JobState.LOADED, JobState.FAILED)  # the picture is kept at the first motion

Emit = Callable[[str, Any], None]


def calibration_of(cfg: CellConfig) -> dict[str, Any]:
    he = cfg.handeye
    return {"status": he.calibration_status, "calibration_id": he.calibration_id, "residual_rms_m": he.residual_rms_m,
            "residual_rot_rad": he.residual_rot_rad}


class CellView:
    def __init__(self, cfg: CellConfig, *, config_path: Path | None = None, emit: Emit = lambda k, d: None,
                 now_ns: Callable[[], int] = time.time_ns, on_new_job: Callable[[], None] = lambda: None) -> None:
        self.cfg, self.cell_id, self.config_path = cfg, cfg.cell.id, config_path
        self.emit, self.now_ns, self.on_new_job = emit, now_ns, on_new_job  # on_new_job: ask the journal (label)
        self._lock = threading.Lock()
        self.started_ns = now_ns()
        self.robot: RobotState | None = None
        self.robot_json: dict[str, Any] | None = None
        self.detections: DetectionFrame | None = None
        self.detections_ns = 0  # arrival of the newest frame (view clock)
        self.preview: bytes | None = None
        self.preview_seq = 0
        self.preview_ns = 0
        self.jobs: dict[str, dict[str, Any]] = {}
        self.agents: dict[str, set[str]] = {"vision": set(), "robot": set()}  # role -> live token names
        self.alarms = AlarmBook()
        self.calibration = calibration_of(cfg)
        self._config_mtime = self._mtime()
        self._next_config_look_s = time.monotonic() + CONFIG_LOOK_S
        self.paused = False
        self.history_loaded = False
        self.counters = {"robot_states": 0, "frames": 0, "previews": 0, "job_statuses": 0}

    # ------------------------------------------------------------------ bus callbacks

    def on_robot_state(self, st: RobotState) -> None:
        if st.cell_id != self.cell_id:
            return
        data = st.model_dump(mode="json")
        with self._lock:
            self.robot, self.robot_json = st, data
            self.counters["robot_states"] += 1
            paused_changed = st.paused != self.paused
            self.paused = st.paused
        self.emit("robot", data)
        if paused_changed:
            self.emit("cell", self.cell_summary())
        self._conditions(robot_conditions(data))

    def on_detections(self, frame: DetectionFrame) -> None:
        if frame.cell_id != self.cell_id:
            return
        with self._lock:
            was_lost = self.detections_ns == 0 or "camera-lost" in self.alarms.active
            self.detections, self.detections_ns = frame, self.now_ns()
            self.counters["frames"] += 1
        self.emit("detections", frame)  # serialised by the fan-out only when a page listens
        if was_lost:
            self._conditions({"camera-lost": False})

    def on_preview(self, jpeg: bytes) -> None:
        with self._lock:
            self.preview, self.preview_ns = jpeg, self.now_ns()
            self.preview_seq += 1
            self.counters["previews"] += 1
            seq = self.preview_seq
        self.emit("preview", {"seq": seq, "stamp_ns": self.preview_ns, "bytes": len(jpeg)})

    def on_job(self, st: JobStatus) -> None:
        if st.cell_id != self.cell_id:
            return
        with self._lock:
            self.counters["job_statuses"] += 1
            row = self.jobs.get(st.job_id)
            if row is not None and (st.attempt, st.stamp_ns) < (row["attempt"], row["stamp_ns"]):
                return  # an older copy (re-published acknowledgements may overtake)
            new = row is None
            row = row or {"job_id": st.job_id, "delivery_id": st.delivery_id, "label": None,
                          "created_ns": st.stamp_ns, "has_picture": False}
            if st.attempt != row.get("attempt", st.attempt):
                row["has_picture"] = False  # a new attempt keeps its own picture
            row.update(state=st.state.value, step=st.step, reason=st.reason, cycle_s=st.cycle_s, stamp_ns=st.stamp_ns,
                       attempt=st.attempt)
            if st.state in PICTURE_STATES and (st.state != JobState.FAILED or st.step is not None):
                row["has_picture"] = True
            self.jobs[st.job_id] = row
            self._trim()
            out = self.public_job(row)
        self.emit("job", out)
        if st.state.terminal or new:
            self.emit("stats", self.stats())
        if new:
            self.on_new_job()

    def on_liveliness(self, key: str, alive: bool) -> None:
        parts = key.split("/")  # pickcell/{cell}/alive/{role}/{name}
        if len(parts) != 5 or parts[1] != self.cell_id or parts[3] not in self.agents:
            return
        role, name = parts[3], parts[4]
        with self._lock:
            (self.agents[role].add if alive else self.agents[role].discard)(name)
        self.emit("cell", self.cell_summary())
        self.tick()

    def merge_history(self, hist: JobHistory) -> int:
        """Jobs from the robot agent's journal; a row the view already has newer news of is kept."""
        if hist.cell_id != self.cell_id:
            return 0
        merged = 0
        touched: list[dict[str, Any]] = []  # rows the view had, with what the journal adds (label, ...)
        with self._lock:
            for e in hist.jobs:
                row = self.jobs.get(e.job_id)
                if row is not None and (row["attempt"], row["stamp_ns"]) >= (e.attempt, e.updated_ns):
                    before = (row["label"], row["created_ns"], row["has_picture"])
                    row["label"] = row["label"] or e.label
                    row["created_ns"] = min(row["created_ns"], e.created_ns)
                    row["has_picture"] = row["has_picture"] or e.picture
                    if (row["label"], row["created_ns"], row["has_picture"]) != before:
                        touched.append(self.public_job(row))
                    continue
                self.jobs[e.job_id] = {"job_id": e.job_id, "delivery_id": e.delivery_id, "label": e.label,
                                       "state": e.state.value, "step": e.step, "reason": e.reason,
                                       "cycle_s": e.cycle_s, "stamp_ns": e.updated_ns, "created_ns": e.created_ns,
                                       "attempt": e.attempt, "has_picture": e.picture}
                merged += 1
            self._trim()
            self.history_loaded = True
            self.paused = hist.paused if self.robot is None else self.paused
        if merged:
            self.emit("jobs", self.job_list())
            self.emit("stats", self.stats())
        for out in touched:
            self.emit("job", out)
        return merged

    # ------------------------------------------------------------------ time

    def tick(self) -> None:
        now = self.now_ns()
        grace = now - self.started_ns < AGENT_GRACE_S * 1e9
        with self._lock:
            vision_alive, robot_alive = bool(self.agents["vision"]), bool(self.agents["robot"])
            last_frame = self.detections_ns or self.started_ns
        conds = {"vision-agent-gone": not vision_alive and not grace,
                 "robot-agent-gone": not robot_alive and not grace,
                 "camera-lost": vision_alive and now - last_frame > CAMERA_LOST_S * 1e9}
        status = self.calibration["status"]
        conds["calibration-failed"] = status == "failed"
        conds["calibration-nominal"] = status == "nominal"
        self._conditions(conds)
        self._look_at_config()

    def _mtime(self) -> float | None:
        try:
            return self.config_path.stat().st_mtime if self.config_path else None
        except OSError:
            return None

    def _look_at_config(self) -> None:
        if self.config_path is None or time.monotonic() < self._next_config_look_s:
            return
        self._next_config_look_s = time.monotonic() + CONFIG_LOOK_S
        m = self._mtime()
        if m is None or m == self._config_mtime:
            return
        self._config_mtime = m
        try:
            cal = calibration_of(load_config(self.config_path))
        except Exception as e:  # a half-written or broken file: keep what we had, say why once
            log.warning("config %s changed but does not load: %s", self.config_path, str(e).splitlines()[0])
            return
        if cal != self.calibration:
            log.info("calibration changed: %s", cal)
            self.calibration = cal
            self.emit("cell", self.cell_summary())

    def _conditions(self, conds: dict[str, bool]) -> None:
        now = self.now_ns()
        changed = []
        with self._lock:
            for kind, active in conds.items():
                a = self.alarms.set(kind, active, now)
                if a is not None:
                    changed.append(a.as_json())
        for a in changed:
            log.warning("alarm %s %s: %s", a["alarm_id"], "raised" if a["active"] else "cleared", a["text"])
            self.emit("alarm", a)

    # ------------------------------------------------------------------ reads

    def _trim(self) -> None:
        if len(self.jobs) > MAX_JOBS:
            for row in sorted(self.jobs.values(), key=lambda r: r["created_ns"])[: len(self.jobs) - MAX_JOBS]:
                del self.jobs[row["job_id"]]

    @staticmethod
    def public_job(row: dict[str, Any]) -> dict[str, Any]:
        pic = f"/api/jobs/{row['job_id']}/picture.jpg?attempt={row['attempt']}" if row["has_picture"] else None
        return {"job_id": row["job_id"], "delivery_id": row["delivery_id"], "label": row["label"],
                "state": row["state"], "step": row["step"], "reason": row["reason"], "cycle_s": row["cycle_s"],
                "stamp_ns": row["stamp_ns"], "created_ns": row["created_ns"], "attempt": row["attempt"],
                "picture": pic}

    def job_list(self) -> list[dict[str, Any]]:
        with self._lock:
            rows = sorted(self.jobs.values(), key=lambda r: r["created_ns"], reverse=True)
            return [self.public_job(r) for r in rows]

    def job(self, job_id: str) -> dict[str, Any] | None:
        with self._lock:
            row = self.jobs.get(job_id)
            return dict(row) if row else None

    def alarm_list(self) -> list[dict[str, Any]]:
        with self._lock:
            return [a.as_json() for a in self.alarms.all()]

    def ack(self, alarm_id: str, who: str) -> dict[str, Any] | None:
        with self._lock:
            a = self.alarms.ack(alarm_id, who, self.now_ns())
            out = a.as_json() if a else None
        if out:
            self.emit("alarm", out)
        return out

    def set_paused(self, paused: bool) -> None:
        with self._lock:
            changed, self.paused = self.paused != paused, paused
        if changed:
            self.emit("cell", self.cell_summary())

    def cell_summary(self) -> dict[str, Any]:
        with self._lock:
            agents = {role: bool(names) for role, names in self.agents.items()}
            return {"cell_id": self.cell_id, "paused": self.paused, "agents": agents,
                    "calibration": dict(self.calibration), "alarms": [a.as_json() for a in self.alarms.all()]}

    def stats(self) -> dict[str, Any]:
        with self._lock:
            rows = list(self.jobs.values())
        return job_stats(rows, self.now_ns())

    def snapshot(self) -> dict[str, Any]:
        """Everything a page that has just connected needs."""
        with self._lock:
            robot = self.robot_json
            det = self.detections.model_dump(mode="json") if self.detections else None
            preview = {"seq": self.preview_seq, "stamp_ns": self.preview_ns} if self.preview else None
        return {"cell": self.cell_summary(), "robot": robot, "detections": det, "preview": preview,
                "jobs": self.job_list(), "stats": self.stats()}
