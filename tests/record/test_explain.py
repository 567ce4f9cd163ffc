"""`pickcell replay --explain` over recordings made with the recorder's sink: the decision and the
reason come from the robot agent's own functions (robot.checks.check_pick / timed_out)."""

from __future__ import annotations

import subprocess
from pathlib import Path

from agent.record.explain import explain_recording, recorded_config
from agent.record.replay import open_recording
from robot.checks import Refusal, check_pick, timed_out
from schemas.cell import JobState
from schemas.vision import DetectionFrame
from tests.conftest import REPO, pickcell_cmd
from tests.record.helpers import T0_NS, delivery, detection, frame, state, status, write_mcap

S = 1_000_000_000


def cell_traffic(det_fn, seconds: float = 12.0, outcome=None) -> list:
    es = [state("cell-1", T0_NS + i * S // 10) for i in range(int(seconds * 10))]
    es += [frame("cell-1", i, T0_NS + i * S // 30, det_fn(i)) for i in range(int(seconds * 30))]
    es.append(delivery("cell-1", "d1", T0_NS + 1 * S))
    es.append(status("cell-1", "d1", T0_NS + 1 * S + 5_000_000, JobState.QUEUED))
    if outcome is not None:
        es.append(status("cell-1", "d1", T0_NS + 2 * S, *outcome))
    return es


def explain(tmp_path: Path, entries) -> str:
    return explain_recording(open_recording(write_mcap(tmp_path / "r.mcap", entries)))


def test_low_confidence_rejected_with_the_agents_reason(tmp_path):
    out = explain(tmp_path, cell_traffic(lambda i: detection(confidence=0.3),
                                         outcome=(JobState.REJECTED, "low confidence: 0.30 < min_confidence 0.50 "
                                                  "within detection_timeout_s 10.0")))
    rec = open_recording(tmp_path / "r.mcap")
    cfg = recorded_config(rec)
    f = DetectionFrame.model_validate_json(frame("cell-1", 40, T0_NS + 40 * S // 30, detection(confidence=0.3)).data)
    direct = check_pick(f, "red-puck", T0_NS + S, T0_NS + 40 * S // 30, (0.3, 0, 0.3, 3.14159, 0, 0), cfg)
    assert isinstance(direct, Refusal)
    assert f"decision: REJECT: {timed_out(direct, cfg).reason}" in out
    assert "the same reason the agent gave" in out
    assert "confidence 0.30 >= min_confidence 0.50: REFUSED" in out


def test_outside_the_pick_zone_is_final_at_the_first_frame(tmp_path):
    out = explain(tmp_path, cell_traffic(lambda i: detection(xyz=(0.0, 0.02, 0.2))))  # 0.49 m above the table
    assert "decision: REJECT: outside pick zone: grasp at [0.350, -0.020, 0.490] m" in out
    # the frame at hand when the job starts predates the delivery (wait), the next one is final: no more waiting
    assert "frames considered: 2" in out and "1 x waiting: no detection of red-puck newer than the delivery" in out
    assert "NO" in out.split("decision:")[0]  # the table marks it out of the zone


def test_unsettled_then_settled_picks_and_names_the_frame(tmp_path):
    out = explain(tmp_path, cell_traffic(lambda i: detection(settled=i >= 60), outcome=(JobState.LOADED, None)))
    assert "decision: PICK red-puck (frame seq 60," in out
    assert "unsettled detection" in out  # the frames it waited on before
    assert "grasp plan (robot.planner.plan_grasp): grasp [0.350, -0.020, 0.030" in out
    assert "recorded outcome: loaded" in out and "the controller accepted the poses: the job moved and ended loaded" in out


def test_no_detection_at_all_times_out(tmp_path):
    out = explain(tmp_path, cell_traffic(lambda i: detection(label="other")))
    assert "decision: REJECT: no detection of red-puck within detection_timeout_s 10.0" in out


def test_cli_explain_and_its_errors(tmp_path):
    path = write_mcap(tmp_path / "r.mcap", cell_traffic(lambda i: detection(confidence=0.3)))
    r = subprocess.run([*pickcell_cmd(), "replay", str(path), "--explain"], cwd=REPO, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    assert "decision: REJECT: low confidence" in r.stdout
    r = subprocess.run([*pickcell_cmd(), "replay", str(tmp_path / "missing.mcap"), "--explain"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr and "recording not found" in r.stderr
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    r = subprocess.run([*pickcell_cmd(), "replay", str(tmp_path / "junk.mcap"), "--explain"], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr


def test_a_delivery_before_the_window_is_not_decided_again(tmp_path):
    es = [frame("cell-1", i, T0_NS + i * S // 30, detection()) for i in range(30)]
    es.append(status("cell-1", "d0", T0_NS + S // 2, JobState.FAILED, "protective stop during descend"))
    out = explain(tmp_path, es)
    assert "delivery d0 (job-d0): its DeliveryEvent is before the recording's window" in out
    assert "recorded: failed: protective stop during descend" in out and "decision:" not in out


def test_the_wait_lasts_until_the_agents_recorded_decision(tmp_path):
    """The agent starts its detection wait after its controller checks: a pick it made 11.5 s after the
    delivery arrived is found again (not a timeout at 10 s), and the decision time is shown."""
    es = cell_traffic(lambda i: detection(settled=i >= 30 * 12), seconds=14.0)
    es.append(status("cell-1", "d1", T0_NS + int(12.5 * S), JobState.PICKING))
    out = explain(tmp_path, es)
    assert "the agent's own decision is recorded at +11.50 s" in out
    assert "decision: PICK red-puck (frame seq 360," in out
