"""Fixtures of the mock-controller tests: one mock per test module on the module's own `HOST`
(127.0.0.x; each address has fixed ports), reset before each test, and the real ur_rtde clients,
disconnected before the mock stops (a 1.6.5 control client whose link dies may crash)."""

from __future__ import annotations

import pytest

from robot.mock_ur.launcher import MockUR


@pytest.fixture(scope="module")
def mock(request):
    with MockUR(request.module.HOST) as m:
        yield m


@pytest.fixture
def fresh(mock):
    mock.control.reset()
    return mock


@pytest.fixture
def recv(fresh):
    import rtde_receive

    r = rtde_receive.RTDEReceiveInterface(fresh.host)
    try:
        yield r
    finally:
        r.disconnect()


@pytest.fixture
def ctl(fresh):
    import rtde_control

    c = rtde_control.RTDEControlInterface(fresh.host)
    try:
        yield c
    finally:
        c.disconnect()


@pytest.fixture
def dash(fresh):
    import dashboard_client

    d = dashboard_client.DashboardClient(fresh.host)
    d.connect()
    try:
        yield d
    finally:
        d.disconnect()
