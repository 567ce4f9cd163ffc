"""`pickcell replay FILE.mcap --explain`: the robot agent's own decision code over a recording, offline.

For every delivery in the recording it goes through the frames the agent had, in the order and at
the moments they arrived, with the agent's functions (not a copy of them):
`robot.detections.DetectionSource.problem` (frames refused before any check: other cell, clock
skew, too many detections), `robot.checks.check_pick` (the label's detection chosen by
`robot.planner.select_detection`, confidence, settling, staleness, the hand-eye gate, the grasp
plan of `robot.planner.plan_grasp` and the pick zone) and `robot.checks.timed_out`. The TCP pose it
plans from is the newest RobotState before each check, as the agent's state loop has it. What the
controller answered (reachability: safety limits, inverse kinematics; readiness) is asked live and
is not on the bus: for that the recorded JobStatus, the agent's verdict, is shown beside it.
"""

from __future__ import annotations

import bisect
import collections
import tomllib
from dataclasses import dataclass, field
from datetime import UTC, datetime

from pydantic import ValidationError

from agent.record.replay import Recording
from robot.checks import Pick, Refusal, check_pick, timed_out
from robot.clock import Clock
from robot.detections import DetectionSource
from robot.planner import detection_to_base, in_zone, select_detection
from schemas.cell import DeliveryEvent, JobStatus
from schemas.config import CellConfig, parse_config
from schemas.errors import ConfigError
from schemas.robot import RobotState
from schemas.vision import DetectionFrame


@dataclass
class Traffic:
    deliveries: list[tuple[int, DeliveryEvent]] = field(default_factory=list)  # first arrival of each
    unseen: set[str] = field(default_factory=set)  # deliveries known only from their JobStatus (window began later)
    statuses: dict[str, list[tuple[int, JobStatus]]] = field(default_factory=dict)  # by delivery id
    frames: list[tuple[int, DetectionFrame]] = field(default_factory=list)
    states: list[tuple[int, RobotState]] = field(default_factory=list)
    end_ns: int = 0


def recorded_config(rec: Recording) -> CellConfig:
    for name, data in rec.attachments.items():
        if name.endswith(".toml"):
            try:
                return parse_config(tomllib.loads(data.decode("utf-8")), f"{rec.path}:{name}")
            except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
                raise ConfigError(f"{rec.path}: its config attachment {name} is not valid TOML: {e}") from None
    raise ConfigError(f"{rec.path} holds no cell config attachment (record it with `pickcell record --config`)")


def load_traffic(rec: Recording) -> Traffic:
    t = Traffic()
    seen: set[str] = set()
    for m in rec.messages():
        t.end_ns = max(t.end_ns, m.log_ns)
        try:
            if m.schema == "DeliveryEvent":
                ev = DeliveryEvent.model_validate_json(m.data)
                if ev.delivery_id not in seen:
                    seen.add(ev.delivery_id)
                    t.deliveries.append((m.log_ns, ev))
            elif m.schema == "JobStatus":
                st = JobStatus.model_validate_json(m.data)
                t.statuses.setdefault(st.delivery_id, []).append((m.log_ns, st))
            elif m.schema == "DetectionFrame":
                t.frames.append((m.log_ns, DetectionFrame.model_validate_json(m.data)))
            elif m.schema == "RobotState":
                t.states.append((m.log_ns, RobotState.model_validate_json(m.data)))
        except ValidationError:
            continue  # the agent refused it at the bus too
    for st_list in t.statuses.values():  # a delivery recorded only through its statuses (window began later)
        first_ns, st = st_list[0]
        if st.delivery_id not in seen:
            seen.add(st.delivery_id)
            t.unseen.add(st.delivery_id)
            t.deliveries.append((first_ns, DeliveryEvent(cell_id=st.cell_id, stamp_ns=max(0, first_ns - 1),
                                                         delivery_id=st.delivery_id)))
    t.deliveries.sort(key=lambda x: x[0])
    return t


@dataclass
class Verdict:
    got: Pick | Refusal
    frame: DetectionFrame | None
    frame_log_ns: int | None
    check_ns: int
    considered: int
    refused_early: collections.Counter[str]
    reasons: collections.Counter[str]
    recording_ended: bool


