"""Where the floor goes: the system calls of one floor cycle, from Python, from C, and the floor itself.

    .venv/bin/python bench/cycle_syscall_floor.py [--cycles 3000] [--block 200] [--trace 200] [--json]

1. Trace (strace -f, this script re-run as a child): the bench's floor (rtcontrol.lab.loop_bench: Fig 9
   in lockstep against the embedded simulator, law, FK and supervisor checks free), marker writes to fd -1
   around every part of the cycle and around the simulator's own work. Per traced cycle: the controller
   thread's system calls in order, each labelled with its part (sync, tpdo, ft, estop, rpdo, record,
   other), the simulator's left out, the fds named by role (can<b>.rx / can<b>.tx / ft / estop).
2. Replay, in this process: a second session (the same kind of buses, sockets and pty; its simulator
   answers as in the floor, untimed) runs the traced cycles' system calls with no logic at all:
   (i) from Python, as generated straight-line code (bound methods, preallocated buffers); (ii) from C
   (a few lines compiled with `cc` into a temp dir, loaded with ctypes; skipped without a compiler),
   timed inside C per part. (iii) The bench's floor runs in a third session, blocks of cycles
   interleaved with (i) and (ii) so all three see the same host.
3. Prints per part: calls a cycle, C (the system calls' own cost), Python (+ its per-call overhead),
   the floor (+ the logic on top), p50 in us; the host's calibration and a reference workload beside.

Benchmark only (prints figures): nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import os
import re
import select
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from rtcontrol.core.paths import CONFIG_DIR  # noqa: E402
from rtcontrol.lab import bench as lab_bench  # noqa: E402
from rtcontrol.lab import loop_bench as lb  # noqa: E402

PARTS = ("sync", "tpdo", "ft", "estop", "rpdo", "record", "other")
_pc = time.perf_counter_ns


# --- 1. the trace ---------------------------------------------------------------------------------------
def _mark(tag: bytes) -> None:
    """A write to fd -1: one failed system call that names a point of the cycle in strace's output."""
    with contextlib.suppress(OSError):
        os.write(-1, tag)


def _roles(loop) -> dict[int, str]:  # noqa: ANN001
    """fd -> role for the controller's cyclic fds of this session."""
    roles: dict[int, str] = {}
    drives = loop.dev.drives.inner
    for b, ep in enumerate(drives.endpoints):
        roles[ep.rx.fileno()] = f"can{b}.rx"
        tx = getattr(ep.send, "__self__", None)
        if isinstance(tx, socket.socket):
            roles[tx.fileno()] = f"can{b}.tx"
    roles[loop.dev.ft._sock.fileno()] = "ft"
    estop = loop.dev.estop
    if estop is not None and estop.port._fd >= 0:
        roles[estop.port._fd] = "estop"
    return roles


def _part(name: str, method: Callable) -> Callable:
    start, end = b"@P" + name.encode(), b"@p"

    def call(*a, **k):  # noqa: ANN002, ANN003, ANN202
        _mark(start)
        try:
            return method(*a, **k)
        finally:
            _mark(end)
    return call


def _install_markers(loop) -> None:  # noqa: ANN001
    """Part markers on the cycle's calls, foreign markers (@B..@E) around the simulator's work."""
    w = loop.dev.drives
    inner, sim = w.inner, w.simulator
    inner_sync, inner_write = _part("sync", inner.send_sync), _part("rpdo", inner.write)

    # the two methods of EmbeddedSimDrives (rtcontrol.runs.sim.devices), re-made with the markers
    def sync2() -> None:
        inner_sync()
        _mark(b"@B")
        t0 = _pc()
        sim.after_sync()
        if w._lockstep and sim.ft_sent and not w._ft.wait(30.0):
            raise RuntimeError("no F/T datagram")
        w._foreign.ns = _pc() - t0
        _mark(b"@E")

    def write2(volts) -> None:  # noqa: ANN001
        inner_write(volts)
        _mark(b"@B")
        t0 = _pc()
        sim.after_write()
        w._foreign.ns += _pc() - t0
        _mark(b"@E")

    w.send_sync = sync2
    w.write = write2
    w.collect = _part("tpdo", w.collect)
    loop.dev.ft.read = _part("ft", loop.dev.ft.read)
    if loop.dev.estop is not None:
        loop.dev.estop.poll = _part("estop", loop.dev.estop.poll)
    loop._record = _part("record", loop._record)


