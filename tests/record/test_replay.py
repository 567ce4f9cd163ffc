"""`pickcell replay` on a real router: a subscriber of a fresh cell id counts what arrives; count
and spacing match the recording (divided by the rate) within 5 %; payloads carry the new cell id
and a stamp from the moment they were re-published."""

from __future__ import annotations

import json
import statistics
import subprocess
import threading
import time

import pytest

from agent.record.channels import Entry
from agent.record.replay import Replayer, open_recording
from schemas.bus import ZenohBus, zenoh_config_json
from tests.conftest import REPO, pickcell_cmd, wait_for
from tests.record.helpers import JPEG, T0_NS, delivery, detection, frame, state, write_mcap

pytestmark = pytest.mark.integration
S = 1_000_000_000


def recording(tmp_path):
    es = [frame("cell-1", i, T0_NS + i * S // 30, detection()) for i in range(90)]  # 3 s at 30 Hz
    es += [state("cell-1", T0_NS + i * S // 10) for i in range(30)]
    es += [Entry(T0_NS + i * S // 2 + 7, "pickcell/cell-1/vision/preview", JPEG) for i in range(6)]
    es += [delivery("cell-1", "d1", T0_NS + S)]
    es += [Entry(T0_NS + 5, "pickcell/cell-1/alive/vision/cam-1", b"", "alive"),
           Entry(T0_NS + 2 * S, "pickcell/cell-1/alive/vision/cam-1", b"", "gone")]
    return write_mcap(tmp_path / "rec.mcap", es)


class Counter:
    def __init__(self, bus: ZenohBus, key: str) -> None:
        self.got: list[tuple[float, str, bytes]] = []
        self.lock = threading.Lock()
        self.h = bus.subscribe_keyed(key, self.on)

    def on(self, key: str, data: bytes) -> None:
        with self.lock:
            self.got.append((time.time_ns(), key, data))

    def of(self, suffix: str) -> list[tuple[float, str, bytes]]:
        with self.lock:
            return [g for g in self.got if g[1].endswith(suffix)]


@pytest.mark.parametrize("rate", [1.0, 2.0])
def test_replay_into_a_fresh_cell_keeps_count_and_spacing(router_endpoint, tmp_path, rate):
    rec = open_recording(recording(tmp_path))
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as sub, \
            ZenohBus(zenoh_config_json(connect=[router_endpoint])) as pub:
        counter = Counter(sub, "pickcell/cell-9/**")
        tokens: list[tuple[str, bool]] = []
        lh = sub.watch_liveliness("pickcell/cell-9/alive/**", lambda k, a: tokens.append((k, a)))
        wait_for(lambda: (pub.publish_bytes("pickcell/cell-9/sync", b"{}", encoding="application/json")
                          or counter.of("/sync")), 10, interval_s=0.05, what="the subscriber's route")
        n = Replayer(pub, rec, rate=rate, cell_id="cell-9").run()
        wait_for(lambda: len(counter.of("/detections")) >= 90, 10, what="every replayed frame")
        wait_for(lambda: ("pickcell/cell-9/alive/vision/cam-1", False) in tokens, 10, what="the token's end")
        counter.h.undeclare()
        lh.undeclare()
    assert n == 90 + 30 + 6 + 1 + 2
    assert (len(counter.of("/detections")), len(counter.of("/robot/state")), len(counter.of("/vision/preview")),
            len(counter.of("/amr/delivery"))) == (90, 30, 6, 1)
    assert ("pickcell/cell-9/alive/vision/cam-1", True) in tokens and ("pickcell/cell-9/alive/vision/cam-1", False) in tokens
    frames = counter.of("/detections")
    arrivals_s = [t / 1e9 for t, _, _ in frames]
    span_s = arrivals_s[-1] - arrivals_s[0]
    expect_span_s = 89 / 30 / rate
    assert abs(span_s - expect_span_s) <= 0.05 * expect_span_s, (span_s, expect_span_s)
    gaps = [b - a for a, b in zip(arrivals_s, arrivals_s[1:], strict=False)]
    assert abs(statistics.median(gaps) - 1 / 30 / rate) <= 0.05 / 30 / rate, statistics.median(gaps)
    payloads = [json.loads(d) for _, _, d in frames]
    assert [p["seq"] for p in payloads] == list(range(90)) and {p["cell_id"] for p in payloads} == {"cell-9"}
    # re-stamped to the moment of re-publication: fresh to an agent, not the recorded stamp
    assert all(0 <= t - p["stamp_ns"] < 0.2 * S for (t, _, _), p in zip(frames, payloads, strict=True))
    assert counter.of("/vision/preview")[0][2] == JPEG


def test_cli_replay_with_a_key_filter(router_endpoint, tmp_path):
    path = recording(tmp_path)
    with ZenohBus(zenoh_config_json(connect=[router_endpoint])) as sub:
        counter = Counter(sub, "pickcell/cell-1/**")
        r = subprocess.run([*pickcell_cmd(), "replay", str(path), "--connect", router_endpoint, "--rate", "10",
                            "--key", "pickcell/*/robot/**"], cwd=REPO, capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        wait_for(lambda: len(counter.of("/robot/state")) >= 30, 10, what="the replayed states")
        counter.h.undeclare()
    assert len(counter.of("/robot/state")) == 30 and not counter.of("/detections")
    r = subprocess.run([*pickcell_cmd(), "replay", str(path), "--rate", "0"], cwd=REPO, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "--rate must be > 0" in r.stderr and "Traceback" not in r.stderr


def test_loop_starts_over_until_stopped(tmp_path):
    from schemas.bus import InMemoryBus

    path = write_mcap(tmp_path / "short.mcap", [frame("cell-1", i, T0_NS + i * S // 100, detection()) for i in range(3)])
    bus = InMemoryBus()
    stop = threading.Event()
    seqs: list[int] = []

    def on(_key: str, data: bytes) -> None:
        seqs.append(json.loads(data)["seq"])
        if len(seqs) >= 7:
            stop.set()

    bus.subscribe_keyed("pickcell/**", on)
    Replayer(bus, open_recording(path), rate=4.0, loop=True).run(stop)
    assert seqs[:7] == [0, 1, 2, 0, 1, 2, 0]
