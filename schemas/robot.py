"""Robot messages: the arm's state, published at 10 Hz on `pickcell/{cell_id}/robot/state`."""

from __future__ import annotations

from schemas.base import Message

Pose6 = tuple[float, float, float, float, float, float]


class RobotState(Message):
    """Arm state as read from the controller. Poses are UR `[x, y, z, rx, ry, rz]` (m, rotation vector rad)."""

    connected: bool
    tcp_pose_rotvec: Pose6 | None = None
    joints_rad: Pose6 | None = None
    robot_mode: int | None = None
    safety_mode: int | None = None
    runtime_state: int | None = None
    digital_in_bits: int = 0
    digital_out_bits: int = 0
    current_job_id: str | None = None
