import json
import subprocess

import pytest
from pydantic import ValidationError

from schemas import keys
from schemas.bus import InMemoryBus
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.errors import BusError
from schemas.vision import Detection, DetectionFrame, PixelBox
from tests.conftest import REPO, pickcell_cmd


def _frame(**kw):
    det = Detection(label="red-puck", position_m=(0.1, 0.2, 0.69), yaw_rad=0.5, confidence=0.9, settled=True,
                    pixel_box=PixelBox(u=640, v=360, w=58, h=58, angle_deg=0))
    base = dict(cell_id="cell-1", camera_id="cam-1", seq=3, stamp_ns=1, frame_id="camera", source="x", detections=(det,))
    base.update(kw)
    return DetectionFrame(**base)


def test_roundtrip_and_version():
    f = _frame()
    data = json.loads(f.model_dump_json())
    assert data["schema_version"] == 1 and data["detections"][0]["pixel_box"]["angle_deg"] == 0
    assert DetectionFrame.model_validate_json(f.model_dump_json()) == f
    data["schema_version"] = 2
    with pytest.raises(ValidationError):
        DetectionFrame.model_validate(data)


def test_frozen_and_validated():
    f = _frame()
    with pytest.raises(ValidationError):
        f.seq = 4  # type: ignore[misc]
    with pytest.raises(ValidationError):
        _frame(frame_id="world")
    with pytest.raises(ValidationError):
        JobStatus(cell_id="c", stamp_ns=1, job_id="j", delivery_id="d", state="exploded")
    assert JobState.LOADED.terminal and not JobState.PICKING.terminal


def test_keys():
    assert keys.detections_key("cell-1") == "pickcell/cell-1/vision/detections"
    assert keys.latest_key("cell-1") == "pickcell/cell-1/vision/latest"
    assert keys.delivery_key("cell-1") == "pickcell/cell-1/amr/delivery"
    assert keys.robot_state_key("cell-1") == "pickcell/cell-1/robot/state"
    assert keys.job_key("cell-1", "job-7") == "pickcell/cell-1/jobs/job-7"
    with pytest.raises(BusError):
        keys.job_key("cell-1", "a/b")
    with pytest.raises(BusError):
        keys.detections_key("**")


def test_in_memory_bus_rejects_malformed_and_keeps_serving():
    bus = InMemoryBus()
    got = []
    bus.subscribe(keys.jobs_wildcard("c"), DeliveryEvent, got.append)
    bus.inject("pickcell/c/jobs/1", b"{not json")
    bus.inject("pickcell/c/jobs/1", b'{"cell_id": "c"}')
    bus.publish("pickcell/c/jobs/2", DeliveryEvent(cell_id="c", stamp_ns=5, delivery_id="d1"))
    assert [e.delivery_id for e in got] == ["d1"]
    assert bus.rejected[keys.jobs_wildcard("c")] == 2  # counted under the subscription, not the sender's key


def test_schemas_export(tmp_path):
    r = subprocess.run([*pickcell_cmd(), "schemas", "export", str(tmp_path)], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    files = sorted(p.name for p in tmp_path.iterdir())
    assert "DetectionFrame.schema.json" in files and "JobStatus.schema.json" in files
    schema = json.loads((tmp_path / "DetectionFrame.schema.json").read_text())
    assert "detections" in schema["properties"]


def test_cli_user_error_is_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nfx = -1\n")
    r = subprocess.run([*pickcell_cmd(), "check-config", str(bad)], cwd=REPO, capture_output=True, text=True)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "camera.fx" in r.stderr and "-1" in r.stderr
    ok = subprocess.run([*pickcell_cmd(), "check-config", "config/cell.example.toml"], cwd=REPO, capture_output=True, text=True)
    assert ok.returncode == 0 and json.loads(ok.stdout)["cell"]["id"] == "cell-1"
