"""Hot-path figures of the e-stop board driver (drivers.estop) for `rtcontrol bench --json`."""

from __future__ import annotations

import os
import time
import tty

from drivers.estop import MSG_STATUS, ST_RELAY_CLOSED, STATUS, EStopBoard, EStopConfig
from drivers.serialframe import encode_frame


def bench() -> dict[str, float]:
    """Hot-path figures (median µs over 2000 calls): idle poll, and poll that parses one STATUS and acks it.

    Runs the driver on a private pty pair (the board side written directly), so the figures include
    the real syscalls.
    """
    master, slave = os.openpty()
    tty.setraw(slave)
    board = EStopBoard(EStopConfig(port=os.ttyname(slave), heartbeat_timeout_ms=1e9))
    try:
        board.poll(0)
        frame = encode_frame(MSG_STATUS, 0, STATUS.pack(ST_RELAY_CLOSED, 0, 0, 0))
        idle, busy = [], []
        for i in range(2000):
            t0 = time.perf_counter_ns()
            board.poll(i)
            idle.append(time.perf_counter_ns() - t0)
            os.write(master, frame)
            deadline = time.monotonic() + 1.0
            while board.port._poller.poll(0) == [] and time.monotonic() < deadline:
                pass  # the pty delivers asynchronously; time only the poll that finds the frame
            t0 = time.perf_counter_ns()
            board.poll(i)
            busy.append(time.perf_counter_ns() - t0)
            os.read(master, 4096)  # drain our acks
    finally:
        board.close()
        os.close(master)
        os.close(slave)
    idle.sort()
    busy.sort()
    return {"estop_poll_idle_us": idle[len(idle) // 2] / 1000, "estop_poll_status_us": busy[len(busy) // 2] / 1000}
