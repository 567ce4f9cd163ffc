"""The cell program, declared as data: the pick and load steps in order.

`PROGRAM` *is* the program: the job runner walks it, journals each step before running it (the
JobStatus `step` names come from here) and moves the job to the step's `phase` (picking, then
loading) when it changes. Each step is a function of a `StepContext`; none of them decides what to
do after an error — that is the runner's and the recovery's job.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass

from robot.arm import ArmConnectionLost, ArmState, ProtectiveStop
from robot.motion import Motion
from robot.planner import GraspPlan, offset_pose_z
from schemas.cell import JobState
from schemas.config import CellConfig
from schemas.errors import ArmError

log = logging.getLogger(__name__)


@dataclass
class StepContext:
    cfg: CellConfig
    motion: Motion
    grasp: GraspPlan
    state: ArmState  # the arm's state read right before the first motion


@dataclass(frozen=True)
class Step:
    name: str
    phase: JobState  # PICKING or LOADING
    run: Callable[[StepContext], None]


# ----------------------------------------------------------------------------- pick


def approach(c: StepContext) -> None:
    if c.state.dout(c.cfg.gripper.close_output_bit):
        c.motion.set_output(c.cfg.gripper.close_output_bit, False)  # open before descending
    c.motion.move(c.grasp.approach_pose, joint=True)  # the transfer; descent and lift are straight lines


def descend(c: StepContext) -> None:
    c.motion.move(c.grasp.grasp_pose)


def grip(c: StepContext) -> None:
    gr = c.cfg.gripper
    c.motion.set_output(gr.close_output_bit, True)
    try:
        c.motion.wait_input(gr.held_input_bit, True, gr.close_timeout_s, "the gripper to confirm the part")
    except (ProtectiveStop, ArmConnectionLost):
        raise  # not a miss: the runner's recovery retreats slowly from the actual pose
    except ArmError:
        # Nothing held: open again and leave straight up, then fail the job.
        c.motion.set_output(gr.close_output_bit, False)
        c.motion.move(c.grasp.approach_pose)
        raise ArmError(f"gripper did not confirm the part (held input {gr.held_input_bit}) "
                       f"within close_timeout_s {gr.close_timeout_s:.1f}") from None


def lift(c: StepContext) -> None:
    c.motion.move(c.grasp.approach_pose)


# ----------------------------------------------------------------------------- load


def _above_vise(c: StepContext) -> list[float]:
    return offset_pose_z(list(c.cfg.mill.vise_pose), c.cfg.pick.approach_height_m)


def mill_ready(c: StepContext) -> None:
    m = c.cfg.mill
    c.motion.wait_input(m.busy_input_bit, False, m.cycle_timeout_s, "the mill to finish its cycle")
    if c.motion.poll().dout(m.vise_clamp_output_bit):
        c.motion.set_output(m.vise_clamp_output_bit, False)
        c.motion.wait_input(m.vise_clamped_input_bit, False, m.step_timeout_s, "the vise to open")


def door_open(c: StepContext) -> None:
    m = c.cfg.mill
    c.motion.set_output(m.door_open_output_bit, True)
    c.motion.wait_input(m.door_open_input_bit, True, m.door_timeout_s, "the mill door to open")


def to_mill(c: StepContext) -> None:
    for wp in c.cfg.mill.waypoints_pose:
        c.motion.move(wp)
    c.motion.move(_above_vise(c))


def place(c: StepContext) -> None:
    c.motion.move(list(c.cfg.mill.vise_pose))


def release(c: StepContext) -> None:
    gr = c.cfg.gripper
    c.motion.set_output(gr.close_output_bit, False)
    c.motion.wait_input(gr.held_input_bit, False, gr.close_timeout_s, "the gripper to release the part")


def retreat(c: StepContext) -> None:
    c.motion.move(_above_vise(c))
    for wp in reversed(c.cfg.mill.waypoints_pose):
        c.motion.move(wp)


def clamp(c: StepContext) -> None:
    m = c.cfg.mill
    c.motion.set_output(m.vise_clamp_output_bit, True)
    c.motion.wait_input(m.vise_clamped_input_bit, True, m.step_timeout_s, "the vise to clamp")


def door_close(c: StepContext) -> None:
    m = c.cfg.mill
    c.motion.set_output(m.door_open_output_bit, False)
    c.motion.wait_input(m.door_closed_input_bit, True, m.door_timeout_s, "the mill door to close")


def cycle_start(c: StepContext) -> None:
    m = c.cfg.mill
    c.motion.set_output(m.cycle_start_output_bit, True)
    started = c.motion.wait_any_input((m.busy_input_bit, m.cycle_complete_input_bit), m.step_timeout_s)
    c.motion.set_output(m.cycle_start_output_bit, False)
    if not started:
        raise ArmError(f"timeout after {m.step_timeout_s:.1f} s waiting for the mill to start its cycle "
                       f"(busy input {m.busy_input_bit} / complete input {m.cycle_complete_input_bit})")


PICKING, LOADING = JobState.PICKING, JobState.LOADING

PROGRAM: tuple[Step, ...] = (
    Step("approach", PICKING, approach),
    Step("descend", PICKING, descend),
    Step("grip", PICKING, grip),
    Step("lift", PICKING, lift),
    Step("mill_ready", LOADING, mill_ready),
    Step("door_open", LOADING, door_open),
    Step("to_mill", LOADING, to_mill),
    Step("place", LOADING, place),
    Step("release", LOADING, release),
    Step("retreat", LOADING, retreat),
    Step("clamp", LOADING, clamp),
    Step("door_close", LOADING, door_close),
    Step("cycle_start", LOADING, cycle_start),
)

STEP_NAMES = tuple(s.name for s in PROGRAM)
