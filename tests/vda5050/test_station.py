"""Station readiness (pure) and its publisher: ready only when the cell can take a part."""

from __future__ import annotations

from agent.vda5050.station import StationPublisher, StationReadiness, gone
from schemas.cell import JobState, JobStatus
from schemas.robot import RobotState

CELL = "cell-1"


def robot(**kw) -> RobotState:
    return RobotState(cell_id=CELL, stamp_ns=1, **{"connected": True, **kw})


def job(delivery_id: str, state: JobState, stamp_ns: int) -> JobStatus:
    return JobStatus(cell_id=CELL, stamp_ns=stamp_ns, job_id=f"job-{delivery_id}", delivery_id=delivery_id, state=state)


def test_ready_needs_a_fresh_idle_robot():
    r = StationReadiness(CELL, robot_state_timeout_s=2.0, job_timeout_s=60.0)
    st = r.status(0.0)
    assert not st.ready and "no RobotState" in st.reason
    r.robot_state(robot(), 10.0)
    st = r.status(10.5)
    assert st.ready and st.reason is None and st.zone_clear is None and st.cell_id == CELL
    assert not r.status(12.5).ready and "more than 2 s" in r.status(12.5).reason


def test_each_reason_not_to_send_a_vehicle():
    cases = [(robot(connected=False), "no connection"), (robot(attention="no safe retreat"), "needs an operator"),
             (robot(intake_running=False), "intake is down"), (robot(paused=True), "paused by the operator"),
             (robot(current_job_id="job-x"), "job job-x is running")]
    for state, why in cases:
        r = StationReadiness(CELL, 2.0, 60.0)
        r.robot_state(state, 0.0)
        st = r.status(0.1)
        assert not st.ready and why in st.reason, (state, st.reason)
    r = StationReadiness(CELL, 2.0, 60.0)
    r.robot_state(robot(paused=True, current_job_id="job-x"), 0.0)
    st = r.status(0.1)
    assert st.paused and st.current_job == "job-x"


def test_a_delivery_holds_the_station_until_its_job_ends():
    r = StationReadiness(CELL, 2.0, 60.0)
    r.robot_state(robot(), 0.0)
    r.delivery_sent("d1", 0.0)
    st = r.status(0.1)
    assert not st.ready and st.current_job == "job-d1" and st.last_delivery_id == "d1" and st.last_job_state is None
    r.job_status(job("d1", JobState.QUEUED, 10), 0.2)
    r.job_status(job("d1", JobState.PICKING, 20), 0.3)
    r.job_status(job("d1", JobState.QUEUED, 15), 0.35)  # a late, older status changes nothing
    assert r.status(0.4).last_job_state == "picking"
    r.job_status(job("d1", JobState.LOADED, 30), 0.5)
    r.robot_state(robot(), 0.5)
    st = r.status(0.6)
    assert st.ready and st.last_delivery_id == "d1" and st.last_job_state == "loaded" and st.current_job is None


def test_a_job_never_heard_of_again_stops_holding_the_station():
    r = StationReadiness(CELL, 2.0, job_timeout_s=5.0)
    r.job_status(job("d1", JobState.PICKING, 10), 0.0)
    r.robot_state(robot(), 6.0)
    assert not r.status(4.0).ready
    assert r.status(6.1).ready


def test_publisher_sends_changes_and_again_when_forced():
    sent: list[bytes] = []
    connected = [True]

    def publish(topic: str, payload: bytes) -> bool:
        if connected[0]:
            sent.append(payload)
        return connected[0]

    pub = StationPublisher(publish, "uagv/v2/pickcell/cell-1/station")
    r = StationReadiness(CELL, 2.0, 60.0)
    r.robot_state(robot(), 0.0)
    assert pub.update(r.status(0.1)) and not pub.update(r.status(0.2))  # the stamp alone is no change
    assert pub.update(r.status(0.2), force=True)  # after a reconnect
    connected[0] = False
    r.robot_state(robot(paused=True), 0.3)
    assert not pub.update(r.status(0.4))
    connected[0] = True
    assert pub.update(r.status(0.5))  # what could not be sent goes out at the next chance
    assert len(sent) == 3 and pub.published == 3
    will = gone(CELL)
    assert not will.ready and "gone" in will.reason
