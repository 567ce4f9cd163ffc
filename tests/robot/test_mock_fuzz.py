"""Fuzz: malformed RTDE, dashboard and script-port input never crashes the mock, and a
well-behaved ur_rtde client keeps being served throughout."""

from __future__ import annotations

import socket
import struct
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from robot.mock_ur.launcher import MockUR
from tests.conftest import wait_for

pytestmark = pytest.mark.integration

HOST = "127.0.0.35"
FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

NAMES = ["timestamp", "actual_q", "actual_TCP_pose", "robot_mode", "input_int_register_0",
         "input_double_register_3", "standard_digital_output_mask", "standard_digital_output",
         "output_int_register_2", "nope", "", "x" * 300]


@pytest.fixture(scope="module")
def served():
    """The mock plus a well-behaved RTDEReceiveInterface and dashboard client."""
    import dashboard_client
    import rtde_receive

    with MockUR(HOST) as m:
        r = rtde_receive.RTDEReceiveInterface(HOST)
        d = dashboard_client.DashboardClient(HOST)
        d.connect()
        try:
            yield m, r, d
        finally:
            d.disconnect()
            r.disconnect()


_last_connect = [0.0]


def _blast(port: int, data: bytes, read: bool = True) -> None:
    # Pace new connections: this machine's loopback drops SYNs beyond a burst of ~20 connections
    # (then the connect waits for the 1 s SYN retransmit). Rate pacing, not synchronisation.
    wait_s = _last_connect[0] + 0.025 - time.monotonic()
    if wait_s > 0:
        time.sleep(wait_s)
    _last_connect[0] = time.monotonic()
    with socket.create_connection((HOST, port), timeout=5.0) as s:
        try:
            s.sendall(data)
            if read:
                s.settimeout(0.02)
                s.recv(65536)
        except OSError:
            pass  # the mock may close on us mid-way: that is the point


def _frame(t: int, payload: bytes, size_delta: int = 0) -> bytes:
    return struct.pack(">HB", max(0, min(65535, len(payload) + 3 + size_delta)), t) + payload


def _still_serving(m, r, d) -> None:
    assert m.alive(), m.stderr_text()[-2000:]
    assert r.isConnected()


rtde_message = st.one_of(
    st.binary(max_size=64),
    st.builds(_frame, st.sampled_from([ord(c) for c in "VvOISPUM"]) | st.integers(0, 255),
              st.binary(max_size=120), st.sampled_from([0, 0, 0, -2, 1, 7, -100])),
    st.builds(lambda f, names: _frame(ord("O"), struct.pack(">d", f) + ",".join(names).encode()),
              st.floats(allow_nan=True, allow_infinity=True), st.lists(st.sampled_from(NAMES), max_size=5)),
    st.builds(lambda names: _frame(ord("I"), ",".join(names).encode()), st.lists(st.sampled_from(NAMES), max_size=5)),
    st.builds(lambda rid, body: _frame(ord("U"), bytes([rid]) + body), st.integers(0, 3), st.binary(max_size=80)),
)


@FUZZ
@given(st.lists(rtde_message, min_size=1, max_size=6), st.booleans())
def test_rtde_fuzz(served, messages, handshake_first):
    m, r, d = served
    prefix = _frame(ord("V"), b"\x00\x02") if handshake_first else b""
    _blast(30004, prefix + b"".join(messages))
    _still_serving(m, r, d)


dashboard_input = st.one_of(
    st.binary(max_size=200),
    st.text(max_size=80).map(lambda t: (t + "\n").encode("utf-8", "surrogatepass")),
    st.sampled_from([b"robotmode\n", b"\x00\x01\x02\n", b"a" * 5000, b"programState\r\n", b"\xff\xfe\n",
                     b"load \xc3\xa9\n", b"unlock protective stop\n", b"\n\n\n"]),
)


@FUZZ
@given(st.lists(dashboard_input, min_size=1, max_size=4))
def test_dashboard_fuzz(served, chunks):
    m, r, d = served
    _blast(29999, b"".join(chunks))
    _still_serving(m, r, d)


@FUZZ
@given(st.one_of(st.binary(max_size=300),
                 st.text(max_size=200).map(lambda t: ("def f():\n" + t + "\nend\n").encode("utf-8", "surrogatepass"))))
def test_script_port_fuzz(served, data):
    m, r, d = served
    _blast(30003, data, read=False)
    _still_serving(m, r, d)


@FUZZ
@given(st.binary(max_size=200))
def test_control_api_fuzz(served, data):
    m, r, d = served
    _blast(30100, data + b"\n")
    _still_serving(m, r, d)


def test_after_the_fuzz_the_good_clients_are_still_served(served):
    m, r, d = served
    t0 = r.getTimestamp()
    wait_for(lambda: r.getTimestamp() > t0 + 0.05, 2, what="the stream to keep advancing")
    assert d.robotmode().startswith("Robotmode: ")
    assert m.control.ping()["host"] == HOST
    malformed = m.control.events(types=["malformed"])
    assert malformed, "the fuzz input should have been reported as malformed somewhere"
