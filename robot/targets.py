"""The controller's own verdict on target poses, asked once per pose and connection.

`isPoseWithinSafetyLimits` and `getInverseKinematicsHasSolution` of a fixed base-frame pose do not
change while the connection — its control program, TCP and payload — stays the same, and each
costs the controller a round trip (~9 ms a pose on the mock). So the answers are kept per arm
`generation` (a reconnect or a restored program starts afresh), the configured mill poses are
asked once per connection, and a job asks only for the poses not answered yet, in the same round
trip that reads the arm's state (`Arm.readiness`). Between jobs the worker may ask ahead for the
poses of the detection at hand (`ask_ahead`), so a delivery of a part already seen finds them
answered.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence

from robot.arm import Arm, Readiness
from robot.checks import target_problem
from robot.planner import offset_pose_z
from schemas.config import CellConfig

log = logging.getLogger(__name__)

_KEEP = 512  # answers kept per connection (distinct poses)


def _key(pose: Sequence[float]) -> tuple[float, ...]:
    return tuple(round(float(v), 9) for v in pose)


class TargetChecks:
    def __init__(self, cfg: CellConfig, arm: Arm) -> None:
        self.cfg, self.arm = cfg, arm
        self._generation = -1
        self._answers: dict[tuple[float, ...], tuple[bool, bool]] = {}
        self._mill_reason: str | None = None
        self._mill_checked = False

    def forget(self) -> None:
        """Drop every answer (a restored control program may come with other settings)."""
        self._answers.clear()
        self._mill_checked = False

    def _fresh(self) -> None:
        if self.arm.generation != self._generation:
            self._generation = self.arm.generation
            self.forget()

    def _store(self, poses: Sequence[Sequence[float]], results: Sequence[tuple[bool, bool]]) -> None:
        if len(self._answers) > _KEEP:
            self._answers.clear()
        for p, r in zip(poses, results, strict=True):
            self._answers[_key(p)] = r

    def mill_problem(self) -> str | None:
        """Why a configured mill pose is unusable, asked once per connection (raises `ArmError`)."""
        self._fresh()
        if not self._mill_checked:
            m = self.cfg.mill
            vise = list(m.vise_pose)
            poses = [list(p) for p in m.waypoints_pose] + [offset_pose_z(vise, self.cfg.pick.approach_height_m), vise]
            results = self.arm.check_targets(poses)
            self._store(poses, results)
            self._mill_reason = target_problem([("mill", p) for p in poses], results)
            if self._mill_reason:
                log.error("%s", self._mill_reason)
            self._mill_checked = True
        return self._mill_reason

    def readiness(self, named_poses: Sequence[tuple[str, Sequence[float]]]) -> tuple[Readiness, str | None]:
        """One round trip: the arm's state and remote mode, and the controller's answer for every
        pose not answered yet. Returns the reading and the first refused pose's reason (or None)."""
        self._fresh()
        missing = [p for _, p in named_poses if _key(p) not in self._answers]
        rd = self.arm.readiness(missing)
        self._store(missing, rd.targets)
        results = [self._answers[_key(p)] for _, p in named_poses]
        return rd, target_problem(named_poses, results)

    def known(self, poses: Sequence[Sequence[float]]) -> bool:
        self._fresh()
        return all(_key(p) in self._answers for p in poses)

    def ask_ahead(self, poses: Sequence[Sequence[float]]) -> None:
        """Ask the controller about `poses` now (between jobs), so a job does not wait for it."""
        self._fresh()
        missing = [p for p in poses if _key(p) not in self._answers]
        if missing:
            self._store(missing, self.arm.check_targets(missing))