def trace_child(out: Path, cycles: int) -> None:
    """Run under strace: the floor, marked; writes the role map to `out`."""
    with lb.running_loop(cycles + 1000, CONFIG_DIR) as loop:
        for _ in range(200):
            loop.step()
        lb.make_floor(loop)
        _install_markers(loop)
        for _ in range(100):
            loop.step()
        for _ in range(cycles):
            _mark(b"@C")
            loop.step()
            _mark(b"@Z")
        out.write_text(json.dumps({str(k): v for k, v in _roles(loop).items()}))


_LINE = re.compile(r"^(\d+)\s+(\w+)\((.*)\)\s+=\s+(-?\d+|\?)\s*(\S*)")
_UNFINISHED = re.compile(r"^(\d+)\s+(\w+)\((.*) <unfinished \.\.\.>$")
_RESUMED = re.compile(r"^(\d+)\s+<\.\.\. (\w+) resumed>(.*)\)\s+=\s+(-?\d+|\?)\s*(\S*)")
_MARKER = re.compile(r'^-1, "((?:\\x[0-9a-f]{2})+)"')


def _hexbytes(s: str) -> bytes:
    m = re.search(r'"((?:\\x[0-9a-f]{2})+)"', s)
    return bytes.fromhex(m.group(1).replace("\\x", "")) if m else b""


def _parse(lines: Iterator[str], main_pid: int, roles: dict[int, str]) -> list[list[tuple]]:
    """Per traced cycle: [(part, op, role(s), arg, ret)] of the controller thread, the simulator's left out."""
    cycles: list[list[tuple]] = []
    cur: list[tuple] | None = None
    part, foreign = "other", False
    pending: dict[int, tuple[str, str]] = {}
    for raw in lines:
        line = raw.rstrip("\n")
        if main_pid < 0 and line[:1].isdigit():
            main_pid = int(line.split()[0])  # the traced program's first line: its main thread
        m = _LINE.match(line)
        if m:
            pid, name, args, ret, err = int(m[1]), m[2], m[3], m[4], m[5]
        else:
            u = _UNFINISHED.match(line)
            if u:
                pending[int(u[1])] = (u[2], u[3])
                continue
            r = _RESUMED.match(line)
            if not r or int(r[1]) not in pending:
                continue
            pid = int(r[1])
            name, args = pending.pop(pid)
            args, ret, err = args + r[3], r[4], r[5]
        if pid != main_pid:
            continue
        mk = _MARKER.match(args) if name == "write" else None
        if mk:
            tag = bytes.fromhex(mk[1].replace("\\x", "")).decode("ascii", "replace")
            if tag == "@C":
                cur, part, foreign = [], "other", False
            elif tag == "@Z" and cur is not None:
                cycles.append(cur)
                cur = None
            elif tag == "@B":
                foreign = True
            elif tag == "@E":
                foreign = False
            elif tag.startswith("@P"):
                part = tag[2:]
            elif tag == "@p":
                part = "other"
            continue
        if cur is None or foreign:
            continue
        ret_v = int(ret) if ret != "?" else 0
        if name == "poll":
            fds = tuple(roles.get(int(f), f"fd{f}") for f in re.findall(r"fd=(\d+)", args.split("]")[0]))
            cur.append((part, "poll", fds, 0, ret_v))
            continue
        fd_m = re.match(r"(-?\d+)", args)
        fd = int(fd_m[1]) if fd_m else -1
        role = roles.get(fd, f"fd{fd}")
        if name in ("sendto", "send", "write") and role.startswith("can"):
            data = _hexbytes(args)
            cur.append((part, "send", role, int.from_bytes(data[:4], "little") if len(data) >= 4 else -1,
                        ret_v))
        elif name in ("recvfrom", "recv"):
            size = int(re.split(r",\s*", args)[2]) if args.count(",") >= 2 else 16
            flags = re.split(r",\s*", args)[3] if args.count(",") >= 3 else "0"
            cur.append((part, "recv", role, (size, "MSG_DONTWAIT" in flags), ret_v if err != "EAGAIN" else -11))
        elif name == "read":
            size = int(re.split(r",\s*", args)[-1])
            cur.append((part, "read", role, size, ret_v))
        else:
            cur.append((part, name, role, args[:40], ret_v))
    return cycles