def decide(cfg: CellConfig, t: Traffic, label: str | None, min_stamp_ns: int, start_ns: int,
           decided_ns: int | None = None) -> Verdict:
    """What the agent's detection wait (`DetectionSource.wait_pick`) decides over the recorded frames.

    The wait runs `detection_timeout_s` from `start_ns` (the delivery's arrival, or the end of the job
    before it); the agent itself may start it later (its controller checks come first), so when the
    recording holds the moment it decided (`decided_ns`: its picking or final status) the wait is
    taken to last at least until then."""
    now = [start_ns]
    clock = Clock(monotonic_s=lambda: now[0] / 1e9, wall_ns=lambda: now[0])
    source = DetectionSource(cfg, None, collections.Counter(), clock, None)  # type: ignore[arg-type]
    deadline_ns = max(start_ns + int(cfg.pick.detection_timeout_s * 1e9), decided_ns or 0)
    state_times = [ns for ns, _ in t.states]
    frame_times = [ns for ns, _ in t.frames]
    i0 = bisect.bisect_right(frame_times, start_ns) - 1  # the slot: the newest frame when the job starts
    candidates = t.frames[max(i0, 0):] if i0 >= 0 else t.frames[bisect.bisect_right(frame_times, start_ns):]
    refused: collections.Counter[str] = collections.Counter()
    reasons: collections.Counter[str] = collections.Counter()
    last: Refusal | None = None
    considered = 0
    newest: DetectionFrame | None = None
    for log_ns, frame in candidates:
        if log_ns > deadline_ns:
            break
        now[0] = max(log_ns, start_ns)
        why = source.problem(frame)
        if why is not None:
            refused[why.split(" (")[0]] += 1
            continue
        if newest is not None and frame.stamp_ns < newest.stamp_ns:
            continue  # latest wins by stamp, as in the agent's slot
        newest = frame
        considered += 1
        k = bisect.bisect_right(state_times, now[0]) - 1
        tcp = t.states[k][1].tcp_pose_rotvec if k >= 0 and t.states[k][1].tcp_pose_rotvec else (0.0,) * 6
        got = check_pick(frame, label, min_stamp_ns, now[0], tcp, cfg)
        if isinstance(got, Pick) or got.final:
            return Verdict(got, frame, log_ns, now[0], considered, refused, reasons, False)
        last = got
        reasons[got.reason] += 1
    if last is None:
        last = check_pick(None, label, min_stamp_ns, start_ns, (0.0,) * 6, cfg)  # type: ignore[assignment]
        reasons[last.reason] += 1
    ended = t.end_ns < deadline_ns
    return Verdict(timed_out(last, cfg), newest, None, min(deadline_ns, t.end_ns), considered, refused, reasons,
                   ended)


def _clock(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, UTC).strftime("%H:%M:%S.%f")[:-3]


def _vec(v, digits: int = 3) -> str:
    return "[" + ", ".join(f"{float(x):.{digits}f}" for x in v) + "]"


def _frame_table(cfg: CellConfig, frame: DetectionFrame, label: str | None, check_ns: int) -> list[str]:
    pick = cfg.pick
    chosen = select_detection(frame, label)
    age_s = (check_ns - frame.stamp_ns) / 1e9
    lines = [f"    frame seq {frame.seq} of {frame.camera_id} ({frame.frame_id} frame), {len(frame.detections)} "
             f"detection(s), {age_s:.3f} s old at the check (max_detection_age_s {pick.max_detection_age_s:.2f})",
             "      #  label            conf   settled  track  position in base [m]        in zone"]
    for i, d in enumerate(frame.detections):
        try:
            p_base, _ = detection_to_base(d, frame.frame_id, cfg.handeye)
            pos, zone = _vec(p_base), ("yes" if in_zone(p_base, pick) else "NO")
        except ValueError as e:
            pos, zone = f"({e})", "-"
        mark = "*" if d is chosen else " "
        lines.append(f"     {mark}{i:<2} {d.label:<16} {d.confidence:5.2f}  {'yes' if d.settled else 'NO':<7}  "
                     f"{d.track_id if d.track_id is not None else '-':<5}  {pos:<27} {zone}")
    if chosen is None:
        lines.append(f"    no detection of {label or 'any object'} in it")
    else:
        lines.append(f"    selected * (robot.planner.select_detection: label {label or 'any'}, settled first, "
                     "then the most confident)")
        ok = lambda b: "ok" if b else "REFUSED"  # noqa: E731
        lines.append(f"    confidence {chosen.confidence:.2f} >= min_confidence {pick.min_confidence:.2f}: "
                     f"{ok(chosen.confidence >= pick.min_confidence)}; settled: {ok(chosen.settled)}; "
                     f"age {age_s:.3f} s <= {pick.max_detection_age_s:.2f} s: {ok(age_s <= pick.max_detection_age_s)}")
    return lines


