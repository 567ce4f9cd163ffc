"""Robot messages: the arm's state, published at 10 Hz on `pickcell/{cell_id}/robot/state`."""

from __future__ import annotations

from schemas.base import JobId, Message

Pose6 = tuple[float, float, float, float, float, float]


class RobotState(Message):
    """Arm state as read from the controller. Poses are UR `[x, y, z, rx, ry, rz]` (m, rotation vector rad).

    The agent's own health rides along: `intake_running` is false while the thread that takes and
    acknowledges deliveries is down (deliveries are then not acknowledged: senders keep re-sending);
    `threads_down` names every supervised thread that is not running; `attention` is set when the
    arm needs an operator (no safe retreat was possible) and the agent refuses jobs until an
    operator clears it (`pickcell/{cell_id}/operator/clear-attention`); `paused` is set while an
    operator has paused intake (the current job finishes, new deliveries wait queued).
    """

    connected: bool
    tcp_pose_rotvec: Pose6 | None = None
    joints_rad: Pose6 | None = None
    robot_mode: int | None = None
    safety_mode: int | None = None
    runtime_state: int | None = None
    digital_in_bits: int = 0
    digital_out_bits: int = 0
    current_job_id: JobId | None = None
    intake_running: bool = True
    threads_down: tuple[str, ...] = ()
    attention: str | None = None
    rejected_payloads: int = 0
    paused: bool = False  # an operator paused intake: deliveries are acknowledged as queued and wait
