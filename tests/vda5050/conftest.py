"""Fixtures of the VDA 5050 tests: a real Mosquitto, a real zenoh router, and a stand-in robot agent
that answers deliveries over Zenoh the way `pickcell robot` does (for the bridge-level tests)."""

from __future__ import annotations

import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator

import pytest

from agent.vda5050.broker import Mosquitto
from schemas import keys
from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import DeliveryEvent, JobState, JobStatus
from schemas.robot import RobotState
from tests.conftest import REPO, free_port, pickcell_cmd, port_open, stop_process, wait_for

needs_mosquitto = pytest.mark.skipif(
    not (shutil.which("mosquitto") or os.path.exists("/usr/sbin/mosquitto")),
    reason="needs Debian's mosquitto package (apt-get install mosquitto)")


@pytest.fixture(scope="module")
def broker(tmp_path_factory) -> Iterator[Mosquitto]:
    if not (shutil.which("mosquitto") or os.path.exists("/usr/sbin/mosquitto")):
        pytest.skip("needs Debian's mosquitto package (apt-get install mosquitto)")
    b = Mosquitto(tmp_path_factory.mktemp("mosquitto"))
    b.start()
    yield b
    b.stop()


@pytest.fixture(scope="module")
def zenoh_router() -> Iterator[str]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([*pickcell_cmd(), "router", "--listen", endpoint], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        wait_for(lambda: port_open("127.0.0.1", port) or proc.poll() is not None, 15, what="router port")
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else "router exited"
        yield endpoint
    finally:
        stop_process(proc)


class StandInRobot:
    """Answers every DeliveryEvent with a JobStatus (queued, then loaded after `job_s`), deduplicating by
    delivery id as the robot agent does, and publishes an idle RobotState at 10 Hz (a simulated rate)."""

    def __init__(self, bus: ZenohBus, cell_id: str, job_s: float = 0.3) -> None:
        self.bus, self.cell_id, self.job_s = bus, cell_id, job_s
        self.events: list[DeliveryEvent] = []
        self.jobs: dict[str, JobStatus] = {}
        self.paused = False
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._timers: list[threading.Timer] = []
        self._sub = bus.subscribe(keys.delivery_key(cell_id), DeliveryEvent, self._delivery)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _status(self, delivery_id: str, state: JobState) -> JobStatus:
        st = JobStatus(cell_id=self.cell_id, stamp_ns=time.time_ns(), job_id=f"job-{delivery_id}",
                       delivery_id=delivery_id, state=state)
        self.jobs[delivery_id] = st
        self.bus.publish(keys.job_key(self.cell_id, st.job_id), st, reliable=True)
        return st

    def _delivery(self, ev: DeliveryEvent) -> None:
        with self._lock:
            if self._stop.is_set():
                return
            self.events.append(ev)
            known = self.jobs.get(ev.delivery_id)
            if known is not None:
                self.bus.publish(keys.job_key(self.cell_id, known.job_id), known, reliable=True)  # the ack of a repeat
                return
            self._status(ev.delivery_id, JobState.QUEUED)
        t = threading.Timer(self.job_s, self._finish, args=(ev.delivery_id,))
        self._timers.append(t)
        t.start()

    def _finish(self, delivery_id: str) -> None:
        with self._lock:
            if self._stop.is_set():
                return
            self._status(delivery_id, JobState.LOADED)

    def _run(self) -> None:
        while not self._stop.wait(0.1):
            self.bus.publish(keys.robot_state_key(self.cell_id),
                             RobotState(cell_id=self.cell_id, stamp_ns=time.time_ns(), connected=True,
                                        paused=self.paused))

    def delivery_ids(self) -> set[str]:
        with self._lock:
            return {e.delivery_id for e in self.events}

    def close(self) -> None:
        with self._lock:
            self._stop.set()
        for t in self._timers:
            t.cancel()
        self._thread.join(2)
        self._sub.undeclare()


@pytest.fixture(scope="module")
def zbus(zenoh_router) -> Iterator[ZenohBus]:
    bus = ZenohBus(zenoh_config_json(connect=[zenoh_router]))
    yield bus
    bus.close()
