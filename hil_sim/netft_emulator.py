"""ATI Net F/T emulator: an RDT server on UDP and netftapi2.xml over HTTP, on loopback.

Any Net F/T client (ours, netft_utils, ATI's demo) can be pointed at it. It streams the wrench of a
`WrenchSource` (hil_sim.interfaces) or of a plain callable, in counts: counts = round(value * cpf)
saturated to int32, after adding the sensor's own offset and Gaussian noise and subtracting the
bias taken by command 0x0042.

Two drive modes:
* lockstep: the simulator calls `publish()` once per SYNC; pending commands are handled first, then
  exactly one record goes to the streaming client (deterministic, machine-speed independent);
* free-running: `start()` runs a thread that emits at `rate_hz` on absolute wall-clock deadlines,
  handling commands between ticks (a late tick is skipped, never caught up in a burst).

Protocol behaviour: commands 0x0000 stop, 0x0002 / 0x0003 start (real-time / buffered, the latter
packing `buffer_size` records per datagram), 0x0042 bias, 0x0041 accepted and ignored; a start
redirects the stream to the requester's address (most recent requester wins), restarts
rdt_sequence at 1 and honours sample_count (0 = until stopped). ft_sequence counts every internal
sample, streaming or not.

Fault injection: `stop_streaming()`, `stall()`, `set_status()`, `drop_records()` (lost datagrams,
seen as rdt_sequence gaps) and `inject()` of corrupt datagrams (short, long, garbage, out of order,
duplicate, from a foreign source address).
"""

from __future__ import annotations

import random
import select
import socket
import threading
import time
from collections.abc import Callable, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from drivers.netft import rdt
from hil_sim.interfaces import INJECT_KINDS, WrenchSource

# Rated range of the ATI Gamma SI-130-10 (N, N m): cfgmr / calmr of the pages.
GAMMA_SI_130_10_RATING = (130.0, 130.0, 400.0, 10.0, 10.0, 10.0)
# Unit codes of the Net F/T manual (TCP cal-info / config.cgi): force 2 = N, torque 3 = N-m.
FORCE_UNIT_N = 2
TORQUE_UNIT_NM = 3