def take_trace(cycles: int) -> tuple[list[list[tuple]], dict[str, str]]:
    exe = shutil.which("strace")
    if exe is None:
        raise SystemExit("strace not found (apt-get install strace): the call sequence is taken from it")
    with tempfile.TemporaryDirectory() as tmp:
        out, log = Path(tmp) / "roles.json", Path(tmp) / "strace.txt"
        proc = subprocess.Popen([exe, "-f", "-qq", "-s", "16", "-xx", "-o", str(log), sys.executable,
                                 str(Path(__file__).resolve()), "--trace-child", str(out), str(cycles)],
                                cwd=tmp)
        if proc.wait() != 0:
            raise SystemExit(f"the traced floor run failed (exit {proc.returncode})")
        roles = {int(k): v for k, v in json.loads(out.read_text()).items()}
        with log.open() as f:
            seq = _parse(f, -1, roles)
    return seq, {str(k): v for k, v in roles.items()}


def call_counts(seq: list[list[tuple]]) -> dict[str, dict[str, float]]:
    """Per part: system calls a cycle, by kind (mean over the traced cycles)."""
    out: dict[str, dict[str, float]] = {p: {} for p in PARTS}
    for cyc in seq:
        for part, op, *_ in cyc:
            d = out.setdefault(part, {})
            d[op] = d.get(op, 0) + 1
    n = max(1, len(seq))
    return {p: {k: v / n for k, v in d.items()} for p, d in out.items()}


# --- 2. the replay: Python and C ------------------------------------------------------------------------
C_SOURCE = r"""
#include <errno.h>
#include <poll.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>
static long long now(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t);
    return (long long)t.tv_sec * 1000000000LL + t.tv_nsec; }
/* ops: n quads (kind, fd, a, b). 0 stamp: times[a] = now; 1 send frames+16a flags b; 2 recv size a,
   flags b; 3 poll sets+a, b fds, timeout 0; 4 read size a. res[i]: the call's result or -errno. */
void replay(const int *ops, int n, const unsigned char *frames, unsigned char *buf, struct pollfd *sets,
            long long *times, int *res) {
    for (int i = 0; i < n; i++) {
        const int *o = ops + 4 * i; long r = 0;
        switch (o[0]) {
        case 0: times[o[2]] = now(); break;
        case 1: r = send(o[1], frames + 16 * o[2], 16, o[3]); break;
        case 2: r = recv(o[1], buf, o[2], o[3]); break;
        case 3: r = poll(sets + o[2], o[3], 0); break;
        case 4: r = read(o[1], buf, o[2]); break;
        }
        res[i] = r < 0 ? -errno : (int)r;
    }
}
"""


class _PollFd(ctypes.Structure):
    _fields_ = [("fd", ctypes.c_int), ("events", ctypes.c_short), ("revents", ctypes.c_short)]


def compile_c(tmp: Path) -> ctypes.CDLL | None:
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        print("cycle_syscall_floor: no C compiler (cc): the C replay is skipped", file=sys.stderr)
        return None
    src, lib = tmp / "replay.c", tmp / "replay.so"
    src.write_text(C_SOURCE)
    subprocess.run([cc, "-O2", "-shared", "-fPIC", "-o", str(lib), str(src)], check=True)
    return ctypes.CDLL(str(lib))


