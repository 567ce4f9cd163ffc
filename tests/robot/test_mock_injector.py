"""The mock's fault injector, pure: two pending pstop_next_move faults, each armed for its own motion."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robot.mock_ur.faults import Fault
from robot.mock_ur.injector import FaultInjector


@dataclass
class _Motion:  # like the mock's motions: a dataclass holding numpy arrays (== on it is ambiguous)
    kind: str
    target: np.ndarray = field(default_factory=lambda: np.zeros(6))
    duration_s: float = 1.0


class _Ctl:
    def __init__(self) -> None:
        self.events: list[tuple[str, dict]] = []

    def emit(self, kind: str, **fields: object) -> None:
        self.events.append((kind, fields))


def test_two_pending_pstops_fire_once_each_for_their_own_motion():
    inj = FaultInjector(_Ctl())  # type: ignore[arg-type]
    inj.inject(Fault("pstop_next_move", {"after_s": 0.1, "fraction": None}))
    inj.inject(Fault("pstop_next_move", {"after_s": 0.1, "fraction": None}))
    m1, m2 = _Motion("linear"), _Motion("linear", np.ones(6))
    inj.arm_for(m1)
    inj.arm_for(m2)
    assert not inj.pstop_due(m2, 0.05)
    assert inj.pstop_due(m2, 0.2)  # used to raise ValueError (list.remove compared the motions' arrays)
    assert not inj.pstop_due(m2, 0.3)  # once
    assert inj.pstop_due(m1, 0.2) and inj.armed == []
