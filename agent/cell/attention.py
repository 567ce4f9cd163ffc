"""`pickcell clear-attention`: the operator's word that the arm is clear after the robot agent found
no safe retreat (RobotState `attention`); the agent takes jobs again.

Sends an `OperatorRequest` to the robot agent's `pickcell/{cell_id}/operator/clear-attention`
queryable and prints its `OperatorReply` as a JSON line on stdout. Exit 0 when cleared (or nothing
was set), 1 when the agent refused; no reply within the timeout is an error.
"""

from __future__ import annotations

import getpass

from schemas import keys
from schemas.base import now_ns
from schemas.errors import PickcellError
from schemas.operator import CLEAR_ATTENTION, OperatorReply, OperatorRequest


def run_clear_attention(config_path: object, *, connect: list[str], note: str | None, timeout_s: float,
                        tls_dir: object = None, identity: str | None = None) -> int:
    from schemas.config import load_config
    from schemas.tls import open_bus

    cfg = load_config(config_path)  # type: ignore[arg-type]
    if note is not None and len(note) > 200:
        raise PickcellError(f"--note is {len(note)} characters; at most 200")
    who = "".join(ch if ch.isalnum() or ch in "-_." else "-" for ch in (identity or getpass.getuser()))[:64] or "operator"
    req = OperatorRequest(cell_id=cfg.cell.id, stamp_ns=now_ns(), identity=who, note=note)
    key = keys.operator_key(cfg.cell.id, CLEAR_ATTENTION)
    with open_bus(cfg.zenoh, connect=connect, tls_dir=tls_dir, identity=identity) as bus:  # type: ignore[arg-type]
        replies = bus.query(key, OperatorReply, payload=req, timeout_s=timeout_s)
    if not replies:
        raise PickcellError(f"no robot agent answered on {key} within {timeout_s:.1f} s (is `pickcell robot` running "
                            "for this cell, and may this identity query it?)")
    print(replies[0].model_dump_json(), flush=True)  # noqa: T201 - the command's data output
    return 0 if replies[0].ok else 1
