"""The mock cell's world: parts with true poses, a gripper on a digital output, a CNC mill on
digital IO. Pure logic: `update(now_s, do_bits, T_base_tcp)` advances it and returns the digital
input bits it drives.

Bit numbering as in actual_digital_*_bits: 0-7 standard, 8-15 configurable, 16-17 tool.
A part's pose is the pose of its top-face centre in the base (= table) frame, +z up out of the face.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robot.mock_ur.events import Emit
from robot.mock_ur.grasp import grasp_problem
from schemas import frames as F
from schemas.config import GripperConfig, MillConfig, MockConfig


@dataclass
class Part:
    part_id: str
    label: str
    T_base_part: np.ndarray  # top-face centre
    size_m: tuple[float, float, float]  # width (part x), depth (part y), thickness (below the top face)
    location: str = "table"  # table | gripper | vise
    T_tcp_part: np.ndarray | None = None
    machined: bool = False
    look: dict[str, Any] | None = None  # how the simulated camera renders it (see `check_look`)

    def info(self, T_base_tcp: np.ndarray) -> dict[str, Any]:
        T = self.pose_T(T_base_tcp)
        out = {"part_id": self.part_id, "label": self.label, "pose": F.T_to_pose(T),
               "size_m": list(self.size_m), "location": self.location, "machined": self.machined}
        if self.look is not None:
            out["look"] = dict(self.look)
        return out

    def pose_T(self, T_base_tcp: np.ndarray) -> np.ndarray:
        if self.location == "gripper" and self.T_tcp_part is not None:
            return T_base_tcp @ self.T_tcp_part
        return self.T_base_part


# ---------------------------------------------------------------------- tray parts

LOOK_SHAPES = ("rod", "box", "cylinder")


def _bgr(value: Any, key: str) -> list[float]:
    if (not isinstance(value, (list, tuple)) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 255 for v in value)):
        raise ValueError(f"look.{key} must be 3 numbers 0..255 (B, G, R), got {value!r}")
    return [float(v) for v in value]


def check_look(look: Any) -> dict[str, Any]:
    """A part's appearance for the simulated camera (the mock only stores and reports it):
    `shape` rod | box | cylinder, `body_bgr`, optional `cap_bgr` with `cap_fraction` (0..0.5,
    a rod's cap), optional `specular` (0..1) and `shininess` (1..200). Unknown keys are refused."""
    if not isinstance(look, dict):
        raise ValueError(f"look must be an object, got {type(look).__name__}")
    allowed = {"shape", "body_bgr", "cap_bgr", "cap_fraction", "specular", "shininess"}
    extra = sorted(set(look) - allowed)
    if extra:
        raise ValueError(f"look: unknown keys {extra} (allowed: {sorted(allowed)})")
    if look.get("shape") not in LOOK_SHAPES:
        raise ValueError(f"look.shape must be one of {list(LOOK_SHAPES)}, got {look.get('shape')!r}")
    out: dict[str, Any] = {"shape": look["shape"], "body_bgr": _bgr(look.get("body_bgr"), "body_bgr")}
    if look.get("cap_bgr") is not None:
        out["cap_bgr"] = _bgr(look["cap_bgr"], "cap_bgr")
        frac = look.get("cap_fraction", 0.25)
        if not isinstance(frac, (int, float)) or not 0 <= frac <= 0.5:
            raise ValueError(f"look.cap_fraction must be 0..0.5, got {frac!r}")
        out["cap_fraction"] = float(frac)
    for key, lo, hi in (("specular", 0.0, 1.0), ("shininess", 1.0, 200.0)):
        if key in look:
            v = look[key]
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
                raise ValueError(f"look.{key} must be {lo}..{hi}, got {v!r}")
            out[key] = float(v)
    return out


def _bit_name_map(g: GripperConfig, m: MillConfig) -> tuple[dict[int, str], dict[int, str]]:
    outs = {g.close_output_bit: "gripper_close", m.door_open_output_bit: "door_open",
            m.vise_clamp_output_bit: "vise_clamp", m.cycle_start_output_bit: "cycle_start"}
    ins = {g.held_input_bit: "gripper_held", m.door_open_input_bit: "door_is_open",
           m.door_closed_input_bit: "door_is_closed", m.vise_clamped_input_bit: "vise_clamped",
           m.busy_input_bit: "mill_busy", m.cycle_complete_input_bit: "cycle_complete"}
    return outs, ins


@dataclass
class World:
    gripper_cfg: GripperConfig
    mill_cfg: MillConfig
    mock_cfg: MockConfig
    emit: Emit
    parts: dict[str, Part] = field(default_factory=dict)
    # faults
    gripper_empty_count: int = 0  # > 0: the next N closes grasp nothing; -1: all of them
    door_stuck: bool = False

    def __post_init__(self) -> None:
        self.out_names, self.in_names = _bit_name_map(self.gripper_cfg, self.mill_cfg)
        self.reset()

    def reset(self) -> None:
        self.parts.clear()
        self.prev_do = 0
        self.gripper_state = "open"  # open | closing | closed | opening
        self.gripper_t_s = 0.0
        self.held_id: str | None = None
        self.door = "closed"  # closed | opening | open | closing
        self.door_t_s = 0.0
        self.vise = "unclamped"  # unclamped | clamping | clamped | unclamping
        self.vise_t_s = 0.0
        self.busy = False
        self.busy_until_s = 0.0
        self.cycle_complete = False
        self.T_base_tcp = np.eye(4)
        self.gripper_empty_count = 0
        self.door_stuck = False

    # ------------------------------------------------------------------ parts

    def place_part(self, part_id: str, label: str, pose: list[float], size_m: tuple[float, float, float],
                   location: str = "table", look: dict[str, Any] | None = None) -> None:
        if look is not None:
            look = check_look(look)
        if location not in ("table", "vise", "gripper"):
            raise ValueError(f"location must be table, vise or gripper, got {location!r}")
        if part_id in self.parts and self.parts[part_id].location == "gripper":
            raise ValueError(f"part {part_id!r} is held by the gripper")
        part = Part(part_id, label, F.pose_to_T(pose), size_m, location, look=look)
        if location == "gripper":
            # Handed to the gripper (a calibration target, an operator's test part): held at this
            # base-frame pose relative to the TCP as it is now, the gripper closed on it.
            if self.held_id is not None:
                raise ValueError(f"the gripper already holds {self.held_id!r}")
            part.T_tcp_part = F.inv(self.T_base_tcp) @ part.T_base_part
            self.held_id = part_id
            self.gripper_state = "closed"
        self.parts[part_id] = part
        self.emit("part", action="placed", part_id=part_id, label=label, pose=list(map(float, pose)),
                  location=location)

    def rebase_held(self, T_tcpnew_tcpold: np.ndarray) -> None:
        """The TCP offset changed: keep the held part where it is on the flange."""
        part = self.parts.get(self.held_id) if self.held_id is not None else None
        if part is not None and part.T_tcp_part is not None:
            part.T_tcp_part = T_tcpnew_tcpold @ part.T_tcp_part

    def remove_part(self, part_id: str) -> None:
        p = self.parts.pop(part_id, None)
        if p is None:
            raise KeyError(f"no part {part_id!r}")
        if self.held_id == part_id:
            self.held_id = None
        self.emit("part", action="removed", part_id=part_id)

    def _grasp_candidate(self) -> Part | None:
        tol = self.mock_cfg.grasp_tolerance_m
        p_tcp = self.T_base_tcp[:3, 3]
        best, best_d = None, math.inf
        for part in self.parts.values():
            if part.location == "gripper":
                continue
            T_part_base = F.inv(part.T_base_part)
            p = F.transform_point(T_part_base, p_tcp)
            # within tol of the top-face centre in xy, and between the bottom and tol above the top
            if math.hypot(p[0], p[1]) <= tol and -part.size_m[2] - tol <= p[2] <= tol:
                d = float(np.linalg.norm(p))
                if d < best_d:
                    best, best_d = part, d
        return best

    def _release(self, now_s: float) -> None:
        if self.held_id is None:
            return
        part = self.parts.get(self.held_id)
        self.held_id = None
        if part is None:
            return
        T = part.pose_T(self.T_base_tcp)
        part.T_tcp_part = None
        vise = self.mill_cfg.vise_pose
        p = T[:3, 3]
        r = self.mock_cfg.vise_region_m
        if all(abs(p[i] - vise[i]) <= r[i] for i in range(3)):
            part.location = "vise"
            part.T_base_part = T
        else:
            # falls onto the table upright, keeping its yaw
            x_dir = T[:3, 0]
            yaw = math.atan2(x_dir[1], x_dir[0]) if math.hypot(x_dir[0], x_dir[1]) > 1e-6 else 0.0
            part.location = "table"
            part.T_base_part = F.make_T(F.rot_z(yaw), [p[0], p[1], self.mock_cfg.table_z_m + part.size_m[2]])
        self.emit("part", action="released", part_id=part.part_id, location=part.location,
                  pose=F.T_to_pose(part.T_base_part))

    # ------------------------------------------------------------------ update

    def update(self, now_s: float, do_bits: int, T_base_tcp: np.ndarray) -> int:
        """Advance to `now_s` with these digital outputs and TCP; returns the digital input bits."""
        self.T_base_tcp = T_base_tcp
        changed = do_bits ^ self.prev_do
        if changed:
            for bit in range(18):
                if changed >> bit & 1:
                    self.emit("io_out", bit=bit, value=bool(do_bits >> bit & 1), name=self.out_names.get(bit))
        self.prev_do = do_bits
        # level-triggered like a PLC scan: the gripper, door and vise follow their output's level
        self._update_gripper(now_s, do_bits, T_base_tcp)
        self._update_door(now_s, do_bits, changed)
        self._update_vise(now_s, do_bits)
        self._update_cycle(now_s, do_bits, changed)
        return self._input_bits()

    def _update_gripper(self, now_s: float, do_bits: int, T_base_tcp: np.ndarray) -> None:
        close = bool(do_bits >> self.gripper_cfg.close_output_bit & 1)
        if close and self.gripper_state in ("open", "opening"):
            self.gripper_state, self.gripper_t_s = "closing", now_s + self.mock_cfg.gripper_close_s
            self.emit("gripper", state="closing", tcp_pose=F.T_to_pose(T_base_tcp))
        elif not close and self.gripper_state in ("closed", "closing"):
            self._release(now_s)
            self.gripper_state, self.gripper_t_s = "opening", now_s + self.mock_cfg.gripper_close_s
            self.emit("gripper", state="opening", tcp_pose=F.T_to_pose(T_base_tcp))
        if self.gripper_state == "closing" and now_s >= self.gripper_t_s:
            self.gripper_state = "closed"
            part = self._grasp_candidate()
            if part is not None and self.gripper_empty_count != 0:
                if self.gripper_empty_count > 0:
                    self.gripper_empty_count -= 1
                self.emit("fault", name="gripper_empty", part_id=part.part_id)
                part = None
            why = None if part is None else grasp_problem(part.T_base_part, part.size_m, T_base_tcp,
                                                          self.gripper_cfg.max_opening_m)
            if why is not None:  # across the part's long side, or a part wider than the jaws: it slips
                self.emit("fault", name="grasp_failed", part_id=part.part_id, reason=why)
                part = None
            if part is not None:
                part.location = "gripper"
                part.T_tcp_part = F.inv(T_base_tcp) @ part.T_base_part
                self.held_id = part.part_id
            self.emit("gripper", state="closed", tcp_pose=F.T_to_pose(T_base_tcp),
                      part_id=self.held_id)
            if part is not None:
                self.emit("part", action="grasped", part_id=part.part_id, location="gripper",
                          pose=F.T_to_pose(part.T_base_part))
        elif self.gripper_state == "opening" and now_s >= self.gripper_t_s:
            self.gripper_state = "open"
            self.emit("gripper", state="open", tcp_pose=F.T_to_pose(T_base_tcp))

    def _update_door(self, now_s: float, do_bits: int, changed: int) -> None:
        m = self.mill_cfg
        want_open = bool(do_bits >> m.door_open_output_bit & 1)
        if want_open and self.door in ("closed", "closing"):
            if self.door_stuck:
                if changed >> m.door_open_output_bit & 1:
                    self.emit("mill", state="door_stuck")
            else:
                self.door, self.door_t_s = "opening", now_s + self.mock_cfg.door_move_s
                self.emit("mill", state="door_opening")
        elif not want_open and self.door in ("open", "opening"):
            self.door, self.door_t_s = "closing", now_s + self.mock_cfg.door_move_s
            self.emit("mill", state="door_closing")
        if self.door == "opening" and now_s >= self.door_t_s:
            self.door = "open"
            self.cycle_complete = False
            self.emit("mill", state="door_open")
        elif self.door == "closing" and now_s >= self.door_t_s:
            self.door = "closed"
            self.emit("mill", state="door_closed")

    def _update_vise(self, now_s: float, do_bits: int) -> None:
        clamp = bool(do_bits >> self.mill_cfg.vise_clamp_output_bit & 1)
        if clamp and self.vise in ("unclamped", "unclamping"):
            self.vise, self.vise_t_s = "clamping", now_s + self.mock_cfg.clamp_s
            self.emit("mill", state="vise_clamping")
        elif not clamp and self.vise in ("clamped", "clamping"):
            self.vise, self.vise_t_s = "unclamping", now_s + self.mock_cfg.clamp_s
            self.emit("mill", state="vise_unclamping")
        if self.vise == "clamping" and now_s >= self.vise_t_s:
            self.vise = "clamped"
            self.emit("mill", state="vise_clamped", part_id=self._part_in_vise())
        elif self.vise == "unclamping" and now_s >= self.vise_t_s:
            self.vise = "unclamped"
            self.emit("mill", state="vise_unclamped")

    def _update_cycle(self, now_s: float, do_bits: int, changed: int) -> None:
        bit = self.mill_cfg.cycle_start_output_bit
        if changed >> bit & 1 and do_bits >> bit & 1:
            if self.busy:
                self.emit("mill", state="cycle_start_ignored", reason="busy")
            elif self.door != "closed" or self.vise != "clamped":
                self.emit("mill", state="cycle_start_rejected",
                          reason=f"door {self.door}, vise {self.vise}")
            else:
                self.busy, self.busy_until_s, self.cycle_complete = True, now_s + self.mock_cfg.cycle_s, False
                self.emit("mill", state="busy", part_id=self._part_in_vise())
        if self.busy and now_s >= self.busy_until_s:
            self.busy, self.cycle_complete = False, True
            pid = self._part_in_vise()
            if pid is not None:
                self.parts[pid].machined = True
            self.emit("mill", state="cycle_complete", part_id=pid)

    def _input_bits(self) -> int:
        g, m = self.gripper_cfg, self.mill_cfg
        bits = 0
        if self.held_id is not None and self.gripper_state == "closed":
            bits |= 1 << g.held_input_bit
        if self.door == "open":
            bits |= 1 << m.door_open_input_bit
        if self.door == "closed":
            bits |= 1 << m.door_closed_input_bit
        if self.vise == "clamped":
            bits |= 1 << m.vise_clamped_input_bit
        if self.busy:
            bits |= 1 << m.busy_input_bit
        if self.cycle_complete:
            bits |= 1 << m.cycle_complete_input_bit
        return bits

    def _part_in_vise(self) -> str | None:
        for p in self.parts.values():
            if p.location == "vise":
                return p.part_id
        return None

    def state(self) -> dict[str, Any]:
        return {
            "parts": [p.info(self.T_base_tcp) for p in self.parts.values()],
            "gripper": {"state": self.gripper_state, "held_part_id": self.held_id},
            "mill": {"door": self.door, "vise": self.vise, "busy": self.busy,
                     "cycle_complete": self.cycle_complete, "part_in_vise": self._part_in_vise(),
                     "door_stuck": self.door_stuck},
        }
