"""`pickcell sim`: the whole cell with no hardware.

Per cell: a mock UR controller (`pickcell mock-ur` on its own 127.0.0.x; it also holds the
simulated world: parts, gripper, mill), the vision agent (`pickcell vision --source mock:HOST`,
the synthetic camera rendering that world from the camera's *true* pose `synthetic.T_table_camera`)
and the robot agent (`pickcell robot`, using the *configured* `handeye.T_base_camera`) — separate
processes that talk only over Zenoh, as clients of one router (embedded, or `--connect`). This
process plays the mobile robot: it drops each part at a random pose in `[sim]`'s delivery zone
(through the mock's control API), publishes the DeliveryEvent until the robot agent acknowledges
it (`agent.cell.amr.DeliveryTracker`), follows the job to its end, scores the pick against the world's
truth and, once the part is in the mill, takes it out again (the mill's operator).

stderr: a live progress line per job state change; stdout: the table of jobs, and with `--json`
a last line `{"deliveries", "loaded", "failed", "jobs": [{"delivery_id", "status", "pick_error_m",
"cycle_s"}, …]}`. Exit 0 when every delivery was loaded.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
import tomlkit

from schemas.bus import ZenohBus, zenoh_config_json
from schemas.cell import JobState, JobStatus
from schemas.config import CellConfig, parse_config, read_config_text
from schemas.errors import ConfigError, PickcellError
from schemas.procs import StopWatchdog, cli_command, free_port, port_open, stop_process
from schemas.resources import example_config

log = logging.getLogger(__name__)

DEFAULT_CONFIG = example_config()
STOP_WATCHDOG_S = 60.0  # a stop that takes longer has hung: every child is killed (schemas.procs.StopWatchdog)


@dataclass
class JobResult:
    cell_id: str
    delivery_id: str
    status: str
    pick_error_m: float | None = None
    cycle_s: float | None = None
    reason: str | None = None
    part_pose: list[float] = field(default_factory=list)
    tray_parts: int | None = None  # the bin cell: parts already lying in the tray at the drop


def _cli(python: str = sys.executable) -> list[str]:
    return cli_command(python)


class Child:
    """A child process with its stderr in a log file; stopped with SIGTERM, then SIGKILL."""

    def __init__(self, name: str, cmd: list[str], log_path: Path) -> None:
        self.name, self.cmd, self.log_path = name, cmd, log_path
        self._log: IO[bytes] = open(log_path, "ab")  # noqa: SIM115 - closed in stop()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=self._log, env=env)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def tail(self, n_chars: int = 800) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:].strip()
        except OSError:
            return ""

    def stop(self, timeout_s: float = 8.0) -> None:
        stop_process(self.proc, timeout_s)
        self._log.close()

    def respawn(self) -> Child:
        """Stop this process if it still runs, then start the same command again (same log file,
        appended): an agent restarted after a crash (the soak's SIGKILL faults)."""
        self.stop()
        return Child(self.name, self.cmd, self.log_path)


@dataclass
class Cell:
    index: int
    cell_id: str
    host: str
    config_path: Path
    cfg: CellConfig
    mock: Any = None
    vision: Child | None = None
    robot: Child | None = None
    tracker: Any = None
    results: list[JobResult] = field(default_factory=list)
    recorder: Child | None = None  # `pickcell record` of this cell (sim --record)


def _absolute_model_path(base: dict[str, Any], config_path: Path) -> None:
    """The cells' configs are written into the work folder: a model path relative to the config
    file given (`[detector] model` and `ends_model`, the learned detector's) must become absolute first."""
    det = base.get("detector")
    for key in ("model", "ends_model"):
        if isinstance(det, dict) and isinstance(det.get(key), str) and not Path(det[key]).is_absolute():
            det[key] = str((Path(config_path).resolve().parent / det[key]).resolve())


def cell_config_text(base: dict[str, Any], *, cell_id: str, host: str, endpoints: list[str],
                     journal_path: Path, vision_rate_hz: float | None, watchdog_hz: float | None = None) -> str:
    """The TOML of one simulated cell: the base config with its cell id, mock host and endpoints."""
    data = json.loads(json.dumps(base))  # deep copy of plain TOML data
    data.setdefault("cell", {})["id"] = cell_id
    data.setdefault("robot", {})["host"] = host
    data.setdefault("zenoh", {})["connect"] = list(endpoints)
    data.setdefault("pick", {})["journal_path"] = str(journal_path)
    vision = data.setdefault("vision", {})
    vision["source"] = f"mock:{host}"
    if vision_rate_hz is not None:
        vision["max_rate_hz"] = vision_rate_hz
        data.setdefault("synthetic", {})["rate_hz"] = vision_rate_hz
    data.setdefault("synthetic", {})["scene"] = []
    if watchdog_hz is not None:
        data["robot"]["watchdog_min_hz"] = watchdog_hz
    return tomlkit.dumps(data)


class Progress:
    """Live progress on stderr: one line per job state change, with a running tally."""

    def __init__(self, total: int, enabled: bool = True) -> None:
        self.total, self.enabled = total, enabled
        self.t0 = time.monotonic()
        self.lock = threading.Lock()
        self.done: dict[str, str] = {}

    def status(self, cell_id: str, st: JobStatus) -> None:
        if not self.enabled:
            return
        with self.lock:
            if st.state.terminal:
                self.done[f"{cell_id}/{st.delivery_id}"] = st.state.value
            loaded = sum(1 for v in self.done.values() if v == "loaded")
            extra = f" ({st.reason})" if st.reason else ""
            step = f" [{st.step}]" if getattr(st, "step", None) else ""
            print(f"[{time.monotonic() - self.t0:7.1f} s] {cell_id} {st.delivery_id}: {st.state.value}{step}{extra}"
                  f"   — {len(self.done)}/{self.total} done, {loaded} loaded", file=sys.stderr, flush=True)


class Simulation:
    def __init__(self, config_path: Path | None, *, deliveries: int, seed: int, cells: int,
                 connect: list[str], calibrate: bool = False, workdir: Path | None = None,
                 base_host: str = "127.0.0.1", progress: bool = True, preview_dir: Path | None = None,
                 record_dir: Path | None = None, operator: str | None = None) -> None:
        if deliveries < 0:
            raise ConfigError(f"--deliveries must be >= 0, got {deliveries}")
        if not 1 <= cells <= 200:
            raise ConfigError(f"--cells must be between 1 and 200, got {cells}")
        path = Path(config_path) if config_path else DEFAULT_CONFIG
        try:
            self.base = tomllib.loads(read_config_text(path))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config {path} is not valid TOML: {e}") from None
        _absolute_model_path(self.base, path)
        self.cfg0 = parse_config(self.base, str(path))
        if not self.cfg0.objects:
            raise ConfigError(f"config {path}: [[objects]] is empty: the simulation needs a part to deliver")
        octets = base_host.split(".")
        if len(octets) != 4 or octets[0] != "127":
            raise ConfigError(f"--base-host must be a loopback address 127.x.y.z, got {base_host!r}")
        self.base_octets = [int(o) for o in octets]
        self.deliveries, self.seed, self.n_cells = deliveries, seed, cells
        self.connect, self.calibrate = list(connect), calibrate
        self.own_workdir = workdir is None
        self.workdir = Path(workdir) if workdir else Path(tempfile.mkdtemp(prefix="pickcell-sim-"))
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.preview_dir = preview_dir
        self.record_dir = Path(record_dir) if record_dir is not None else None  # `--record DIR`: DIR/<cell_id>.mcap
        if operator is not None and cells != 1:
            raise ConfigError("--operator shows one cell: use it with --cells 1")
        self.operator_listen = operator  # HOST:PORT of the operator view beside the cell, or None
        self.operator: Child | None = None
        self.operator_url: str | None = None
        self.operator_token: str | None = None
        self.router: Child | None = None
        self.cells: list[Cell] = []
        self.bus: ZenohBus | None = None
        self.progress = Progress(deliveries * cells, progress)
        self.label = self.cfg0.sim.label or self.cfg0.objects[0].name
        try:
            self.spec = self.cfg0.object(self.label)
        except KeyError:
            raise ConfigError(f"sim.label: {self.label!r} is not among the configured objects") from None
        self.tray = None
        if self.cfg0.detector.kind == "learned":  # the bin cell: deliveries into a tray of other parts
            from agent.cell.tray import Tray

            self.tray = Tray(self.cfg0, self.label)

    # ------------------------------------------------------------------ processes

    def _host(self, i: int) -> str:
        a, b, c, d = self.base_octets
        n = d + i
        return f"{a}.{b}.{c + n // 256}.{n % 256}"

    def start(self) -> None:
        from robot.mock_ur.launcher import MockUR

        if self.connect:
            endpoints = self.connect
        else:
            endpoints = [f"tcp/127.0.0.1:{free_port()}"]
        self.endpoints = endpoints
        if not self.connect:
            self.start_router()
        # More cells than cores: fewer frames per second per camera keeps the machine responsive,
        # and a slower controller watchdog tolerates the scheduling delays of an oversubscribed
        # machine (K cells are 4K processes here; on a cell PC each agent has its own cores).
        rate = None if self.n_cells == 1 else max(5.0, min(self.cfg0.vision.max_rate_hz, 40.0 / self.n_cells))
        watchdog_hz = None if self.n_cells == 1 else max(1.0, min(self.cfg0.robot.watchdog_min_hz, 8.0 / self.n_cells))
        for i in range(self.n_cells):
            cell_id = self.cfg0.cell.id if self.n_cells == 1 else f"{self.cfg0.cell.id}-{i + 1}"
            host = self._host(i)
            cdir = self.workdir / cell_id
            cdir.mkdir(exist_ok=True)
            text = cell_config_text(self.base, cell_id=cell_id, host=host, endpoints=endpoints,
                                    journal_path=cdir / "jobs.sqlite3", vision_rate_hz=rate,
                                    watchdog_hz=watchdog_hz)
            cpath = cdir / "cell.toml"
            cpath.write_text(text, encoding="utf-8")
            cell = Cell(i, cell_id, host, cpath, parse_config(tomllib.loads(text), str(cpath)))
            self.cells.append(cell)
            cell.mock = MockUR(host, config_path=cpath)
            cell.mock.start()
        self.bus = ZenohBus(zenoh_config_json(connect=endpoints))
        from agent.cell.amr import DeliveryTracker

        if self.record_dir is not None:
            from agent.record.sim_record import start_recorders

            start_recorders(self)
        for cell in self.cells:
            cdir = cell.config_path.parent
            vcmd = [*_cli(), "vision", "--config", str(cell.config_path), "--connect", self.endpoints[0]]
            if self.preview_dir is not None:
                vcmd += ["--preview-dir", str(self.preview_dir / cell.cell_id)]
            cell.vision = Child(f"vision {cell.cell_id}", vcmd, cdir / "vision.log")
            if self.calibrate:
                self._calibrate(cell)
            cell.robot = Child(f"robot {cell.cell_id}", [*_cli(), "robot", "--config", str(cell.config_path),
                                                         "--connect", self.endpoints[0]], cdir / "robot.log")
            cell.tracker = DeliveryTracker(self.bus, cell.cell_id,
                                           on_status=lambda st, c=cell.cell_id: self.progress.status(c, st))
        if self.operator_listen is not None:
            self.start_operator(self.cells[0])

    def start_operator(self, cell: Cell, timeout_s: float = 30.0) -> None:
        """`pickcell operator` beside the cell (its token in the workdir), once it serves."""
        import secrets

        from agent.operator.server import parse_listen

        host, port = parse_listen(self.operator_listen or "")
        if port_open(host, port):
            raise ConfigError(f"--operator {self.operator_listen}: something already listens there")
        token_file = self.workdir / "operator.token"
        self.operator_token = secrets.token_urlsafe(24)
        token_file.touch(mode=0o600)
        token_file.write_text(self.operator_token + "\n")
        self.operator = Child("operator", [*_cli(), "operator", "--config", str(cell.config_path), "--connect",
                                           self.endpoints[0], "--listen", f"{host}:{port}", "--token-file",
                                           str(token_file)], self.workdir / "operator.log")
        deadline = time.monotonic() + timeout_s
        while not port_open(host, port):
            if not self.operator.alive() or time.monotonic() > deadline:
                raise PickcellError(f"the operator view did not start: {self.operator.tail()}")
            time.sleep(0.05)
        self.operator_url = f"http://{host}:{port}/"

    def start_router(self, timeout_s: float = 15.0) -> None:
        """Start the embedded router on `self.endpoints[0]` (again, after `stop_router`) and wait for its port."""
        port = int(self.endpoints[0].rsplit(":", 1)[1])
        self.router = Child("router", [*_cli(), "router", "--listen", self.endpoints[0]], self.workdir / "router.log")
        deadline = time.monotonic() + timeout_s
        while not port_open("127.0.0.1", port):
            if not self.router.alive() or time.monotonic() > deadline:
                raise PickcellError(f"the embedded router did not start: {self.router.tail()}")
            time.sleep(0.05)

    def stop_router(self) -> None:
        """Stop the embedded router (SIGTERM): every client loses its link until `start_router`."""
        if self.router is not None:
            self.router.stop()

    def _calibrate(self, cell: Cell) -> None:
        """Hand the gripper a calibration target (a part of the delivered kind, its top face at the
        TCP) and run `pickcell calibrate handeye` on this cell: the arm shows it to the camera at a
        grid of poses, and the fitted `T_base_camera` is written into the cell's config."""
        from schemas import frames as F

        # At the grasp point of the configured TCP (the controller's own TCP offset may not be
        # set yet): the target hangs from the flange, wherever the TCP offset is set later.
        flange = F.pose_to_T(cell.mock.control.world()["flange_pose"])
        tcp = flange @ F.pose_to_T(cell.cfg.robot.tcp_offset_pose)
        yaw = math.atan2(tcp[1, 0], tcp[0, 0])
        target_id = f"calibration-target-{cell.cell_id}"
        close_bit = cell.cfg.gripper.close_output_bit
        cell.mock.control.place_part(target_id, self.label, [*tcp[:3, 3], 0.0, 0.0, yaw], width_m=self.spec.width_m,
                                     depth_m=self.spec.height_m, thickness_m=self.spec.thickness_m,
                                     location="gripper")
        try:
            r = subprocess.run([*_cli(), "calibrate", "handeye", "--config", str(cell.config_path), "--connect",
                                self.endpoints[0]], capture_output=True, text=True, timeout=600)
        finally:
            with contextlib.suppress(PickcellError):
                cell.mock.control.remove_part(target_id)
                cell.mock.control.set_output(close_bit, False)
        (cell.config_path.parent / "calibrate.log").write_text(r.stdout + r.stderr)
        if r.returncode != 0:
            raise PickcellError(f"hand-eye calibration of {cell.cell_id} failed: "
                                f"{(r.stdout + r.stderr).strip()[-600:]}")
        cell.cfg = parse_config(tomllib.loads(cell.config_path.read_text()), str(cell.config_path))
        last = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else ""
        print(f"{cell.cell_id}: hand-eye calibration: {last}", file=sys.stderr, flush=True)

    def kill_children(self) -> None:
        """SIGKILL every process this simulation started (the StopWatchdog's last resort): signals
        only, no Zenoh and no locks, so it works whatever a hung stop holds."""
        procs = [self.router.proc if self.router is not None else None,
                 self.operator.proc if self.operator is not None else None]
        for cell in self.cells:
            procs += [cell.robot.proc if cell.robot is not None else None,
                      cell.vision.proc if cell.vision is not None else None,
                      getattr(cell.mock, "proc", None),
                      cell.recorder.proc if cell.recorder is not None else None]
        for p in procs:
            if p is not None and p.poll() is None:
                with contextlib.suppress(OSError):
                    p.send_signal(signal.SIGKILL)

    def stop(self) -> None:
        if self.operator is not None:
            self.operator.stop()
        # Robot agents first: their RTDE control clients must disconnect before the mocks go
        # (a 1.6.5 control client whose link dies may crash in its reconnect loop).
        for cell in self.cells:
            if cell.tracker is not None:
                cell.tracker.close()
        for cell in self.cells:
            if cell.robot is not None:
                cell.robot.stop()
        for cell in self.cells:
            if cell.vision is not None:
                cell.vision.stop()
        for cell in self.cells:
            if cell.recorder is not None:  # after the agents: their last words are in the file
                cell.recorder.stop(timeout_s=20.0)
        for cell in self.cells:
            if cell.mock is not None:
                cell.mock.stop()
        if self.bus is not None:
            self.bus.close()
        if self.router is not None:
            self.router.stop()
        if self.own_workdir and os.environ.get("PICKCELL_SIM_KEEP") is None:
            shutil.rmtree(self.workdir, ignore_errors=True)

    # ------------------------------------------------------------------ deliveries

    def random_pose(self, rng: np.random.Generator) -> list[float]:
        s = self.cfg0.sim
        x = float(rng.uniform(s.delivery_zone_min_m[0], s.delivery_zone_max_m[0]))
        y = float(rng.uniform(s.delivery_zone_min_m[1], s.delivery_zone_max_m[1]))
        yaw = float(rng.uniform(-math.pi, math.pi))
        return [x, y, self.cfg0.mock.table_z_m + self.spec.thickness_m, 0.0, 0.0, yaw]

    def conclude(self, cell: Cell, res: JobResult, part_id: str, pose: list[float], t0_s: float) -> None:
        """Wait for the delivery's job to end and fill `res`: state, reason (with the controller's
        story of a failure), cycle time since `t0_s` and the pick error."""
        s = self.cfg0.sim
        st = cell.tracker.wait_terminal(res.delivery_id, s.job_timeout_s)
        res.cycle_s = time.monotonic() - t0_s
        if st is None or not st.state.terminal:
            res.status, res.reason = "failed", f"no end state within {s.job_timeout_s} s"
        else:
            res.status, res.reason = st.state.value, st.reason
        res.pick_error_m = self._score(cell, part_id, pose, t0_s)
        if res.status != JobState.LOADED.value:
            res.reason = (res.reason or "") + self._controller_story(cell, t0_s)

    def _score(self, cell: Cell, part_id: str, pose: list[float], since_s: float) -> float | None:
        """Distance between the TCP at grasp (the gripper closing on this part) and its true grasp point."""
        grasp = np.array(pose[:3]) - np.array([0.0, 0.0, cell.cfg.pick.grasp_depth_m])
        for ev in cell.mock.control.events(since=since_s, types=["gripper"]):
            if ev.get("state") == "closed" and ev.get("part_id") == part_id:
                return float(np.linalg.norm(np.array(ev["tcp_pose"][:3]) - grasp))
        return None

    def _controller_story(self, cell: Cell, since_s: float) -> str:
        """What the controller itself said about a failed job (protective stops, script ends)."""
        try:
            evs = cell.mock.control.events(since=since_s, types=["protective_stop", "program", "estop", "watchdog"])
        except PickcellError:
            return ""
        notes = [f"{e['type']}: {e.get('reason') or e.get('state') or ''}".strip() for e in evs
                 if e["type"] != "program" or e.get("state") == "stopped"]
        return f" [controller: {'; '.join(notes[:3])}]" if notes else ""

    def _check_alive(self, cell: Cell) -> None:
        for child in (cell.vision, cell.robot):
            if child is not None and not child.alive():
                raise PickcellError(f"{child.name} exited with code {child.proc.returncode}: {child.tail()}")

    def deliver_one(self, cell: Cell, k: int, rng: np.random.Generator) -> JobResult:
        """Drop part k at a random pose, deliver it, follow the job to its end, score it."""
        s = self.cfg0.sim
        delivery_id = f"{cell.cell_id}-s{self.seed}-d{k + 1}"
        part_id = f"part-{delivery_id}"
        try:
            layout = self.tray.layout(rng) if self.tray is not None else None
        except PickcellError as e:  # no room for a free grasp in the tray: nothing was placed
            res = JobResult(cell.cell_id, delivery_id, "failed", reason=str(e))
            cell.results.append(res)
            return res
        pose = layout.delivered.pose if layout is not None else self.random_pose(rng)
        res = JobResult(cell.cell_id, delivery_id, "failed", part_pose=pose)
        cell.results.append(res)
        tray_ids: list[str] = []
        try:
            self._check_alive(cell)
            if layout is not None:
                self._lay_tray(cell, part_id, layout, tray_ids)
                res.tray_parts = len(tray_ids)
            t_drop = time.monotonic()
            if layout is not None:
                w, d, h = layout.delivered.size_m
                cell.mock.control.place_part(part_id, self.label, pose, width_m=w, depth_m=d, thickness_m=h,
                                             look=layout.delivered.look)
            else:
                cell.mock.control.place_part(part_id, self.label, pose, width_m=self.spec.width_m,
                                             depth_m=self.spec.height_m, thickness_m=self.spec.thickness_m)
            cell.tracker.deliver(delivery_id, label=self.label, timeout_s=s.ack_timeout_s)
            self.conclude(cell, res, part_id, pose, t_drop)
        except PickcellError as e:
            res.reason = str(e)
            log.error("%s %s: %s", cell.cell_id, delivery_id, e)
        finally:
            self._clear_part(cell, part_id)
            for tid in tray_ids:
                self._clear_part(cell, tid)
        return res

    def _lay_tray(self, cell: Cell, part_id: str, layout: Any, placed: list[str]) -> None:
        """The parts already lying in the tray before the drop (the bin cell); each id goes into
        `placed` as soon as it is in the world (cleared after the delivery, whatever happens)."""
        for j, p in enumerate(layout.clutter):
            tid = f"{part_id}-tray{j + 1}"
            w, d, h = p.size_m
            cell.mock.control.place_part(tid, p.label, p.pose, width_m=w, depth_m=d, thickness_m=h, look=p.look)
            placed.append(tid)

    def run_cell(self, cell: Cell) -> None:
        rng = np.random.default_rng([self.seed, cell.index])
        for k in range(self.deliveries):
            res = self.deliver_one(cell, k, rng)
            if res.status != JobState.LOADED.value and not all(c.alive() for c in (cell.vision, cell.robot) if c):
                break

    def _clear_part(self, cell: Cell, part_id: str) -> None:
        """The mill's operator takes the part out of the vise (or clears the table, or the gripper,
        after a failed job), so that the next delivery starts from a clean cell."""
        with contextlib.suppress(PickcellError):  # already gone, or never placed
            cell.mock.control.remove_part(part_id)

    def run(self) -> list[JobResult]:
        threads = [threading.Thread(target=self.run_cell, args=(c,), name=f"sim-{c.cell_id}", daemon=True)
                   for c in self.cells]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return [r for c in self.cells for r in c.results]


def summary(results: list[JobResult], deliveries_total: int) -> dict[str, Any]:
    loaded = sum(1 for r in results if r.status == "loaded")
    return {
        "deliveries": deliveries_total,
        "loaded": loaded,
        "failed": deliveries_total - loaded,
        "jobs": [{"delivery_id": r.delivery_id, "status": r.status,
                  "pick_error_m": None if r.pick_error_m is None else round(r.pick_error_m, 6),
                  "cycle_s": None if r.cycle_s is None else round(r.cycle_s, 3),
                  "cell_id": r.cell_id, "reason": r.reason,
                  **({} if r.tray_parts is None else {"tray_parts": r.tray_parts})} for r in results],
    }


def table(results: list[JobResult]) -> str:
    rows = [f"{'cell':<10} {'delivery':<22} {'status':<9} {'pick_err_mm':>11} {'cycle_s':>8}  reason"]
    for r in results:
        err = "-" if r.pick_error_m is None else f"{r.pick_error_m * 1000:.2f}"
        cyc = "-" if r.cycle_s is None else f"{r.cycle_s:.1f}"
        rows.append(f"{r.cell_id:<10} {r.delivery_id:<22} {r.status:<9} {err:>11} {cyc:>8}  {r.reason or ''}")
    errs = [r.pick_error_m for r in results if r.pick_error_m is not None]
    cycles = [r.cycle_s for r in results if r.status == "loaded" and r.cycle_s is not None]
    loaded = sum(1 for r in results if r.status == "loaded")
    rows.append(f"loaded {loaded}/{len(results)}"
                + (f"; pick error mean {np.mean(errs) * 1000:.2f} mm, max {np.max(errs) * 1000:.2f} mm" if errs else "")
                + (f"; cycle mean {np.mean(cycles):.1f} s" if cycles else ""))
    return "\n".join(rows)


def _simulation_class(amr: str | None, mqtt: str | None) -> Any:
    """`Simulation`, or with `--amr vda5050` the one whose parts a simulated VDA 5050 vehicle delivers."""
    if amr is None:
        if mqtt is not None:
            raise ConfigError("--mqtt needs --amr vda5050")
        return Simulation
    from agent.vda5050.sim import vda5050_simulation

    return vda5050_simulation(amr, mqtt)


def run_sim(config_path: Path | None, *, deliveries: int = 3, seed: int = 0, cells: int = 1,
            connect: list[str] | None = None, json_out: bool = False, calibrate: bool = False,
            workdir: Path | None = None, base_host: str = "127.0.0.1", preview_dir: Path | None = None,
            amr: str | None = None, mqtt: str | None = None, record_dir: Path | None = None,
            operator: str | None = None, linger_s: float = 0.0) -> int:
    if linger_s < 0:
        raise ConfigError(f"--linger-s must be >= 0, got {linger_s}")
    sim = _simulation_class(amr, mqtt)(config_path, deliveries=deliveries, seed=seed, cells=cells, connect=connect or [],
                                       calibrate=calibrate, workdir=workdir, base_host=base_host,
                                       preview_dir=preview_dir, record_dir=record_dir, operator=operator)
    stop_requested = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop_requested.set()
        raise KeyboardInterrupt

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM,)}
    try:
        sim.start()
        if sim.operator_url:
            print(f"operator view: {sim.operator_url}", flush=True)  # first: a person (or a test) opens it now
            print(f"operator view token (for the actions): {sim.operator_token}", file=sys.stderr, flush=True)
        results = sim.run()
        if linger_s > 0:
            print(f"pickcell sim: all deliveries done; the cell stays up {linger_s:g} s (--linger-s)",
                  file=sys.stderr, flush=True)
            time.sleep(linger_s)  # the cell and the view stay up for a person to look; ^C ends it
    except KeyboardInterrupt:
        print("pickcell sim: interrupted, stopping the cell", file=sys.stderr)
        results = [r for c in sim.cells for r in c.results]
    finally:
        with StopWatchdog(sim.kill_children, STOP_WATCHDOG_S, "stopping the simulation"):
            sim.stop()
        for s, h in old.items():
            signal.signal(s, h)
    out = summary(results, deliveries * cells)
    print(table(results), flush=True)
    if json_out:
        print(json.dumps(out), flush=True)
    return 0 if out["loaded"] == out["deliveries"] and not stop_requested.is_set() else 1
