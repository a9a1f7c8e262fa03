"""The control socket's protocol (docs/service.md): JSON-line requests validated, and the replies' shapes.

Requests: {"cmd": NAME, ...fields, "id": optional str or int}; anything else is refused with code
"invalid" before it can change anything. Replies: {"ok": true, "state": ...} or {"ok": false, "code":
CODE, "error": text, "state": ...}; the server echoes "cmd" and "id".
"""

from __future__ import annotations

import json
from typing import Any

from rtcontrol.control.supervisor import FaultKind, State
from rtcontrol.core.errors import RtControlError
from rtcontrol.runtime import ipc

MOTION_COMMANDS = frozenset({"arm", "start", "stop", "reset", "disarm"})
# Request schema: command -> {field: type}. Every request may also carry "id" (str or int), echoed.
SCHEMA: dict[str, dict[str, type]] = {
    "status": {},
    "arm": {},
    "start": {"experiment": str},
    "stop": {},
    "estop": {},
    "reset": {},
    "disarm": {},
}


class RequestError(RtControlError):
    """A request that is refused as such: `code` names why (invalid, unauthorized, refused, failed, config)."""

    def __init__(self, code: str, message: str) -> None:
        self.code = code
        super().__init__(message)


def parse_request(line: bytes) -> dict[str, Any]:
    """One JSON line -> a validated request dict; RequestError("invalid") for anything else."""
    try:
        req = json.loads(line)
    except (UnicodeDecodeError, ValueError) as exc:
        raise RequestError("invalid", f"not a JSON line: {exc}") from None
    if not isinstance(req, dict):
        raise RequestError("invalid", "a request is a JSON object like {\"cmd\": \"status\"}")
    cmd = req.get("cmd")
    if not isinstance(cmd, str):
        raise RequestError("invalid", "missing or non-string \"cmd\"")
    if cmd not in SCHEMA:
        raise RequestError("invalid", f"unknown command {cmd!r} (known: {', '.join(sorted(SCHEMA))})")
    fields = SCHEMA[cmd]
    if "id" in req and (isinstance(req["id"], bool) or not isinstance(req["id"], str | int)):
        raise RequestError("invalid", "\"id\" must be a string or an integer")
    for key in req:
        if key not in fields and key not in ("cmd", "id"):
            raise RequestError("invalid", f"{cmd}: unknown field {key!r}")
    for key, kind in fields.items():
        if key not in req:
            raise RequestError("invalid", f"{cmd}: missing field {key!r}")
        if not isinstance(req[key], kind) or isinstance(req[key], bool):
            raise RequestError("invalid", f"{cmd}: field {key!r} must be a {kind.__name__}")
    return req


def kind_name(kind: int) -> str:
    """A fault kind's name as replies and sd_notify show it (the number if the kind is unknown)."""
    return FaultKind(kind).name if kind in FaultKind._value2member_map_ else str(kind)


def ok(s: ipc.Snapshot, note: str | None = None) -> dict[str, Any]:
    """A success reply in the loop's state `s`."""
    reply: dict[str, Any] = {"ok": True, "state": State(int(s["state"])).name}
    if note:
        reply["note"] = note
    return reply


def fail(s: ipc.Snapshot, message: str, code: str = "failed") -> dict[str, Any]:
    """A failure reply in the loop's state `s`, naming the latched fault if there is one."""
    reply: dict[str, Any] = {"ok": False, "code": code, "error": message, "state": State(int(s["state"])).name}
    kind = int(s["active_kind"])
    if kind:
        reply["fault"] = kind_name(kind)
    return reply