def explain_delivery(cfg: CellConfig, t: Traffic, arrival_ns: int, ev: DeliveryEvent, start_ns: int) -> list[str]:
    job = f"job-{ev.delivery_id}"
    statuses = t.statuses.get(ev.delivery_id, [])
    terminal = next(((ns, s) for ns, s in statuses if s.state.terminal), None)
    lines = [f"delivery {ev.delivery_id} ({job}), label {ev.label or 'any'}, arrived {_clock(arrival_ns)} UTC"]
    if terminal is not None:
        ns, s = terminal
        lines.append(f"  recorded outcome: {s.state.value} at +{(ns - arrival_ns) / 1e9:.2f} s"
                     + (f": {s.reason}" if s.reason else ""))
    elif statuses:
        lines.append(f"  recorded outcome: last seen {statuses[-1][1].state.value} (the recording ends before the end)")
    else:
        lines.append("  recorded outcome: no JobStatus recorded")
    if ev.delivery_id in t.unseen:
        last = (terminal or statuses[-1])[1]
        return [f"delivery {ev.delivery_id} ({job}): its DeliveryEvent is before the recording's window",
                f"  recorded: {last.state.value}" + (f": {last.reason}" if last.reason else ""),
                "  not decided again: the delivery's stamp and the frames the agent had then are not in the recording"]
    min_stamp_ns = ev.stamp_ns - int(cfg.pick.detection_lead_s * 1e9)
    decided = next((ns for ns, s in statuses if s.state.value == "picking" or s.state.terminal), None)
    v = decide(cfg, t, ev.label, min_stamp_ns, start_ns, decided)
    lines.append(f"  the agent's checks over the recorded frames (robot.checks.check_pick), from "
                 f"+{(start_ns - arrival_ns) / 1e9:.2f} s for up to detection_timeout_s {cfg.pick.detection_timeout_s:.1f}:")
    if decided is not None:
        lines.append(f"    the agent's own decision is recorded at +{(decided - arrival_ns) / 1e9:.2f} s")
    lags = [ns - f.stamp_ns for ns, f in t.frames if start_ns <= ns <= v.check_ns]
    if lags:
        lags.sort()
        lines.append(f"    frames reached the recorder {lags[len(lags) // 2] / 1e6:.1f} ms after their stamp "
                     f"(median; max {lags[-1] / 1e6:.1f} ms)")
    lines.append(f"    frames considered: {v.considered}"
                 + (f"; refused before the checks: {dict(v.refused_early)}" if v.refused_early else ""))
    for reason, n in v.reasons.most_common(4):
        lines.append(f"    {n} x waiting: {reason}")
    if v.frame is not None:
        lines += _frame_table(cfg, v.frame, ev.label, v.check_ns)
    he = cfg.handeye
    lines.append(f"    hand-eye calibration {he.calibration_id or '-'}: {he.calibration_status}")
    if isinstance(v.got, Pick):
        p = v.got.plan
        lines.append(f"    grasp plan (robot.planner.plan_grasp): grasp {_vec(p.grasp_pose)}, approach "
                     f"{_vec(p.approach_pose)}; in pick zone {list(cfg.pick.zone_min_m)} .. {list(cfg.pick.zone_max_m)}")
        lines.append(f"  decision: PICK {p.label} (frame seq {v.got.frame.seq}, +{(v.frame_log_ns - arrival_ns) / 1e9:.2f} s):"
                     " every check on the detection passed")
        lines.append("  reachability and readiness: asked of the controller live (safety limits, inverse kinematics, "
                     "remote control), not on the bus;")
        if terminal is not None and terminal[1].state.value == "rejected":
            lines.append(f"    the agent's recorded verdict: rejected: {terminal[1].reason}")
        elif terminal is not None:
            lines.append(f"    the controller accepted the poses: the job moved and ended {terminal[1].state.value}"
                         + (f" ({terminal[1].reason})" if terminal[1].reason else ""))
    else:
        lines.append(f"  decision: REJECT: {v.got.reason}")
        if v.recording_ended:
            lines.append("    (the recording ends before detection_timeout_s is over: later frames are not in it)")
        if terminal is not None and terminal[1].reason:
            same = terminal[1].reason == v.got.reason
            lines.append("    the same reason the agent gave" if same else
                         f"    the agent gave: {terminal[1].reason}")
    return lines


def explain_recording(rec: Recording, cfg: CellConfig | None = None) -> str:
    cfg = cfg or recorded_config(rec)
    t = load_traffic(rec)
    if not t.deliveries:
        return (f"{rec.path}: no delivery in the recording ({len(t.frames)} detection frames, {len(t.states)} "
                "robot states): nothing for the agent to decide")
    out = [f"{rec.path}: cell {cfg.cell.id}, {len(t.deliveries)} deliveries, {len(t.frames)} detection frames, "
           f"{len(t.states)} robot states"]
    busy_until = 0
    for arrival_ns, ev in t.deliveries:
        start_ns = max(arrival_ns, busy_until)  # the worker takes a job when the previous one has ended
        out.append("")
        out += explain_delivery(cfg, t, arrival_ns, ev, start_ns)
        terminal = [ns for ns, s in t.statuses.get(ev.delivery_id, []) if s.state.terminal]
        busy_until = terminal[0] if terminal else busy_until
    return "\n".join(out)