class Replay:
    """The traced cycles' system calls on session `loop`'s fds, with its simulator answering (untimed)."""

    def __init__(self, loop, seq: list[list[tuple]], lib: ctypes.CDLL | None) -> None:  # noqa: ANN001
        self.loop = loop
        w = loop.dev.drives
        self.w, self.sim, drives = w, w.simulator, w.inner
        fds = {v: k for k, v in _roles(loop).items()}
        self.fds = fds
        # the frames by CAN id: the driver's own preallocated SYNC, heartbeat and RPDOs (0 V, the last controlword)
        frames = {drives._sync_frame[0] | drives._sync_frame[1] << 8: drives._sync_frame,
                  int.from_bytes(drives._hb_frame[:4], "little"): drives._hb_frame}
        for f in drives._rpdo_frames:
            f[10:12] = b"\x00\x00"  # target voltage 0 (controlword kept)
            frames[int.from_bytes(f[:4], "little")] = f
        self.frames = frames
        self.frame_ids = list(frames)
        self.buf16 = bytearray(16)
        self.big = bytearray(max(4096, len(loop.dev.ft._buf)))
        self.ftbuf = bytearray(len(loop.dev.ft._buf))
        self.sockets = {role: socket.socket(fileno=os.dup(fd)) for role, fd in fds.items() if role != "estop"}
        self.polls: dict[tuple[str, ...], Callable] = {}
        self.seq = seq
        self.py = [self._generate(c) for c in seq]
        self.lib = lib
        if lib is not None:
            self._build_c()

    def close(self) -> None:
        for s in self.sockets.values():
            s.close()

    def _poller(self, roles: tuple[str, ...]) -> Callable:
        p = self.polls.get(roles)
        if p is None:
            po = select.poll()
            for r in roles:
                po.register(self.fds[r], select.POLLIN)
            p = self.polls[roles] = po.poll
        return p

    # segments: 0 = up to the simulator's after_sync (sync), 1 = after it up to after_write, 2 = the rest
    @staticmethod
    def _segments(cyc: list[tuple]) -> list[list[tuple]]:
        segs: list[list[tuple]] = [[], [], []]
        for op in cyc:
            p = op[0]
            k = 0 if p == "sync" else 2 if p == "record" else 1
            segs[k].append(op)
        return segs

    def _generate(self, cyc: list[tuple]) -> tuple[Callable, list[str]]:
        """One cycle as straight-line Python: per op one call; a stamp at each part change."""
        env: dict[str, object] = {"pc": _pc, "BIO": BlockingIOError}
        names: dict[object, str] = {}

        def name(obj: object) -> str:
            key = id(obj)
            if key not in names:
                names[key] = f"o{len(names)}"
                env[names[key]] = obj
            return names[key]

        body: list[list[str]] = [[], [], []]
        seg_labels: list[list[str]] = [[], [], []]
        for k, seg in enumerate(self._segments(cyc)):
            last = None
            out = body[k]
            for part, op, role, arg, _ret in seg:
                if part != last:
                    out.append(f"    T[{len(seg_labels[k])}] = pc()")
                    seg_labels[k].append(part)
                    last = part
                if op == "send":
                    f = self.frames.get(arg)
                    if f is None:
                        continue
                    out.append(f"    {name(self.sockets[role].send)}({name(f)})")
                elif op == "recv":
                    size, dontwait = arg
                    sock = self.sockets[role]
                    buf = self.buf16 if size == 16 else self.ftbuf
                    call = (f"{name(sock.recv_into)}({name(buf)}, {size}, {socket.MSG_DONTWAIT})" if dontwait
                            else f"{name(sock.recv_into)}({name(buf)})")
                    out += ["    try:", f"        {call}", "    except BIO:", "        pass"]
                elif op == "poll":
                    out.append(f"    {name(self._poller(role))}(0)")
                elif op == "read":
                    out += ["    try:", f"        {name(os.read)}({self.fds[role]}, {arg})", "    except BIO:",
                            "        pass"]
            out.append(f"    T[{len(seg_labels[k])}] = pc()")
        funcs = []
        for k in range(3):
            src = "def seg(T):\n" + ("\n".join(body[k]) or "    pass") + "\n"
            ns = dict(env)
            exec(compile(src, f"<replay seg {k}>", "exec"), ns)  # noqa: S102 - generated from the trace
            funcs.append(ns["seg"])
        return funcs, seg_labels  # type: ignore[return-value]

    def _build_c(self) -> None:
        """Per cycle and segment: the op quads, the poll sets, the expected results."""
        frame_idx = {cid: i for i, cid in enumerate(self.frame_ids)}
        self.cframes = (ctypes.c_ubyte * (16 * len(self.frame_ids)))()
        for cid, i in frame_idx.items():
            ctypes.memmove(ctypes.addressof(self.cframes) + 16 * i, bytes(self.frames[cid]), 16)
        sets: list[tuple[int, ...]] = []
        set_off: dict[tuple[str, ...], int] = {}
        self.cops: list[list[tuple]] = []
        for cyc in self.seq:
            segs_c = []
            for seg in self._segments(cyc):
                ops: list[int] = []
                expect: list[int] = []
                labels: list[str] = []
                last = None
                for part, op, role, arg, ret in seg:
                    if part != last:
                        ops += [0, 0, len(labels), 0]
                        expect.append(0)
                        labels.append(part)
                        last = part
                    if op == "send" and arg in frame_idx:
                        ops += [1, self.fds[role], frame_idx[arg], 0]
                    elif op == "recv":
                        size, dontwait = arg
                        ops += [2, self.fds[role], size, socket.MSG_DONTWAIT if dontwait else 0]
                    elif op == "poll":
                        if role not in set_off:
                            set_off[role] = sum(len(s) for s in sets)
                            sets.append(tuple(self.fds[r] for r in role))
                        ops += [3, 0, set_off[role], len(role)]
                    elif op == "read":
                        ops += [4, self.fds[role], arg, 0]
                    else:
                        continue
                    expect.append(ret)
                ops += [0, 0, len(labels), 0]
                expect.append(0)
                n = len(ops) // 4
                segs_c.append(((ctypes.c_int * len(ops))(*ops), n, labels, expect, (ctypes.c_int * n)()))
            self.cops.append(segs_c)
        flat = [fd for s in sets for fd in s]
        self.csets = (_PollFd * max(1, len(flat)))()
        for i, fd in enumerate(flat):
            self.csets[i].fd, self.csets[i].events = fd, select.POLLIN
        self.cbuf = (ctypes.c_ubyte * 8192)()
        self.ctimes = (ctypes.c_longlong * 64)()
        self.mismatch = 0
        self.cops_total = 0

    # the simulator's side of a cycle and the drain that keeps the queues as the real loop leaves them: untimed
    def _after_sync(self) -> None:
        loop, sim, w = self.loop, self.sim, self.w
        if loop.advance_clock is not None:
            loop.advance_clock(loop.period_ns)
        sim.after_sync()
        if sim.ft_sent:
            w._ft.wait(30.0)

    def _drain(self) -> int:
        extra = 0
        for role, sock in self.sockets.items():
            if role.endswith(".tx"):
                continue
            while True:
                try:
                    sock.recv_into(self.big, len(self.big), socket.MSG_DONTWAIT)
                except BlockingIOError:
                    break
                extra += 1
        if "estop" in self.fds:
            with contextlib.suppress(BlockingIOError):
                if os.read(self.fds["estop"], 4096):
                    extra += 1
        return extra

    def cycle_python(self, i: int, acc: dict[str, list[int]]) -> None:
        funcs, labels = self.py[i % len(self.py)]
        T = [0] * 64
        per: dict[str, int] = {}
        for k in range(3):
            if k == 1:
                self._after_sync()
            elif k == 2:
                self.sim.after_write()
            funcs[k](T)
            for j, part in enumerate(labels[k]):
                per[part] = per.get(part, 0) + T[j + 1] - T[j]
        self._drain()
        _add(acc, per)

    def cycle_c(self, i: int, acc: dict[str, list[int]]) -> None:
        segs = self.cops[i % len(self.cops)]
        lib, times = self.lib, self.ctimes
        assert lib is not None
        per: dict[str, int] = {}
        for k in range(3):
            if k == 1:
                self._after_sync()
            elif k == 2:
                self.sim.after_write()
            ops, n, labels, expect, res = segs[k]
            lib.replay(ops, n, self.cframes, self.cbuf, self.csets, times, res)
            for j, part in enumerate(labels):
                per[part] = per.get(part, 0) + times[j + 1] - times[j]
            for got, want in zip(res, expect, strict=True):
                self.cops_total += 1
                if (got < 0) != (want < 0):
                    self.mismatch += 1
        self._drain()
        _add(acc, per)


