"""Delivery acknowledgement logic with an in-process bus (pure logic; the wire version runs in the e2e tests)."""

import pytest

from agent.cell.amr import DeliveryNotAcknowledged, DeliveryTracker
from schemas import keys
from schemas.base import now_ns
from schemas.bus import InMemoryBus
from schemas.cell import DeliveryEvent, JobState, JobStatus


class LossyRobot:
    """Drops the first `lose` events (as a blinking network would), then acks every event it sees."""

    def __init__(self, bus, cell_id, lose):
        self.bus, self.cell_id, self.lose, self.seen, self.jobs = bus, cell_id, lose, 0, {}
        bus.subscribe(keys.delivery_key(cell_id), DeliveryEvent, self.on_delivery)

    def on_delivery(self, ev):
        self.seen += 1
        if self.seen <= self.lose:
            return
        st = self.jobs.setdefault(ev.delivery_id, JobStatus(cell_id=self.cell_id, stamp_ns=now_ns(), job_id="job-" + ev.delivery_id,
                                                            delivery_id=ev.delivery_id, state=JobState.QUEUED))
        self.bus.publish(keys.job_key(self.cell_id, st.job_id), st, reliable=True)


def test_resends_until_acknowledged_and_creates_one_job():
    bus = InMemoryBus()
    robot = LossyRobot(bus, "c1", lose=2)
    tracker = DeliveryTracker(bus, "c1")
    st = tracker.deliver("d-1", retry_s=0.01, timeout_s=5)
    assert st.state is JobState.QUEUED and st.delivery_id == "d-1"
    assert robot.seen == 3 and list(robot.jobs) == ["d-1"]
    sent = [k for k, _ in bus.published if k == keys.delivery_key("c1")]
    assert len(sent) == 3


def test_terminal_wait_and_timeout():
    bus = InMemoryBus()
    tracker = DeliveryTracker(bus, "c1")
    with pytest.raises(DeliveryNotAcknowledged, match="not acknowledged"):
        tracker.deliver("d-2", retry_s=0.01, timeout_s=0.05)
    bus.publish(keys.job_key("c1", "job-d-3"), JobStatus(cell_id="c1", stamp_ns=now_ns(), job_id="job-d-3", delivery_id="d-3",
                                                         state=JobState.LOADED))
    assert tracker.wait_terminal("d-3", 1).state is JobState.LOADED
    assert tracker.wait_terminal("d-4", 0.01) is None


def test_lost_terminal_status_is_asked_for_again():
    """The robot's 'loaded' was published while the router was down: a repeat of the event gets it."""
    bus = InMemoryBus()
    robot = LossyRobot(bus, "c1", lose=0)
    tracker = DeliveryTracker(bus, "c1")
    tracker.deliver("d-5", retry_s=0.01, timeout_s=5)
    # the job ends, but its status never reaches the tracker (lost in the outage)
    robot.jobs["d-5"] = robot.jobs["d-5"].model_copy(update={"state": JobState.LOADED, "stamp_ns": now_ns()})
    st = tracker.wait_terminal("d-5", timeout_s=5, resend_s=0.05)
    assert st is not None and st.state is JobState.LOADED
    assert robot.seen >= 2 and list(robot.jobs) == ["d-5"]
