"""`pickcell sim --record DIR`: one `pickcell record` per cell, started before the agents.

Each records its cell to `DIR/<cell_id>.mcap` and keeps the failed-job snapshot ring buffer
(`[record] snapshot_s`), writing `<journal dir>/jobs/job-<id>.mcap` for every failed or rejected
job. The simulation waits for each recorder's liveliness token (declared once it is subscribed),
so the first frame and delivery are in the file.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from schemas import keys
from schemas.errors import PickcellError

READY_TIMEOUT_S = 30.0


def start_recorders(sim: Any) -> None:
    from agent.cell.sim import Child, _cli

    sim.record_dir.mkdir(parents=True, exist_ok=True)
    ready: set[str] = set()
    cond = threading.Condition()

    def on_token(key: str, alive: bool) -> None:
        with cond:
            (ready.add if alive else ready.discard)(key)
            cond.notify_all()

    handle = sim.bus.watch_liveliness(f"{keys.ROOT}/*/alive/record/**", on_token)
    try:
        for cell in sim.cells:
            out = sim.record_dir / f"{cell.cell_id}.mcap"
            cmd = [*_cli(), "record", "--config", str(cell.config_path), "--connect", sim.endpoints[0],
                   "--out", str(out), "--snapshot-s", str(cell.cfg.record.snapshot_s)]
            cell.recorder = Child(f"record {cell.cell_id}", cmd, cell.config_path.parent / "record.log")
        deadline = time.monotonic() + READY_TIMEOUT_S
        for cell in sim.cells:
            token = keys.alive_key(cell.cell_id, "record", "mcap")
            with cond:
                while token not in ready:
                    if not cell.recorder.alive() or time.monotonic() > deadline:
                        raise PickcellError(f"the recorder of {cell.cell_id} did not start: {cell.recorder.tail()}")
                    cond.wait(0.1)
    finally:
        handle.undeclare()