def _add(acc: dict[str, list[int]], per: dict[str, int]) -> None:
    total = 0
    for p in PARTS:
        v = per.get(p, 0)
        acc.setdefault(p, []).append(v)
        if p != "record":
            total += v
    acc.setdefault("compute", []).append(total)  # as compute_us: the record is outside it


def floor_cycle(loop, acc: dict[str, list[int]]) -> None:  # noqa: ANN001
    """One floor cycle (the bench's own), its split mapped onto PARTS; compute = compute_us."""
    loop.step()
    s = loop.split_ns
    per = {"sync": s[0], "tpdo": s[1], "ft": s[2], "estop": s[3], "rpdo": s[5], "record": s[6]}
    compute = round(loop.compute_us * 1000)
    per["other"] = compute - sum(v for k, v in per.items() if k != "record")
    for p in PARTS:
        acc.setdefault(p, []).append(per[p])
    acc.setdefault("compute", []).append(compute)


def _p(v: list[int], q: float) -> float:
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))] / 1000.0


def measure(seq: list[list[tuple]], cycles: int, block: int) -> dict:
    """(i) Python replay, (ii) C replay, (iii) the floor, in interleaved blocks; p50/p99 per part (us)."""
    res: dict[str, dict[str, list[int]]] = {"python": {}, "c": {}, "floor": {}}
    ref: list[float] = []
    with tempfile.TemporaryDirectory() as tmp, contextlib.ExitStack() as stack:
        lib = compile_c(Path(tmp))
        a = stack.enter_context(lb.running_loop(cycles + 2000, CONFIG_DIR))
        b = stack.enter_context(lb.running_loop(cycles + 2000, CONFIG_DIR))
        for _ in range(200):
            a.step()
            b.step()
        lb.make_floor(a)
        rp = Replay(b, seq, lib)
        stack.callback(rp.close)
        for i in range(200):  # warm-up of all three
            floor_cycle(a, {})
            rp.cycle_python(i, {})
            if lib is not None:
                rp.cycle_c(i, {})
        warm: dict[str, list[int]] = {}
        for _ in range(100):
            floor_cycle(a, warm)
        reps = lb._reference_reps(_p(warm["compute"], 0.5))  # the reference sized to the floor's median
        kinds: list[tuple[str, Callable[[int], None]]] = [
            ("floor", lambda i: floor_cycle(a, res["floor"])),
            ("python", lambda i: rp.cycle_python(i, res["python"])),
        ]
        if lib is not None:
            kinds.append(("c", lambda i: rp.cycle_c(i, res["c"])))
        rounds = max(1, cycles // block)
        with lb._collector_off():
            for r in range(rounds):
                order = kinds[r % len(kinds):] + kinds[:r % len(kinds)]
                for _, run in order:
                    for i in range(block):
                        run(r * block + i)
                for _ in range(block // 4):
                    ref.append(lb._reference_us(reps))
        if a.sup.state.name != "RUNNING":
            raise RuntimeError(f"the floor run left RUNNING ({a.sup.state.name})")
        mism = (rp.mismatch, rp.cops_total) if lib is not None else (0, 0)
    out: dict = {}
    for kind, acc in res.items():
        for p, v in acc.items():
            out[f"{kind}_{p}_us_p50"] = _p(v, 0.5)
            out[f"{kind}_{p}_us_p99"] = _p(v, 0.99)
    ref.sort()
    out["host_reference_us_p50"] = statistics.median(ref)
    out["host_reference_p99_over_p50"] = ref[min(len(ref) - 1, int(0.99 * len(ref)))] / statistics.median(ref)
    out["c_result_mismatches"] = f"{mism[0]} of {mism[1]} calls (failed vs succeeded, against the trace)"
    return out


def cyclictest_figure(seconds: int) -> str:
    exe = shutil.which("cyclictest")
    if exe is None or seconds <= 0:
        return "not run"
    p = subprocess.run([exe, "-m", "-p", "80", "-i", "1000", "-D", str(seconds), "-q", "-t", "1"],
                       capture_output=True, text=True, check=False)
    line = [x for x in p.stdout.splitlines() if "Avg:" in x]
    return line[-1].strip() if line else (p.stderr.strip()[-200:] or "no output")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=3000, help="measured cycles of each kind")
    ap.add_argument("--block", type=int, default=200, help="cycles per interleaved block")
    ap.add_argument("--trace", type=int, default=200, help="traced cycles (the replayed sequence)")
    ap.add_argument("--cyclictest", type=int, default=10, help="seconds of cyclictest before (0: none)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--trace-child", nargs=2, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.trace_child:
        trace_child(Path(args.trace_child[0]), int(args.trace_child[1]))
        return 0
    ct = cyclictest_figure(args.cyclictest)
    seq, roles = take_trace(args.trace)
    counts = call_counts(seq)
    calib0 = lab_bench.calibration_us()
    figs = measure(seq, args.cycles, args.block)
    calib1 = lab_bench.calibration_us()
    figs["host_calibration_us"] = f"{calib0:.2f} before, {calib1:.2f} after"
    figs["cyclictest"] = ct
    figs["load_average"] = " ".join(f"{x:.2f}" for x in os.getloadavg())
    figs["calls_per_cycle"] = counts
    figs["roles"] = roles
    if args.json:
        print(json.dumps(figs, indent=1, sort_keys=True))
        return 0
    print(f"host: calibration {figs['host_calibration_us']} us; reference workload p50 "
          f"{figs['host_reference_us_p50']:.1f} us, p99/p50 {figs['host_reference_p99_over_p50']:.2f}; "
          f"load {figs['load_average']}; cyclictest ({args.cyclictest} s, 1 kHz): {ct}")
    print(f"traced cycles: {len(seq)}; C replay results against the trace: {figs['c_result_mismatches']}")
    print(f"{'part':8s} {'calls/cycle':34s} {'C p50':>7s} {'Py p50':>7s} {'floor p50':>9s} "
          f"{'C p99':>7s} {'Py p99':>7s} {'floor p99':>9s}")
    for p in (*PARTS, "compute"):
        c = counts.get(p, {}) if p != "compute" else {}
        calls = ", ".join(f"{v:.2f} {k}" for k, v in sorted(c.items())) if p != "compute" else \
            f"{sum(sum(d.values()) for k, d in counts.items() if k != 'record'):.2f} (record excluded)"
        row = [figs.get(f"{k}_{p}_us_p50", float('nan')) for k in ("c", "python", "floor")]
        row99 = [figs.get(f"{k}_{p}_us_p99", float('nan')) for k in ("c", "python", "floor")]
        print(f"{p:8s} {calls:34s} {row[0]:7.1f} {row[1]:7.1f} {row[2]:9.1f} {row99[0]:7.1f} {row99[1]:7.1f} "
              f"{row99[2]:9.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
