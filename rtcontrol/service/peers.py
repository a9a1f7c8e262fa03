"""Who is on the other end of the control socket (SO_PEERCRED), and whether they may command motion."""

from __future__ import annotations

import os
import pwd
import socket
import struct
from dataclasses import dataclass

_PEERCRED = struct.Struct("3i")


@dataclass(frozen=True)
class Peer:
    pid: int
    uid: int
    gid: int


def peer_credentials(conn: socket.socket) -> Peer:
    """The connecting process as the kernel saw it at connect(), never what the request claims."""
    pid, uid, gid = _PEERCRED.unpack(conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size))
    return Peer(pid, uid, gid)


def may_command(peer: Peer, motion_gid: int | None, own_uid: int | None = None) -> bool:
    """Root, the daemon's own user, or a member (primary or supplementary) of the motion group."""
    own = os.getuid() if own_uid is None else own_uid
    if peer.uid == 0 or peer.uid == own:
        return True
    if motion_gid is None:
        return False
    if peer.gid == motion_gid:
        return True
    try:
        pw = pwd.getpwuid(peer.uid)
        return motion_gid in os.getgrouplist(pw.pw_name, pw.pw_gid)
    except KeyError:
        return False
