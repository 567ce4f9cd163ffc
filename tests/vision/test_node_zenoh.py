"""`pickcell vision` as a child process, through a real `pickcell router`, seen by two sessions."""

from __future__ import annotations

import os
import signal
import subprocess
import threading

import pytest
import tomlkit

from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.vision import DetectionFrame
from tests.conftest import EXAMPLE_CONFIG, REPO, pickcell_cmd, stop_process, wait_for

pytestmark = pytest.mark.integration

CELL, CAMERA = "cell-1", "cam-1"


class Child:
    """A `pickcell vision` process whose stderr is collected by a thread."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen([*pickcell_cmd(), *args], cwd=REPO, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env={**os.environ})
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    @property
    def stderr(self) -> str:
        return "\n".join(self.lines)

    def terminate(self, timeout_s: float = 10.0) -> int:
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout_s)
        self._reader.join(5)
        return rc

    def close(self) -> None:
        stop_process(self.proc)
        for f in (self.proc.stdout, self.proc.stderr):
            if f is not None:
                f.close()


def alive_tokens(bus: ZenohBus, key: str) -> list[str]:
    return [str(r.ok.key_expr) for r in bus.session.liveliness().get(key, timeout=2.0) if r.ok is not None]


@pytest.fixture
def sessions(router_endpoint):
    conf = zenoh_config_json(connect=[router_endpoint])
    with ZenohBus(conf) as a, ZenohBus(conf) as b:
        yield a, b


def test_vision_agent_publishes_and_answers_latest(router_endpoint, sessions, tmp_path):
    sub_bus, query_bus = sessions
    got: list[DetectionFrame] = []
    lock = threading.Lock()

    def on_frame(msg: DetectionFrame) -> None:
        with lock:
            got.append(msg)

    sub_bus.subscribe(keys.detections_key(CELL), DetectionFrame, on_frame)
    previews: list[bytes] = []
    preview_sub = sub_bus.session.declare_subscriber(keys.preview_key(CELL), lambda s: previews.append(s.payload.to_bytes()))
    alive_key = keys.alive_key(CELL, "vision", CAMERA)
    child = Child("-v", "vision", "--config", str(EXAMPLE_CONFIG), "--source", "synthetic", "--connect", router_endpoint,
                  "--preview-dir", str(tmp_path))
    try:
        wait_for(lambda: len(got) >= 15 or child.proc.poll() is not None, 60, interval_s=0.05, what="15 frames")
        assert child.proc.poll() is None, child.stderr
        with lock:
            frames = list(got)
        seqs = [f.seq for f in frames]
        assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
        for f in frames:
            assert (f.cell_id, f.camera_id, f.frame_id, f.schema_version) == (CELL, CAMERA, "camera", 1)
            assert f.source.startswith("synthetic")
        # the example scene: one 40 mm puck (top face 0.67 m from the camera, 5 cm right, 3 cm down)
        seen = [d for f in frames for d in f.detections]
        assert seen and all(d.label == "red-puck" for d in seen)
        x, y, z = seen[-1].position_m
        assert abs(x - 0.05) < 0.005 and abs(y - 0.03) < 0.005 and abs(z - 0.67) < 0.01

        def settled_reply():
            replies = query_bus.query(keys.latest_key(CELL), DetectionFrame, timeout_s=2.0)
            return replies if replies and any(d.settled for d in replies[0].detections) else None

        replies = wait_for(settled_reply, 30, interval_s=0.1, what="a settled `latest` reply")
        assert len(replies) == 1 and replies[0].cell_id == CELL
        # the reply is a published frame: the subscription gets it too (the two paths race)
        wait_for(lambda: max(f.seq for f in got) >= replies[0].seq, 10, what="the replied frame on the subscription")
        assert alive_tokens(query_bus, alive_key.rsplit("/", 1)[0] + "/*") == [alive_key]
        wait_for(lambda: previews, 10, what="a JPEG preview")
        assert previews[0][:2] == b"\xff\xd8"  # JPEG SOI
        assert list(tmp_path.glob("cam-1-*.jpg"))
        preview_sub.undeclare()
        assert "vision agent: source synthetic" in child.stderr and '"cell":{"id":"cell-1"}' in child.stderr
        assert child.terminate() == 0, child.stderr
        assert "Traceback" not in child.stderr
        wait_for(lambda: alive_tokens(query_bus, alive_key) == [], 10, what="liveliness token gone")
    finally:
        child.close()


@pytest.mark.parametrize("source", ["file:/nonexistent.mp4", "device:99"])
def test_a_camera_that_does_not_open_is_retried_and_reported(router_endpoint, sessions, tmp_path, source):
    sub_bus, query_bus = sessions
    got: list[DetectionFrame] = []
    sub_bus.subscribe(keys.detections_key(CELL), DetectionFrame, got.append)
    config = tmp_path / "cell.toml"
    doc = tomlkit.parse(EXAMPLE_CONFIG.read_text())
    doc["vision"]["camera_retry_max_s"] = 0.4
    config.write_text(tomlkit.dumps(doc))
    child = Child("vision", "--config", str(config), "--source", source, "--connect", router_endpoint)
    try:
        wait_for(lambda: child.stderr.count("retrying in") >= 3 or child.proc.poll() is not None, 30,
                 interval_s=0.05, what="three retries reported")
        assert child.proc.poll() is None, child.stderr
        assert alive_tokens(query_bus, keys.alive_key(CELL, "vision", CAMERA)) == [keys.alive_key(CELL, "vision", CAMERA)]
        assert query_bus.query(keys.latest_key(CELL), DetectionFrame, timeout_s=1.0) == []
        assert got == []  # nothing fake published
        lines = [ln for ln in child.lines if "retrying in" in ln]
        assert "camera failures so far: 3" in lines[2]
        assert ("video file not found: /nonexistent.mp4" if source.startswith("file") else
                "cannot open camera source device:99") in lines[0]
        assert child.terminate() == 0
        assert "Traceback" not in child.stderr
    finally:
        child.close()


def test_bad_source_spec_is_a_one_line_error():
    proc = subprocess.run([*pickcell_cmd(), "vision", "--config", str(EXAMPLE_CONFIG), "--source", "usb:0"],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    import agent.cell.world_camera  # noqa: F401 - the CLI registers mock: the same way
    from agent.vision.camera.factory import spec_help

    assert proc.stderr.strip().splitlines() == [f"pickcell: error: bad source 'usb:0': use {spec_help()}"]
    assert "device:N" in spec_help() and "mock:HOST" in spec_help()


@pytest.mark.parametrize("source", ["file:/nonexistent.mp4", "device:99"])
def test_one_shot_grab_of_a_source_that_does_not_open(tmp_path, source):
    proc = subprocess.run([*pickcell_cmd(), "grab", "--source", source, "--out", str(tmp_path)],
                          cwd=REPO, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and proc.stderr.startswith("pickcell: error: ")
