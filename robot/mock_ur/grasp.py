"""The mock gripper's verdict on a grasp (pure): does a parallel gripper closing at this TCP pose
hold this part?

A part is held when the closing axis (the tool's +x) lies, in the part's top-face plane, within
`ANGLE_TOL_RAD` (±10°) of the part's narrow axis, and the jaws open wider than the part across it
(`[gripper] max_opening_m`). Closing along a bar's length fails, as it would on a real cell. A part
whose two sides are equal (a puck, a square block: the mock keeps sizes, not shapes) is held at any
yaw. Where the TCP must be for a grasp (tolerance about the top-face centre) is
`World._grasp_candidate`'s business.
"""

from __future__ import annotations

import math

import numpy as np

ANGLE_TOL_RAD = math.radians(10.0)
ROUND_REL_TOL = 0.02  # sides equal to 2 %: any closing yaw


def grasp_problem(T_base_part: np.ndarray, size_m: tuple[float, float, float], T_base_tcp: np.ndarray,
                  max_opening_m: float) -> str | None:
    """Why closing the gripper at `T_base_tcp` does not hold the part, or None when it does.
    `size_m`: width along the part's x, depth along its y, thickness."""
    width, depth = float(size_m[0]), float(size_m[1])
    narrow = min(width, depth)
    if narrow >= max_opening_m:
        return f"part is {narrow * 1e3:.1f} mm across, the jaws open to {max_opening_m * 1e3:.1f} mm"
    if abs(width - depth) <= ROUND_REL_TOL * max(width, depth):
        return None
    R_part_base = T_base_part[:3, :3].T
    closing = R_part_base @ T_base_tcp[:3, 0]  # the tool's +x in the part's frame
    if math.hypot(closing[0], closing[1]) < 1e-9:
        return "the closing axis is perpendicular to the part's top face"
    narrow_axis = 0 if width <= depth else 1  # part x or part y
    angle = math.atan2(closing[1], closing[0]) - (0.0 if narrow_axis == 0 else math.pi / 2)
    off = math.asin(min(1.0, abs(math.sin(angle))))  # a line: π-periodic
    if off > ANGLE_TOL_RAD:
        return (f"closing axis {math.degrees(off):.1f} deg off the part's narrow axis "
                f"(tolerance {math.degrees(ANGLE_TOL_RAD):.0f} deg)")
    return None
