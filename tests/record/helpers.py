"""Shared by the recording tests: entries of a synthetic cell, written with the recorder's own sink."""

from __future__ import annotations

from pathlib import Path

from agent.record.channels import Entry
from agent.record.writer import McapSink
from schemas import keys
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.robot import RobotState
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import FAST_CONFIG

T0_NS = 1_765_000_000_000_000_000
JPEG = b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4 + b"\xff\xd9"


def detection(confidence: float = 0.95, settled: bool = True, xyz=(0.0, 0.02, 0.66), label: str = "red-puck") -> Detection:
    return Detection(label=label, position_m=xyz, yaw_rad=0.2, confidence=confidence, settled=settled,
                     pixel_box=PixelBox(u=640, v=380, w=40, h=40, angle_deg=0), width_m=0.04, track_id=1)


def frame(cell: str, seq: int, stamp_ns: int, *dets: Detection) -> Entry:
    f = DetectionFrame(cell_id=cell, stamp_ns=stamp_ns, camera_id="cam-1", seq=seq, frame_id="camera",
                       source="synthetic", detections=dets)
    return Entry(stamp_ns + 2_000_000, keys.detections_key(cell), f.model_dump_json().encode())


def state(cell: str, stamp_ns: int) -> Entry:
    s = RobotState(cell_id=cell, stamp_ns=stamp_ns, connected=True, tcp_pose_rotvec=(0.3, 0.0, 0.3, 3.14159, 0, 0),
                   joints_rad=(0, -1.57, 1.57, -1.57, -1.57, 0))
    return Entry(stamp_ns + 1_000_000, keys.robot_state_key(cell), s.model_dump_json().encode())


def delivery(cell: str, delivery_id: str, stamp_ns: int, label: str = "red-puck") -> Entry:
    ev = DeliveryEvent(cell_id=cell, stamp_ns=stamp_ns, delivery_id=delivery_id, label=label)
    return Entry(stamp_ns + 1_000_000, keys.delivery_key(cell), ev.model_dump_json().encode())


def status(cell: str, delivery_id: str, log_ns: int, st: JobState, reason: str | None = None) -> Entry:
    js = JobStatus(cell_id=cell, stamp_ns=log_ns, job_id=f"job-{delivery_id}", delivery_id=delivery_id, state=st,
                   reason=reason)
    return Entry(log_ns, keys.job_key(cell, js.job_id), js.model_dump_json().encode())


def write_mcap(path: Path, entries: list[Entry], config_path: Path = FAST_CONFIG, cell: str = "cell-1") -> Path:
    sink = McapSink(path)
    sink.describe(cell_id=cell, endpoints=["tcp/127.0.0.1:7447"], keys=[f"pickcell/{cell}/**"],
                  config_name=config_path.name, config_bytes=config_path.read_bytes())
    for e in sorted(entries, key=lambda e: e.log_ns):
        sink.write(e)
    sink.close()
    return path