class NetFTEmulator:
    def __init__(
        self,
        source: WrenchSource | Callable[[], Sequence[float]] | None = None,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        http_port: int | None = 0,
        counts_per_force: float = 1_000_000.0,
        counts_per_torque: float = 1_000_000.0,
        rate_hz: float = 1000.0,
        noise_N: float = 0.0,
        noise_Nm: float = 0.0,
        offset: Sequence[float] = (0.0,) * 6,
        buffer_size: int = 1,
        seed: int = 0,
        max_rating: Sequence[float] = GAMMA_SI_130_10_RATING,
        calibration_serial: str = "FT00000",
        config_name: str = "emulated",
    ) -> None:
        if source is None:
            self._source: Callable[[], Sequence[float]] = lambda: (0.0,) * 6
        elif hasattr(source, "sensor_wrench"):
            self._source = source.sensor_wrench  # type: ignore[union-attr]
        else:
            self._source = source  # type: ignore[assignment]
        if counts_per_force <= 0 or counts_per_torque <= 0 or rate_hz <= 0 or buffer_size < 1:
            raise ValueError("counts per unit and rate must be > 0, buffer_size >= 1")
        self.cpf = float(counts_per_force)
        self.cpt = float(counts_per_torque)
        self.rate_hz = float(rate_hz)
        self.noise = (noise_N,) * 3 + (noise_Nm,) * 3
        self.offset = tuple(float(v) for v in offset)
        self.buffer_size = buffer_size
        if len(max_rating) != 6:
            raise ValueError("max_rating has 6 components (Fx Fy Fz Tx Ty Tz)")
        self.max_rating = tuple(float(v) for v in max_rating)
        self.calibration_serial = calibration_serial
        self.config_name = config_name
        self._rng = random.Random(seed)
        self._lock = threading.RLock()

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self._foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a second source address
        self._foreign.bind((host, 0))

        # stream state
        self.client: tuple[str, int] | None = None
        self.streaming = False
        self.buffered = False
        self.remaining = 0  # records left when sample_count > 0; 0 = infinite
        self.rdt_sequence = 0  # of the last record of this stream
        self.ft_sequence = 0
        self.status = 0
        self.stalled = False
        self._drop = 0
        self._bias = [0.0] * 6
        self._measured = [0.0] * 6  # last measurement before bias (what a 0x0042 takes)
        self._pending: list[bytes] = []  # buffered-mode records not yet sent
        self._last_record = b""
        # counters
        self.records_sent = 0
        self.commands = 0
        self.bad_requests = 0
        self.late_ticks = 0

        self._http: ThreadingHTTPServer | None = None
        self._http_thread: threading.Thread | None = None
        if http_port is not None:
            self._start_http(host, http_port)
        self._thread: threading.Thread | None = None
        self._running = threading.Event()

    # --- addresses ------------------------------------------------------------------------------
    @property
    def address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    @property
    def http_address(self) -> tuple[str, int] | None:
        return None if self._http is None else self._http.server_address[:2]  # type: ignore[return-value]

    @property
    def http_url(self) -> str:
        if self._http is None:
            raise RuntimeError("HTTP server not enabled")
        host, port = self.http_address  # type: ignore[misc]
        return f"http://{host}:{port}/netftapi2.xml"

    # --- HTTP -----------------------------------------------------------------------------------
    @property
    def calibration_url(self) -> str:
        return self.http_url.replace("netftapi2.xml", "netftcalapi.xml")

    @staticmethod
    def _number(v: float) -> str:
        """As the box writes its numbers: integers without a decimal point."""
        return str(int(v)) if float(v).is_integer() else f"{v:g}"

    def _list(self, values: Sequence[float]) -> str:
        return ";".join(self._number(v) for v in values)  # the box separates array elements with ';'

    def netftapi2_xml(self) -> str:
        """The active configuration's page, element names and formats as a Net F/T box (firmware 2.x)
        writes them: hex status words, ';'-separated arrays, 'Enabled'/'Disabled', unit strings."""
        rate = int(round(self.rate_hz))
        with self._lock:
            status = self.status
            bias = [round(self._bias[i] * (self.cpf if i < 3 else self.cpt)) for i in range(6)]
        host = self.address[0]
        fields = (
            ("prodname", "rtcontrol Net F/T emulator"),
            ("runstat", f"0x{status:08X}"),
            ("runrate", rate),  # the internal sample rate: here every publish() is one sample
            ("runmcb", "0x00000000"),  # monitor condition latch: none
            ("cfgnam", self.config_name),
            ("cfgcalsel", 0),
            ("cfgcalsn", self.calibration_serial),
            ("cfgfu", FORCE_UNIT_N),
            ("cfgtu", TORQUE_UNIT_NM),
            ("scfgfu", "N"),
            ("scfgtu", "Nm"),
            ("cfgtfx", self._list((0,) * 6)),  # tool transform: none
            ("scfgtdu", "mm"),
            ("scfgtau", "degrees"),
            ("cfgcpf", self._number(self.cpf)),
            ("cfgcpt", self._number(self.cpt)),
            ("cfgmr", self._list(self.max_rating)),
            ("setcfgsel", 0),
            ("setpke", 0),
            ("setmce", 0),
            ("setbias", self._list(bias)),
            ("setuserfilter", 0),  # no low-pass on the box
            ("netip", host),
            ("comrdte", "Enabled"),
            ("comrdtrate", rate),
            ("comrdtbsiz", self.buffer_size),
        )
        body = "".join(f"<{k}>{v}</{k}>" for k, v in fields)
        return f'<?xml version="1.0"?>\n<netft>{body}</netft>\n'

    def netftcalapi_xml(self) -> str:
        """The selected calibration's page (root netftCalibration): ATI's demo reads calsn, other
        clients calcpf/calcpt and the unit strings scalfu/scaltu."""
        fields = (
            ("calsn", self.calibration_serial),
            ("calcpf", self._number(self.cpf)),
            ("calcpt", self._number(self.cpt)),
            ("scalfu", "N"),
            ("scaltu", "Nm"),
        )
        body = "".join(f"<{k}>{v}</{k}>" for k, v in fields)
        return f'<?xml version="1.0"?>\n<netftCalibration>{body}</netftCalibration>\n'

    def _start_http(self, host: str, port: int) -> None:
        emulator = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 - http.server's naming
                path = self.path.split("?", 1)[0].rstrip("/")
                pages = {"/netftapi2.xml": emulator.netftapi2_xml, "/netftcalapi.xml": emulator.netftcalapi_xml}
                page = pages.get(path)
                if page is not None:  # one configuration and one calibration: every ?index= gets them
                    body = page().encode()
                    self.send_response(200)
                    self.send_header("Content-Type", "text/xml")
                else:
                    body = b"not found\n"
                    self.send_response(404)
                    self.send_header("Content-Type", "text/plain")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:  # noqa: A002
                pass  # the simulator's output stays for the operator

        self._http = ThreadingHTTPServer((host, port), Handler)
        self._http.daemon_threads = True
        self._http_thread = threading.Thread(
            target=self._http.serve_forever, args=(0.05,), name="netft-http", daemon=True
        )
        self._http_thread.start()

    # --- commands -------------------------------------------------------------------------------
    def handle_commands(self) -> int:
        """Handle every queued request (non-blocking); returns how many were valid."""
        handled = 0
        while True:
            try:
                data, addr = self.sock.recvfrom(64)
            except BlockingIOError:
                return handled
            except OSError:
                continue  # ICMP noise from an earlier send to a closed client
            try:
                req = rdt.parse_request(data)
            except rdt.ProtocolError:
                self.bad_requests += 1
                continue
            self._command(req, addr)
            handled += 1

    def _command(self, req: rdt.Request, addr: tuple[str, int]) -> None:
        with self._lock:
            self.commands += 1
            cmd = req.command
            if cmd == rdt.CMD_STOP:
                self._flush()
                self.streaming = False
            elif cmd in (rdt.CMD_START_REALTIME, rdt.CMD_START_BUFFERED, 0x0001):
                self.client = addr
                self.streaming = True
                self.buffered = cmd == rdt.CMD_START_BUFFERED
                self.remaining = req.sample_count
                self.rdt_sequence = 0
                self._pending.clear()
            elif cmd == rdt.CMD_BIAS:
                self._bias[:] = self._measured

    def wait_for_client(self, timeout_s: float = 5.0) -> bool:
        """Block until a start command has been handled (lockstep set-up helper)."""
        deadline = time.monotonic() + timeout_s
        while not self.streaming:
            left = deadline - time.monotonic()
            if left <= 0:
                return False
            select.select([self.sock], [], [], left)
            self.handle_commands()
        return True

    # --- sampling -------------------------------------------------------------------------------
    def _counts(self, wrench: Sequence[float] | None) -> list[int]:
        w = self._source() if wrench is None else wrench
        if len(w) != 6:
            raise ValueError(f"a wrench has 6 components (got {len(w)})")
        m, b, out = self._measured, self._bias, []
        for i in range(6):
            v = float(w[i]) + self.offset[i]
            if self.noise[i]:
                v += self._rng.gauss(0.0, self.noise[i])
            m[i] = v
            out.append(rdt.saturate_int32((v - b[i]) * (self.cpf if i < 3 else self.cpt)))
        return out

    def publish(self, wrench: Sequence[float] | None = None) -> bool:
        """One internal sample (one SYNC in lockstep): handle commands, then emit one record if streaming.

        `wrench` overrides the source for this sample (N, N m, sensor frame). True when a record went out.
        """
        self.handle_commands()
        with self._lock:
            self.ft_sequence = (self.ft_sequence + 1) % rdt.UINT32_MOD
            counts = self._counts(wrench)
            if not self.streaming or self.stalled or self.client is None:
                return False
            self.rdt_sequence = (self.rdt_sequence + 1) % rdt.UINT32_MOD
            record = rdt.pack_record(self.rdt_sequence, self.ft_sequence, self.status, counts)
            self._last_record = record
            sent = False
            if self._drop:
                self._drop -= 1
            elif self.buffered:
                self._pending.append(record)
                if len(self._pending) >= self.buffer_size:
                    self._flush()
                sent = True  # counted as sent even while it waits in the buffer
            else:
                sent = self._send(record)
            self.records_sent += sent
            if self.remaining:
                self.remaining -= 1
                if self.remaining == 0:
                    self._flush()
                    self.streaming = False
            return sent

    def _flush(self) -> None:
        if self._pending:
            self._send(b"".join(self._pending))
            self._pending.clear()

    def _send(self, data: bytes, sock: socket.socket | None = None) -> bool:
        if self.client is None:
            return False
        try:
            (sock or self.sock).sendto(data, self.client)
        except OSError:
            return False  # a full or vanished client: the real box does not care either
        return True

    # --- free-running -----------------------------------------------------------------------------
    def start(self) -> None:
        """Emit at rate_hz from a thread on absolute deadlines (for standalone use)."""
        if self._thread is not None:
            return
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="netft-rdt", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        period = 1_000_000_000 // max(1, int(round(self.rate_hz)))
        deadline = time.monotonic_ns() + period
        while self._running.is_set():
            now = time.monotonic_ns()
            if now < deadline:
                select.select([self.sock], [], [], (deadline - now) / 1e9)
                if time.monotonic_ns() < deadline:
                    self.handle_commands()
                    continue
            self.publish()
            deadline += period
            now = time.monotonic_ns()
            if now - deadline > 2 * period:  # a host stall: skip the missed ticks, do not burst
                missed = (now - deadline) // period
                self.late_ticks += missed
                deadline += missed * period

    # --- fault injection --------------------------------------------------------------------------
    def stop_streaming(self) -> None:
        """The sensor stops as if told to (a client must send start again)."""
        with self._lock:
            self.streaming = False

    def stall(self, stalled: bool = True) -> None:
        """Keep silent while still 'streaming'; the stream resumes where it stopped."""
        with self._lock:
            self.stalled = stalled

    def set_status(self, status: int) -> None:
        """Status word of every following record (0 = healthy)."""
        with self._lock:
            self.status = status % rdt.UINT32_MOD

    def drop_records(self, n: int) -> None:
        """Lose the next n records on the wire (their rdt_sequence numbers are used up: a gap)."""
        with self._lock:
            self._drop += n

    def inject(self, kind: str) -> None:
        """Send one corrupt datagram to the streaming client now."""
        if kind not in INJECT_KINDS:
            raise ValueError(f"inject kind must be one of {', '.join(INJECT_KINDS)} (got {kind!r})")
        with self._lock:
            if self.client is None:
                raise RuntimeError("no client has started a stream")
            counts = [rdt.saturate_int32(v * 1e6) for v in (123.0, -45.0, 67.0, 8.0, -9.0, 1.0)]
            if kind == "short":
                data = self._last_record[:20] or bytes(20)
            elif kind == "long":
                data = (self._last_record or bytes(36)) + bytes(12)
            elif kind == "garbage":
                n = self._rng.choice([k for k in range(1, 100) if k != rdt.RECORD_SIZE])
                data = self._rng.randbytes(n)
            elif kind == "out_of_order":
                data = rdt.pack_record(self.rdt_sequence - 2, self.ft_sequence - 2, 0, counts)
            elif kind == "duplicate":
                data = self._last_record or rdt.pack_record(self.rdt_sequence, self.ft_sequence, 0, counts)
            else:  # foreign: the next sequence number, so only the source address gives it away
                data = rdt.pack_record(self.rdt_sequence + 1, self.ft_sequence, 0, counts)
                self._send(data, self._foreign)
                return
            self._send(data)

    # --- shutdown -------------------------------------------------------------------------------
    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        self.sock.close()
        self._foreign.close()

    def __enter__(self) -> NetFTEmulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
