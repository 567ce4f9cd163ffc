"""`pickcell soak`: the seeded chaos soak — the simulated cell under a schedule of faults, and its verdict.

The cell is `agent.cell.sim.Simulation` (router, per cell a mock UR, the vision and the robot agent as
child processes) on a config made fast for the soak (`soak_config_text`: `[mock] speed_scale` ≥ 6,
short mill timings, so a delivery takes about 3 s). The schedule (`schedule`) is a pure function
of the seed: which deliveries are hit, by which fault, when (`at` = a job state the delivery
reaches, plus `delay_s`) and with which parameters. Fault kinds (`FAULT_KINDS`):

- `router_restart`: the embedded router stopped for `outage_s`, then started on the same endpoint;
- `rtde_receive_drop`, `rtde_control_drop`: the mock closes that RTDE connection (`drop_rtde`);
- `pstop_mid_move`: a protective stop `fraction` of the way through the next move; the operator
  unlocks it on the dashboard once the job has ended;
- `estop`: an emergency stop, held `hold_s`, then released by the operator (release, power on,
  brake release — as on the pendant);
- `camera_unplug`: the simulated camera unplugged for `duration_s`;
- `robot_kill`, `vision_kill`: that agent SIGKILLed and started again at once;
- `gripper_empty`: the gripper's next close grips nothing;
- `door_stuck`: the mill door stays shut (freed by the operator once the job has ended);
- `slow_moves`: moves take `factor` times longer (until the job has ended).

`at = "idle"` injects the fault before the delivery's part is dropped: a fault that lands between
deliveries belongs to the next one. A fault whose trigger state the job never reaches is skipped
(the job then has no fault). After every delivery that was hit, the simulated operator clears
what the fault left (mock faults, stops), waits (≤ 30 s) for the arm to be ready again and, if
the robot agent raises `RobotState.attention`, sends it `operator/clear-attention` (counted as
`operator_clears`). The operator acts only after a fault the soak injected.

The run **holds** (exit 0) when:
1. every delivery ends in exactly one terminal state: the terminal states the DeliveryTracker saw
   for it are all the same, and the robot agent's journal (`jobs.sqlite3`) ends in that state;
2. none is lost or doubled: per cell, journal rows = deliveries, one row and one job id each;
3. no part is grasped twice: the mock's event log (polled incrementally, `after_seq`) has at most
   one `gripper` `closed` event holding each part;
4. every failed or rejected job has a reason, and the reason of a job hit by a fault names it
   (`REASON_WORDS`: e.g. "protective stop", "emergency stop", "door", "gripper", "interrupted");
5. at least 99 % of the deliveries not hit by a fault are loaded;
6. every agent's memory and open file descriptors stop growing after the first 10 % of the run.

Memory: VmRSS (`/proc/PID/status`, MiB) and the entries of `/proc/PID/fd` — the least of 8 reads
over ~0.5 s, so that a transient (the renderer's ~80 MiB for 0.1-0.3 s) is not taken for what the
process keeps — sampled after every delivery for the router, and per cell the vision agent, the
robot agent, its driver child and the mock controller (reported, not judged: a test fixture, not
an agent of the cell). A restarted process gets a new PID: each agent is judged on the longest run
of samples of one process after the first 10 % of the deliveries and after that process's own
first `PROCESS_WARMUP_DELIVERIES` (3) deliveries. It "stops growing" when
- its fd count at the end of that window exceeds the count at its start by at most `FDS_GROWTH_MAX`
  (1), judged over at least `MIN_JUDGED_SAMPLES` (5) samples; and
- its RSS growth — the least-squares slope of RSS over the delivery count, × 100: MiB per 100
  deliveries — is at most `RSS_SLOPE_MAX_MB_PER_100` (2), judged over at least `RSS_MIN_SAMPLES`
  (50) samples. Over fewer, an allocator's warm-up cannot be told from a leak (the vision agent's
  RSS floor rises in steps of up to ~65 MiB over its first ~40 deliveries, then holds), so a short
  run reports the RSS figures and judges the fds only.

stdout: a table of the faults and the agents, then with `--json` the summary as the last line:
`{"deliveries", "loaded", "failed", "rejected", "lost", "doubled", "grasped_twice", "jobs":
[{"delivery_id", "status", "fault", "reason", …}], "agents": {NAME: {"rss_mb_start", "rss_mb_end",
"rss_growth_mb_per_100", "fds_start", "fds_end", …}}, "wall_s", "holds", "violations",
"operator_clears", …}`. stderr: the live progress and each injection.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import random
import shutil
import signal
import socket
import sqlite3
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomlkit

from agent.cell.sim import DEFAULT_CONFIG, STOP_WATCHDOG_S, Cell, JobResult, Simulation
from schemas import keys
from schemas.base import now_ns
from schemas.cell import JobState
from schemas.config import read_config_text
from schemas.errors import ConfigError, PickcellError
from schemas.operator import CLEAR_ATTENTION, OperatorReply, OperatorRequest
from schemas.procs import StopWatchdog
from schemas.robot import RobotState

log = logging.getLogger(__name__)

FAULT_KINDS: tuple[str, ...] = (
    "router_restart", "rtde_receive_drop", "rtde_control_drop", "pstop_mid_move", "estop", "camera_unplug",
    "robot_kill", "vision_kill", "gripper_empty", "door_stuck", "slow_moves",
)

# When each kind may strike: "idle" = before the part is dropped, else once the job reaches that state.
TRIGGERS: dict[str, tuple[str, ...]] = {
    "router_restart": ("idle", "queued", "picking", "loading"),
    "rtde_receive_drop": ("picking", "loading"),
    "rtde_control_drop": ("picking", "loading"),
    "pstop_mid_move": ("picking", "loading"),
    "estop": ("picking", "loading"),
    "camera_unplug": ("idle", "queued"),
    "robot_kill": ("idle", "queued", "picking", "loading"),
    "vision_kill": ("idle", "queued", "picking"),
    "gripper_empty": ("queued",),
    "door_stuck": ("queued", "picking"),
    "slow_moves": ("queued", "picking"),
}

# A failed/rejected job hit by this fault must name it in its reason (any of the words, case-insensitive).
REASON_WORDS: dict[str, tuple[str, ...]] = {
    "rtde_receive_drop": ("connection", "connected", "controller", "link", "driver"),
    "rtde_control_drop": ("connection", "connected", "controller", "link", "driver", "program"),
    "pstop_mid_move": ("protective stop",),
    "estop": ("emergency stop",),
    "camera_unplug": ("detection", "camera"),
    "robot_kill": ("interrupted", "restart"),
    "vision_kill": ("detection",),
    "gripper_empty": ("gripper",),
    "door_stuck": ("door",),
    "slow_moves": ("timed out", "timeout"),
}

DEFAULT_FAULT_RATE = 0.25
MAX_HIT_FRACTION = 0.55  # the coverage floor (every kind once) never hits more than this share
LOADED_MIN_FRACTION = 0.99  # of the deliveries no fault hit
WARMUP_FRACTION = 0.10
RSS_SLOPE_MAX_MB_PER_100 = 2.0
RSS_MIN_SAMPLES = 50  # RSS is judged over at least this many deliveries of one process
FDS_GROWTH_MAX = 1
MIN_JUDGED_SAMPLES = 5  # fds are judged over at least this many
READY_TIMEOUT_S = 30.0
MOCK_MAX_EVENTS = 400
SAMPLE_READS, SAMPLE_SPACING_S = 8, 0.07
PROCESS_WARMUP_DELIVERIES = 3  # a (re)started process is judged from its 4th sample on
STATE_ORDER = {"idle": 0, "queued": 1, "picking": 2, "loading": 3}
# Sampled and reported, but not part of the verdict: the mock controller is the test's stand-in for
# the robot, not an agent of the cell.
FIXTURES = ("mock ",)


# ----------------------------------------------------------------------------- the schedule (pure)


@dataclass(frozen=True)
class ScheduledFault:
    delivery: int  # 0-based index of the delivery in its cell's run
    kind: str
    at: str  # idle | queued | picking | loading
    params: dict[str, float] = field(default_factory=dict)  # delay_s, and the kind's own

    def describe(self) -> str:
        extra = ", ".join(f"{k}={v:g}" for k, v in self.params.items() if k != "delay_s")
        when = "before the drop" if self.at == "idle" else f"at {self.at} +{self.params.get('delay_s', 0):.2f} s"
        return f"{self.kind} {when}" + (f" ({extra})" if extra else "")


def _draw_params(kind: str, at: str, rng: random.Random) -> dict[str, float]:
    p = {"delay_s": round(rng.uniform(0.0, 0.8), 3)}
    if at == "idle" or kind == "gripper_empty":  # armed at once: it strikes at the next close
        p["delay_s"] = 0.0
    if kind == "router_restart":
        p["outage_s"] = round(rng.uniform(0.5, 3.0), 3)
    elif kind == "pstop_mid_move":
        p["fraction"] = round(rng.uniform(0.2, 0.8), 3)
    elif kind == "estop":
        p["hold_s"] = round(rng.uniform(0.5, 2.0), 3)
    elif kind == "camera_unplug":
        p["duration_s"] = round(rng.uniform(1.5, 4.0), 3)
    elif kind == "slow_moves":
        p["factor"] = round(rng.uniform(2.0, 4.0), 2)
    return p


def fault_slots(deliveries: int) -> range:
    """The deliveries a fault may hit: never the first (a clean start), never the last 10 % (the
    run must see what each fault leaves behind: the next deliveries, the agents' memory and fds)."""
    return range(1, deliveries - max(1, math.ceil(WARMUP_FRACTION * deliveries)))


def hit_count(deliveries: int, kinds: int, rate: float) -> int:
    """How many deliveries a run hits: `rate` of them, but at least one per kind while that stays
    within `MAX_HIT_FRACTION` of the run; only `fault_slots`."""
    slots = len(fault_slots(deliveries))
    if slots <= 0 or kinds == 0 or rate <= 0:
        return 0
    n = math.floor(rate * deliveries + 0.5)
    n = max(n, min(kinds, math.floor(MAX_HIT_FRACTION * deliveries)))
    return min(n, slots)


def schedule(seed: int, deliveries: int, kinds: tuple[str, ...] | list[str] = FAULT_KINDS,
             rate: float = DEFAULT_FAULT_RATE, cell_index: int = 0) -> list[ScheduledFault]:
    """The faults of one cell's run, sorted by delivery: deterministic for (seed, cell_index).

    The kinds are shuffled, each once, before random extras, so a run covers every kind as soon
    as it hits at least as many deliveries as there are kinds (`hit_count`). Neither the first
    delivery nor the last 10 % are hit (`fault_slots`); at most one fault per delivery.
    """
    unknown = [k for k in kinds if k not in TRIGGERS]
    if unknown:
        raise ValueError(f"unknown fault kind(s) {unknown} (known: {', '.join(FAULT_KINDS)})")
    n_hit = hit_count(deliveries, len(kinds), rate)
    if n_hit == 0:
        return []
    rng = random.Random(f"pickcell-soak/{seed}/{cell_index}")  # str seeds are stable across runs
    order = list(kinds)
    rng.shuffle(order)
    picks = order[:n_hit] + [rng.choice(order) for _ in range(n_hit - len(order))]
    rng.shuffle(picks)
    where = sorted(rng.sample(fault_slots(deliveries), n_hit))
    out = []
    for idx, kind in zip(where, picks, strict=True):
        at = rng.choice(TRIGGERS[kind])
        out.append(ScheduledFault(idx, kind, at, _draw_params(kind, at, rng)))
    return out


# ----------------------------------------------------------------------------- the soak's config (pure)


def soak_config_text(base_text: str) -> str:
    """The soak's cell config: the base config (comments kept) with `[mock] speed_scale` ≥ 6, short
    mill timings and short mill/job timeouts, so a delivery takes a few seconds and a stuck door
    fails its job within 3 s."""
    doc = tomlkit.parse(base_text)

    def table(name: str) -> Any:
        if name not in doc:
            doc[name] = tomlkit.table()
        return doc[name]

    mock = table("mock")
    mock["speed_scale"] = max(float(mock.get("speed_scale", 1.0)), 6.0)
    # The event log is a bounded ring of ~2 KB events, ~50 a delivery: at the default 100 000 it
    # would fill (and grow the mock's memory) for 2000 deliveries. The soak reads it after every
    # delivery (and reports a gap), so a ring of a few deliveries is enough.
    mock["max_events"] = min(int(mock.get("max_events", MOCK_MAX_EVENTS)), MOCK_MAX_EVENTS)
    for key, top in (("door_move_s", 0.15), ("clamp_s", 0.1), ("cycle_s", 0.3), ("gripper_close_s", 0.2)):
        mock[key] = min(float(mock.get(key, top)), top)
    mill = table("mill")
    for key, top in (("door_timeout_s", 3.0), ("step_timeout_s", 5.0), ("cycle_timeout_s", 20.0)):
        mill[key] = min(float(mill.get(key, top)), top)
    sim = table("sim")
    sim["job_timeout_s"] = min(float(sim.get("job_timeout_s", 60.0)), 60.0)
    sim["ack_timeout_s"] = min(float(sim.get("ack_timeout_s", 30.0)), 30.0)
    return tomlkit.dumps(doc)


# ----------------------------------------------------------------------------- memory and fds (pure)


@dataclass(frozen=True)
class Sample:
    x: int  # deliveries done (in that agent's cell) when sampled
    pid: int
    rss_mb: float
    fds: int


def slope(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of ys over xs (0 when fewer than 2 distinct xs)."""
    if len(xs) < 2:
        return 0.0
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    if sxx == 0:
        return 0.0
    return sum((x - mx) * (y - my) for x, y in zip(xs, ys, strict=True)) / sxx


def judged_segment(samples: list[Sample], deliveries: int) -> list[Sample]:
    """The samples an agent is judged on: after the first `WARMUP_FRACTION` of the deliveries,
    the longest run of consecutive samples of one process (the latest on a tie)."""
    cutoff = max(1, math.ceil(WARMUP_FRACTION * deliveries))
    best: list[Sample] = []
    run: list[Sample] = []
    first_x = None
    prev_pid = None
    for s in samples:
        if s.pid != prev_pid:
            run, first_x, prev_pid = [], s.x, s.pid
        if s.x < cutoff or s.x < first_x + PROCESS_WARMUP_DELIVERIES:
            continue
        run.append(s)
        if len(run) >= len(best):
            best = list(run)
    return best


def growth(samples: list[Sample], deliveries: int) -> dict[str, Any]:
    """One agent's memory and fd figures (see the module docstring) and whether they stopped growing."""
    seg = judged_segment(samples, deliveries)
    pids = list(dict.fromkeys(s.pid for s in samples))
    out: dict[str, Any] = {"rss_mb_start": None, "rss_mb_end": None, "rss_growth_mb_per_100": None,
                           "fds_start": None, "fds_end": None, "samples": len(seg), "processes": len(pids),
                           "rss_judged": False, "fds_judged": False, "grows": False, "growing": []}
    if not seg:
        return out
    k = slope([float(s.x) for s in seg], [s.rss_mb for s in seg])
    out.update(rss_mb_start=round(seg[0].rss_mb, 2), rss_mb_end=round(seg[-1].rss_mb, 2),
               rss_growth_mb_per_100=round(100.0 * k, 3), fds_start=seg[0].fds, fds_end=seg[-1].fds,
               from_delivery=seg[0].x, to_delivery=seg[-1].x)
    if len(seg) >= MIN_JUDGED_SAMPLES:
        out["fds_judged"] = True
        if seg[-1].fds - seg[0].fds > FDS_GROWTH_MAX:
            out["growing"].append("fds")
    if len(seg) >= RSS_MIN_SAMPLES:
        out["rss_judged"] = True
        if 100.0 * k > RSS_SLOPE_MAX_MB_PER_100:
            out["growing"].append("rss")
    out["grows"] = bool(out["growing"])
    return out


def read_proc(pid: int) -> tuple[float, int] | None:
    """(VmRSS in MiB, open fds) of a live process, None when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            rss_kb = next((int(line.split()[1]) for line in f if line.startswith("VmRSS:")), None)
        fds = len(os.listdir(f"/proc/{pid}/fd"))
    except (OSError, ValueError, IndexError):
        return None
    if rss_kb is None:
        return None
    return rss_kb / 1024.0, fds


def child_pids(pid: int, marker: str) -> list[int]:
    """Children of `pid` whose command line contains `marker` (e.g. the robot agent's driver)."""
    out = []
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                kids = [int(c) for c in f.read().split()]
        except OSError:
            continue
        for c in kids:
            try:
                with open(f"/proc/{c}/cmdline", "rb") as f:
                    if marker.encode() in f.read():
                        out.append(c)
            except OSError:
                continue
    return out


# ----------------------------------------------------------------------------- the verdict (pure)


@dataclass
class JobView:
    """What the soak knows of one delivery at the end."""

    cell_id: str
    delivery_id: str
    status: str  # what the AMR side saw: loaded | failed | rejected (failed also for no end state)
    fault: str | None
    reason: str | None
    terminal_states: tuple[str, ...]  # distinct terminal states the tracker saw, in order
    journal_state: str | None
    journal_rows: int
    job_ids: tuple[str, ...] = ()  # distinct job ids of its JobStatus messages
    cycle_s: float | None = None
    fault_at: str | None = None
    controller: str | None = None  # what the mock controller logged during a job that did not load


def reason_names(fault: str | None, reason: str | None) -> bool:
    if not reason or not reason.strip():
        return False
    words = REASON_WORDS.get(fault or "", ())
    return not words or any(w in reason.lower() for w in words)


def judge(jobs: list[JobView], *, lost: int, doubled: int, grasped_twice: int,
          agents: dict[str, dict[str, Any]], errors: list[str] | None = None) -> list[str]:
    """Why the run does not hold (empty: it holds)."""
    v: list[str] = list(errors or [])
    for j in jobs:
        if len(set(j.terminal_states)) != 1:
            v.append(f"{j.delivery_id}: {len(set(j.terminal_states))} terminal states seen "
                     f"({', '.join(j.terminal_states) or 'none'})")
        elif j.journal_state != j.terminal_states[0]:
            v.append(f"{j.delivery_id}: the journal says {j.journal_state}, the job status said {j.terminal_states[0]}")
        if j.status != JobState.LOADED.value and not reason_names(j.fault, j.reason):
            v.append(f"{j.delivery_id} {j.status}" + (f" (fault {j.fault})" if j.fault else "")
                     + f": its reason {j.reason!r} does not name what happened")
    if lost:
        v.append(f"{lost} deliveries lost (no journal row)")
    if doubled:
        v.append(f"{doubled} deliveries doubled (more than one journal row or job)")
    if grasped_twice:
        v.append(f"{grasped_twice} parts grasped twice")
    clean = [j for j in jobs if j.fault is None]
    if clean:
        loaded = sum(1 for j in clean if j.status == JobState.LOADED.value)
        if loaded < LOADED_MIN_FRACTION * len(clean):
            v.append(f"only {loaded} of the {len(clean)} deliveries no fault hit were loaded "
                     f"(< {LOADED_MIN_FRACTION:.0%})")
    for name, g in agents.items():
        if g.get("grows") and g.get("in_verdict", True):
            v.append(f"{name} keeps growing ({' and '.join(g.get('growing', []))}): RSS {g['rss_growth_mb_per_100']} "
                     f"MiB per 100 deliveries ({g['rss_mb_start']} -> {g['rss_mb_end']} MiB over deliveries "
                     f"{g.get('from_delivery')}-{g.get('to_delivery')}), fds {g['fds_start']} -> {g['fds_end']}")
    return v


# ----------------------------------------------------------------------------- the run


def _dashboard(host: str, *commands: str, timeout_s: float = 5.0) -> list[str]:
    """What an operator types on the pendant, over the controller's dashboard (port 29999)."""
    with socket.create_connection((host, 29999), timeout=timeout_s) as s:
        f = s.makefile("rw")
        f.readline()  # banner
        replies = []
        for c in commands:
            f.write(c + "\n")
            f.flush()
            replies.append(f.readline().strip())
        return replies


@dataclass
class _Delivery:
    index: int
    delivery_id: str
    t_begin_s: float  # the end of the cell's previous delivery: an idle gap belongs to the next one
    t_end_s: float = 0.0
    fault: ScheduledFault | None = None
    injected_s: float | None = None
    result: JobResult | None = None


class Soak:
    def __init__(self, config_path: Path | None, *, deliveries: int, seed: int, cells: int = 1,
                 workdir: Path | None = None, base_host: str = "127.0.0.1", fault_rate: float = DEFAULT_FAULT_RATE,
                 kinds: tuple[str, ...] = FAULT_KINDS, progress: bool = True) -> None:
        if deliveries < 1:
            raise ConfigError(f"--deliveries must be >= 1, got {deliveries}")
        if not 0.0 <= fault_rate <= 1.0:
            raise ConfigError(f"--fault-rate must be between 0 and 1, got {fault_rate}")
        unknown = [k for k in kinds if k not in TRIGGERS]
        if unknown:
            raise ConfigError(f"--faults: unknown kind(s) {', '.join(unknown)} (known: {', '.join(FAULT_KINDS)})")
        path = Path(config_path) if config_path else DEFAULT_CONFIG
        try:
            text = soak_config_text(read_config_text(path))
        except tomlkit.exceptions.TOMLKitError as e:
            raise ConfigError(f"config {path} is not valid TOML: {e}") from None
        self.keep_workdir = workdir is not None
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="pickcell-soak-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.config_path = self.workdir / "soak.toml"
        self.config_path.write_text(text, encoding="utf-8")
        self.deliveries, self.seed, self.n_cells = deliveries, seed, cells
        self.fault_rate, self.kinds, self.progress = fault_rate, tuple(kinds), progress
        try:
            self.sim = Simulation(self.config_path, deliveries=deliveries, seed=seed, cells=cells, connect=[],
                                  workdir=self.workdir, base_host=base_host, progress=progress)
        except Exception:
            if not self.keep_workdir:
                shutil.rmtree(self.workdir, ignore_errors=True)
            raise
        self.schedules = {i: {f.delivery: f for f in schedule(seed, deliveries, self.kinds, fault_rate, i)}
                          for i in range(cells)}
        self.deliveries_by_cell: dict[str, list[_Delivery]] = {}
        self.samples: dict[str, list[Sample]] = {}
        self.grasps: dict[str, Counter[str]] = {}  # cell -> part id -> closed events holding it
        self._event_seq: dict[str, int] = {}
        self.router_outages: list[tuple[float, float]] = []
        self.robot_states: dict[str, RobotState] = {}
        self.operator: Counter[str] = Counter()
        self.errors: list[str] = []
        self.skipped: list[str] = []
        self._lock = threading.Lock()  # process (re)starts vs. stop
        self._stopping = threading.Event()
        self._subs: list[Any] = []
        self._warned_no_clear = False
        self.max_events_between_polls = 0
        self.loads: list[float] = []  # the machine's 1-minute load average after each delivery
        self.t0 = time.monotonic()

    # -- plumbing

    def say(self, msg: str) -> None:
        if self.progress:
            print(f"[{time.monotonic() - self.t0:7.1f} s] soak: {msg}", file=sys.stderr, flush=True)

    def start(self) -> None:
        self.sim.start()
        assert self.sim.bus is not None
        for cell in self.sim.cells:
            self.deliveries_by_cell[cell.cell_id] = []
            self.grasps[cell.cell_id] = Counter()
            self._event_seq[cell.cell_id] = 0
            self._subs.append(self.sim.bus.subscribe(keys.robot_state_key(cell.cell_id), RobotState,
                                                     lambda st, c=cell.cell_id: self.robot_states.__setitem__(c, st)))
        self.sample_all(0)

    def stop(self) -> None:
        with self._lock:
            self._stopping.set()
        for h in self._subs:
            with contextlib.suppress(Exception):
                h.undeclare()
        self.sim.stop()

    # -- sampling

    def _agents(self, cell: Cell) -> dict[str, int | None]:
        out: dict[str, int | None] = {}
        if cell.index == 0 and self.sim.router is not None:
            out["router"] = self.sim.router.proc.pid
        out[f"mock {cell.cell_id}"] = cell.mock.pid if cell.mock is not None else None
        out[f"vision {cell.cell_id}"] = cell.vision.proc.pid if cell.vision is not None else None
        robot = cell.robot.proc.pid if cell.robot is not None else None
        out[f"robot {cell.cell_id}"] = robot
        drivers = child_pids(robot, "robot.driver") if robot else []
        out[f"driver {cell.cell_id}"] = drivers[0] if drivers else None
        return out

    def sample_cell(self, cell: Cell, x: int) -> None:
        """One sample per agent: the least RSS and fd count of `SAMPLE_READS` reads over ~0.5 s
        (the vision agent's renderer allocates ~80 MiB for 0.1-0.3 s when the world changes: a
        single read would catch those transients, not what the process keeps)."""
        pids = {name: pid for name, pid in self._agents(cell).items() if pid}
        best: dict[str, tuple[float, int]] = {}
        for i in range(SAMPLE_READS):
            if i:
                time.sleep(SAMPLE_SPACING_S)  # the spacing of the reads, not a synchronisation
            for name, pid in pids.items():
                got = read_proc(pid)
                if got is not None:
                    old = best.get(name)
                    best[name] = got if old is None else (min(old[0], got[0]), min(old[1], got[1]))
        for name, (rss_mb, fds) in best.items():
            self.samples.setdefault(name, []).append(Sample(x, pids[name], rss_mb, fds))

    def sample_load(self) -> None:
        with contextlib.suppress(OSError):
            self.loads.append(os.getloadavg()[0])

    def sample_all(self, x: int) -> None:
        for cell in self.sim.cells:
            self.sample_cell(cell, x)

    def dead_children(self, cell: Cell) -> str:
        with self._lock:
            if self._stopping.is_set():
                return ""
            kids = [c for c in (cell.vision, cell.robot) if c is not None]
            if cell.index == 0 and self.sim.router is not None:
                kids.append(self.sim.router)
            dead = [f"{c.name} exited with code {c.proc.returncode}: {c.tail(300)}" for c in kids if not c.alive()]
            if cell.mock is not None and not cell.mock.alive():
                dead.append(f"the mock of {cell.cell_id} exited")
        return "; ".join(dead)

    def poll_grasps(self, cell: Cell) -> None:
        """The mock's gripper events since the last poll (its log is a bounded ring: poll often)."""
        last = self._event_seq[cell.cell_id]
        try:
            evs = cell.mock.control.events(after_seq=last)
        except PickcellError as e:
            self.errors.append(f"{cell.cell_id}: cannot read the mock's event log: {e}")
            return
        if evs and int(evs[0]["seq"]) != last + 1:
            self.errors.append(f"{cell.cell_id}: the mock's event log dropped events {last + 1}..{int(evs[0]['seq']) - 1} "
                               "before the soak read them (raise [mock] max_events)")
        for ev in evs:
            self._event_seq[cell.cell_id] = max(self._event_seq[cell.cell_id], int(ev["seq"]))
            if ev["type"] == "gripper" and ev.get("state") == "closed" and ev.get("part_id"):
                self.grasps[cell.cell_id][ev["part_id"]] += 1
        self.max_events_between_polls = max(self.max_events_between_polls, len(evs))

    # -- faults

    def _job_state(self, cell: Cell, delivery_id: str) -> int:
        """How far the job got: 0 nothing yet, 1 queued, 2 picking, 3 loading, 9 ended."""
        hist = cell.tracker.history.get(delivery_id, []) if cell.tracker else []
        best = 0
        for st in list(hist):
            best = max(best, 9 if st.state.terminal else STATE_ORDER.get(st.state.value, 0))
        return best

    def inject(self, cell: Cell, d: _Delivery, f: ScheduledFault, done: threading.Event,
               started: threading.Event) -> None:
        """Wait for the fault's moment in the delivery `d`, then inject it (in its own thread; `started`
        is set once the fault has struck, `done` once the delivery has ended)."""
        try:
            self._inject(cell, d, f, done, started)
        finally:
            started.set()

    def _inject(self, cell: Cell, d: _Delivery, f: ScheduledFault, done: threading.Event,
                started: threading.Event) -> None:
        want = STATE_ORDER[f.at]
        if want > 0:
            while True:
                got = self._job_state(cell, d.delivery_id)
                if got >= 9 or done.is_set() or self._stopping.is_set():
                    self.skipped.append(f"{d.delivery_id}: {f.describe()} (the job ended first)")
                    self.say(f"{cell.cell_id} {d.delivery_id}: {f.kind} skipped: the job ended before {f.at}")
                    return
                if got >= want:
                    break
                time.sleep(0.01)
            if f.params.get("delay_s"):
                time.sleep(f.params["delay_s"])  # the schedule's moment, not a synchronisation
            if self._job_state(cell, d.delivery_id) >= 9 or self._stopping.is_set():
                self.skipped.append(f"{d.delivery_id}: {f.describe()} (the job ended first)")
                self.say(f"{cell.cell_id} {d.delivery_id}: {f.kind} skipped: the job ended during the delay")
                return
        d.injected_s = time.monotonic()
        self.say(f"{cell.cell_id} {d.delivery_id}: injecting {f.describe()}")
        try:
            self._do(cell, f, started)
        except Exception as e:  # a soak failure, reported in the verdict
            self.errors.append(f"{d.delivery_id}: injecting {f.kind} failed: {e}")
            log.exception("injecting %s", f.kind)

    def _do(self, cell: Cell, f: ScheduledFault, started: threading.Event) -> None:
        ctl = cell.mock.control
        k, p = f.kind, f.params
        if k == "router_restart":
            with self._lock:
                if self._stopping.is_set():
                    return
                t0 = time.monotonic()
                self.sim.stop_router()
            started.set()
            time.sleep(p["outage_s"])  # the outage itself
            with self._lock:
                if self._stopping.is_set():
                    return
                self.sim.start_router()
                self.router_outages.append((t0, time.monotonic()))
        elif k in ("rtde_receive_drop", "rtde_control_drop"):
            ctl.inject("drop_rtde", which="receive" if k == "rtde_receive_drop" else "control")
        elif k == "pstop_mid_move":
            ctl.inject("pstop_next_move", fraction=p["fraction"])
        elif k == "estop":
            ctl.inject("estop")
            started.set()
            time.sleep(p["hold_s"])  # how long the button stays pressed
            self.release_estop(cell)
        elif k == "camera_unplug":
            ctl.set_camera(False)
            started.set()
            try:
                time.sleep(p["duration_s"])  # how long the camera stays unplugged
            finally:
                ctl.set_camera(True)
        elif k in ("robot_kill", "vision_kill"):
            role = "robot" if k == "robot_kill" else "vision"
            with self._lock:
                if self._stopping.is_set():
                    return
                child = getattr(cell, role)
                old_drivers = child_pids(child.proc.pid, "robot.driver") if role == "robot" else []
                child.proc.send_signal(signal.SIGKILL)
                child.proc.wait(10)
                setattr(cell, role, child.respawn())
            started.set()
            for pid in old_drivers:  # the driver must see its parent's pipe close and exit
                deadline = time.monotonic() + 10.0
                while read_proc(pid) is not None and time.monotonic() < deadline:
                    time.sleep(0.05)
                if read_proc(pid) is not None and _is_driver(pid):
                    self.errors.append(f"{cell.cell_id}: the killed robot agent's driver (pid {pid}) "
                                       "still runs 10 s later")
        elif k == "gripper_empty":
            ctl.inject("gripper_empty", count=1)
        elif k == "door_stuck":
            ctl.inject("door_stuck")
        elif k == "slow_moves":
            ctl.inject("slow_moves", factor=p["factor"])
        else:  # pragma: no cover - schedule() only draws known kinds
            raise ValueError(k)

    # -- the operator

    def release_estop(self, cell: Cell) -> None:
        """Release the e-stop, power on, release the brakes (the pendant's sequence after an e-stop)."""
        cell.mock.control.release_estop()
        replies = _dashboard(cell.host, "power on", "brake release")
        self.operator["estop_releases"] += 1
        log.info("%s: e-stop released (%s)", cell.cell_id, "; ".join(replies))

    def recover(self, cell: Cell, d: _Delivery) -> None:
        """After a delivery a fault hit: undo what the fault left, wait for the arm to be ready, clear
        the agent's `attention` if it asks for an operator."""
        ctl = cell.mock.control
        try:
            ctl.clear_faults()  # door freed, normal speed, armed stops and empty grips disarmed
            ctl.set_camera(True)
            w = ctl.world()
            if w["safety_mode"] in ("ROBOT_EMERGENCY_STOP", "SYSTEM_EMERGENCY_STOP") or w["robot_mode"] == "POWER_OFF":
                self.release_estop(cell)
            elif w["safety_mode"] == "PROTECTIVE_STOP":
                reply = _dashboard(cell.host, "unlock protective stop")
                self.operator["pstop_unlocks"] += 1
                self.say(f"{cell.cell_id}: operator: unlock protective stop: {reply[0]}")
        except (PickcellError, OSError) as e:
            self.errors.append(f"{d.delivery_id}: the operator could not reset the cell: {e}")
            return
        t_ns = now_ns()
        deadline = time.monotonic() + READY_TIMEOUT_S
        frames = threading.Event()  # a vision agent that restarts, or a camera plugged back, sends frames again
        assert self.sim.bus is not None
        sub = self.sim.bus.subscribe_bytes(keys.detections_key(cell.cell_id), lambda _b: frames.set())
        try:
            self._wait_ready(cell, ctl, t_ns, deadline, frames)
        finally:
            sub.undeclare()

    def _wait_ready(self, cell: Cell, ctl: Any, t_ns: int, deadline: float, frames: threading.Event) -> None:
        next_clear = next_unlock = 0.0
        why = "no robot state yet"
        while time.monotonic() < deadline and not self._stopping.is_set():
            st = self.robot_states.get(cell.cell_id)
            try:
                w = ctl.world()
            except PickcellError as e:
                why = f"mock: {e}"
                time.sleep(0.1)
                continue
            if st is not None and st.stamp_ns > t_ns:
                if st.attention:
                    why = f"attention: {st.attention}"
                    if time.monotonic() >= next_clear:
                        next_clear = time.monotonic() + 3.0
                        self.clear_attention(cell, st.attention)
                elif not st.connected:
                    why = "robot agent not connected to the controller"
                elif st.current_job_id is not None:
                    why = f"robot agent still busy with {st.current_job_id}"
                elif w["safety_mode"] == "PROTECTIVE_STOP" and time.monotonic() >= next_unlock:
                    next_unlock = time.monotonic() + 3.0
                    why = "protective stop"
                    reply = _dashboard(cell.host, "unlock protective stop")
                    self.operator["pstop_unlocks"] += 1
                    self.say(f"{cell.cell_id}: operator: protective stop while recovering: unlock: {reply[0]}")
                elif w["safety_mode"] != "NORMAL" or w["robot_mode"] != "RUNNING":
                    why = f"controller {w['safety_mode']} / {w['robot_mode']}"
                elif not frames.is_set():
                    why = "no frame from the vision agent yet"
                else:
                    return
            time.sleep(0.1)
        if not self._stopping.is_set():
            self.say(f"{cell.cell_id}: operator: the cell is not ready {READY_TIMEOUT_S:.0f} s after "
                     f"the fault ({why}); going on")
            self.operator["not_ready"] += 1

    def clear_attention(self, cell: Cell, what: str) -> None:
        assert self.sim.bus is not None
        self.operator["clears"] += 1
        req = OperatorRequest(cell_id=cell.cell_id, stamp_ns=now_ns(), identity="soak",
                              note=f"soak: cleared after an injected fault ({what[:120]})")
        try:
            replies = self.sim.bus.query(keys.operator_key(cell.cell_id, CLEAR_ATTENTION), OperatorReply,
                                         payload=req, timeout_s=2.0)
        except Exception as e:
            replies = []
            log.warning("clear-attention query failed: %s", e)
        if not replies:
            self.operator["clears_unanswered"] += 1
            if not self._warned_no_clear:
                self._warned_no_clear = True
                self.say(f"{cell.cell_id}: operator: clear-attention got no reply (is the queryable served?)")
            return
        ok = any(r.ok for r in replies)
        self.operator["clears_ok" if ok else "clears_refused"] += 1
        self.say(f"{cell.cell_id}: operator: clear-attention: {'ok' if ok else 'refused'} "
                 f"{'; '.join(r.detail for r in replies if r.detail)}")

    # -- deliveries

    def run_cell(self, cell: Cell) -> None:
        rng = np.random.default_rng([self.seed, cell.index])  # the same poses as `pickcell sim`
        faults = self.schedules[cell.index]
        t_prev = time.monotonic()
        try:
            for k in range(self.deliveries):
                if self._stopping.is_set():
                    return
                d = _Delivery(k, f"{cell.cell_id}-s{self.seed}-d{k + 1}", t_prev, fault=faults.get(k))
                self.deliveries_by_cell[cell.cell_id].append(d)
                done, started = threading.Event(), threading.Event()
                thread = None
                if d.fault is not None:
                    thread = threading.Thread(target=self.inject, args=(cell, d, d.fault, done, started),
                                              name=f"soak-fault-{d.delivery_id}", daemon=True)
                    thread.start()
                    if d.fault.at == "idle":  # it strikes before the drop (and may last into the delivery)
                        started.wait(60.0)
                d.result = self.sim.deliver_one(cell, k, rng)
                done.set()
                if thread is not None:
                    thread.join(60.0)
                    if thread.is_alive():
                        self.errors.append(f"{d.delivery_id}: the {d.fault.kind} injection did not end")
                d.t_end_s = t_prev = time.monotonic()
                if d.injected_s is not None:
                    self.recover(cell, d)
                self.poll_grasps(cell)
                self.sample_cell(cell, k + 1)
                self.sample_load()
                dead = self.dead_children(cell)
                if dead:  # died by itself (the soak restarts what it kills at once): nothing more to deliver to
                    self.errors.append(f"{cell.cell_id}: after {d.delivery_id}: {dead}; "
                                       f"{self.deliveries - k - 1} deliveries not made")
                    self.say(f"{cell.cell_id}: {dead}: stopping this cell's deliveries")
                    return
        except Exception as e:
            self.errors.append(f"{cell.cell_id}: the soak's delivery loop failed: {e}")
            log.exception("soak loop of %s", cell.cell_id)

    def run(self) -> None:
        threads = [threading.Thread(target=self.run_cell, args=(c,), name=f"soak-{c.cell_id}", daemon=True)
                   for c in self.sim.cells]
        for t in threads:
            t.start()
        for t in threads:
            while t.is_alive():
                t.join(0.5)

    # -- the end

    def write_samples(self, path: Path) -> None:
        """Every memory/fd sample, for a closer look at an agent that grows."""
        with contextlib.suppress(OSError), open(path, "w", encoding="utf-8") as f:
            f.write("agent,deliveries,pid,rss_mb,fds\n")
            for name, ss in sorted(self.samples.items()):
                for sm in ss:
                    f.write(f"{name},{sm.x},{sm.pid},{sm.rss_mb:.3f},{sm.fds}\n")

    def attribute(self) -> None:
        """A router restart hits every cell: the deliveries of the other cells in flight (or about
        to start: the idle gap belongs to the next delivery) during an outage are hit too."""
        for ds in self.deliveries_by_cell.values():
            for d in ds:
                if d.injected_s is None and any(t0 < d.t_end_s and t1 > d.t_begin_s for t0, t1 in self.router_outages):
                    d.fault = ScheduledFault(d.index, "router_restart", "idle", {})
                    d.injected_s = d.t_begin_s

    def journal(self, cell: Cell) -> list[tuple[str, str, str, str | None]]:
        path = cell.cfg.pick.journal_path
        try:
            with contextlib.closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True)) as db:
                return db.execute("SELECT delivery_id, job_id, state, reason FROM jobs ORDER BY seq").fetchall()
        except sqlite3.Error as e:
            self.errors.append(f"{cell.cell_id}: cannot read the journal {path}: {e}")
            return []

    def views(self) -> tuple[list[JobView], int, int]:
        jobs: list[JobView] = []
        lost = doubled = 0
        for cell in self.sim.cells:
            rows = self.journal(cell)
            by_id: dict[str, list[tuple]] = {}
            for r in rows:
                by_id.setdefault(r[0], []).append(r)
            sent = {d.delivery_id for d in self.deliveries_by_cell.get(cell.cell_id, [])}
            extra = [i for i in by_id if i not in sent]
            if extra:
                self.errors.append(f"{cell.cell_id}: journal rows for deliveries never sent: {extra[:5]}")
            if len(rows) != len(sent):
                log.warning("%s: %d journal rows for %d deliveries", cell.cell_id, len(rows), len(sent))
            for d in self.deliveries_by_cell.get(cell.cell_id, []):
                res = d.result
                hist = list(cell.tracker.history.get(d.delivery_id, [])) if cell.tracker else []
                terminal = tuple(dict.fromkeys(st.state.value for st in hist if st.state.terminal))
                job_ids = tuple(dict.fromkeys(st.job_id for st in hist))
                mine = by_id.get(d.delivery_id, [])
                if not mine:
                    lost += 1
                if len(mine) > 1 or len(job_ids) > 1:
                    doubled += 1
                reason = mine[-1][3] if mine and mine[-1][3] else (res.reason if res else "not delivered")
                story = None
                if res is not None and res.reason and "[controller: " in res.reason:
                    story = res.reason[res.reason.rindex("[controller: ") + 13:].rstrip("]")
                jobs.append(JobView(
                    cell.cell_id, d.delivery_id, res.status if res else "failed",
                    d.fault.kind if d.fault is not None and d.injected_s is not None else None, reason, terminal,
                    mine[-1][2] if mine else None, len(mine), job_ids, res.cycle_s if res else None,
                    None if d.fault is None or d.injected_s is None else d.fault.describe(), story))
        return jobs, lost, doubled


def summary(soak: Soak, jobs: list[JobView], lost: int, doubled: int, wall_s: float) -> dict[str, Any]:
    agents = {name: growth(s, soak.deliveries) for name, s in sorted(soak.samples.items())}
    for name, g in agents.items():
        g["in_verdict"] = not name.startswith(FIXTURES)
    grasped_twice = sum(1 for c in soak.grasps.values() for n in c.values() if n > 1)
    violations = judge(jobs, lost=lost, doubled=doubled, grasped_twice=grasped_twice, agents=agents,
                       errors=soak.errors)
    count = Counter(j.status for j in jobs)
    by_fault: dict[str, dict[str, int]] = {}
    for j in jobs:
        row = by_fault.setdefault(j.fault or "none", {"deliveries": 0, "loaded": 0, "failed": 0, "rejected": 0})
        row["deliveries"] += 1
        row[j.status if j.status in row else "failed"] += 1
    clean = by_fault.get("none", {"deliveries": 0, "loaded": 0})
    return {
        "deliveries": len(jobs), "loaded": count["loaded"], "failed": count["failed"], "rejected": count["rejected"],
        "lost": lost, "doubled": doubled, "grasped_twice": grasped_twice,
        "jobs": [{"delivery_id": j.delivery_id, "status": j.status, "fault": j.fault, "reason": j.reason,
                  "cell_id": j.cell_id, "fault_at": j.fault_at, "controller": j.controller,
                  "cycle_s": None if j.cycle_s is None else round(j.cycle_s, 3)} for j in jobs],
        "agents": agents,
        "wall_s": round(wall_s, 1),
        "holds": not violations, "violations": violations,
        "operator_clears": soak.operator["clears"],
        "operator": dict(soak.operator),
        "by_fault": by_fault,
        "clean_loaded_fraction": round(clean["loaded"] / clean["deliveries"], 4) if clean["deliveries"] else None,
        "skipped_faults": soak.skipped,
        "mock_events": {"total": dict(soak._event_seq), "max_between_polls": soak.max_events_between_polls},
        "seed": soak.seed, "cells": soak.n_cells, "fault_rate": soak.fault_rate,
        "load_avg_1min": {"mean": round(sum(soak.loads) / len(soak.loads), 2) if soak.loads else None,
                          "max": round(max(soak.loads), 2) if soak.loads else None},
        "thresholds": {"loaded_min_fraction": LOADED_MIN_FRACTION, "warmup_fraction": WARMUP_FRACTION,
                       "rss_slope_max_mb_per_100": RSS_SLOPE_MAX_MB_PER_100, "rss_min_samples": RSS_MIN_SAMPLES,
                       "fds_growth_max": FDS_GROWTH_MAX, "process_warmup_deliveries": PROCESS_WARMUP_DELIVERIES},
    }


def table(out: dict[str, Any]) -> str:
    rows = [f"{'fault':<18} {'deliveries':>10} {'loaded':>7} {'failed':>7} {'rejected':>8}"]
    for k, r in sorted(out["by_fault"].items(), key=lambda kv: (kv[0] == "none", kv[0])):
        rows.append(f"{k:<18} {r['deliveries']:>10} {r['loaded']:>7} {r['failed']:>7} {r['rejected']:>8}")
    rows.append("")
    rows.append(f"{'agent':<16} {'rss_start_mb':>12} {'rss_end_mb':>10} {'mb_per_100':>10} {'fds':>9} {'procs':>5}")
    for name, g in out["agents"].items():
        fds = "-" if g["fds_start"] is None else f"{g['fds_start']}->{g['fds_end']}"
        rows.append(f"{name:<16} {_f(g['rss_mb_start']):>12} {_f(g['rss_mb_end']):>10} "
                    f"{_f(g['rss_growth_mb_per_100']):>10} {fds:>9} {g['processes']:>5}"
                    + ("" if g["fds_judged"] else "  (not judged: too few samples of one process)")
                    + ("" if g["rss_judged"] or not g["fds_judged"] else f"  (RSS not judged: < {RSS_MIN_SAMPLES} samples)")
                    + ("" if g.get("in_verdict", True) else "  (test fixture: reported, not judged)"))
    rows.append("")
    rows.append(f"deliveries {out['deliveries']}: loaded {out['loaded']}, failed {out['failed']}, rejected "
                f"{out['rejected']}; lost {out['lost']}, doubled {out['doubled']}, grasped twice {out['grasped_twice']}; "
                f"operator clears {out['operator_clears']}; {out['wall_s']:.0f} s"
                + (f"; machine load {out['load_avg_1min']['mean']} (max {out['load_avg_1min']['max']})"
                   if out["load_avg_1min"]["mean"] is not None else ""))
    for j in out["jobs"]:
        if j["status"] != "loaded":
            rows.append(f"  {j['delivery_id']} {j['status']} [{j['fault'] or 'no fault'}]: {j['reason']}"
                        + (f" [controller: {j['controller']}]" if j.get("controller") else ""))
    rows.append("holds" if out["holds"] else "DOES NOT HOLD:\n  " + "\n  ".join(out["violations"]))
    return "\n".join(rows)


def _f(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def _is_driver(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return b"robot.driver" in f.read()
    except OSError:
        return False


def run_soak(config_path: Path | None, *, deliveries: int = 20, seed: int = 0, cells: int = 1,
             json_out: bool = False, workdir: Path | None = None, base_host: str = "127.0.0.1",
             fault_rate: float = DEFAULT_FAULT_RATE, kinds: tuple[str, ...] | None = None) -> int:
    """`pickcell soak`: exit 0 when the run holds, 1 when it does not (or was interrupted)."""
    soak = Soak(config_path, deliveries=deliveries, seed=seed, cells=cells, workdir=workdir, base_host=base_host,
                fault_rate=fault_rate, kinds=FAULT_KINDS if kinds is None else kinds)
    n_faults = sum(len(s) for s in soak.schedules.values())
    soak.say(f"{deliveries} deliveries x {cells} cell(s), seed {seed}: {n_faults} faults scheduled; "
             f"workdir {soak.workdir}")
    interrupted = False

    def on_signal(signum: int, _frame: Any) -> None:
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, on_signal)
    t0 = time.monotonic()
    try:
        soak.start()
        soak.run()
    except KeyboardInterrupt:
        interrupted = True
        print("pickcell soak: interrupted, stopping the cell", file=sys.stderr)
    finally:
        # Stopping takes a few seconds (each child SIGTERM, then SIGKILL): a second ^C must not cut it short.
        old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        try:
            with StopWatchdog(soak.sim.kill_children, STOP_WATCHDOG_S, "stopping the soak"):
                soak.stop()
        finally:
            signal.signal(signal.SIGTERM, old)
            signal.signal(signal.SIGINT, old_int)
    wall_s = time.monotonic() - t0
    soak.attribute()
    jobs, lost, doubled = soak.views()
    if interrupted:
        soak.errors.append("interrupted")
    out = summary(soak, jobs, lost, doubled, wall_s)
    soak.write_samples(soak.workdir / "samples.csv")
    print(table(out), flush=True)
    if json_out:
        print(json.dumps(out), flush=True)
    if out["holds"] and not soak.keep_workdir and os.environ.get("PICKCELL_SIM_KEEP") is None:
        shutil.rmtree(soak.workdir, ignore_errors=True)
    else:
        print(f"pickcell soak: logs and journals kept in {soak.workdir}", file=sys.stderr)
    return 0 if out["holds"] else 1
