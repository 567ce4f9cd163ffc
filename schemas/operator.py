"""Operator actions: typed request and reply of the queryables on `pickcell/{cell_id}/operator/{action}`.

The robot agent serves them; a caller (an operator tool, the soak's simulated operator) sends an
`OperatorRequest` as the query payload and gets one `OperatorReply`.
"""

from __future__ import annotations

from pydantic import Field

from schemas.base import KeyChunk, Message

CLEAR_ATTENTION = "clear-attention"  # the operator vouches the arm is clear: the agent takes jobs again


class OperatorRequest(Message):
    identity: KeyChunk = "operator"  # who asks (logged with the action)
    note: str | None = Field(default=None, max_length=200)


class OperatorReply(Message):
    action: KeyChunk
    ok: bool
    detail: str = ""
