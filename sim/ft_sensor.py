"""Loopback emulator of an OptoForce / OnRobot RDT force/torque sensor on UDP, with fault injection.

Runs either on its own (`serve_forever`, e.g. `weldctl ft-sim`) or inside a host loop that calls
`poll(now_s)` alongside other emulators (the simulated cell); it needs no threads.

Time model: the sensor samples internally at 1 kHz; tick k is at `epoch + k / 1000` s, where the epoch
is the first poll (or `epoch_s`). A record at tick k carries ft_sequence = k and the wrench
`source(k / 1000)`, so a client can reconstruct the sample time from ft_seq. The RDT sequence restarts at
1 on every start command and rises by one per datagram sent, including records withheld by the
"silence" fault (the sensor keeps counting while the network is cut).
"""

from __future__ import annotations

import math
import random
import select
import socket
import time
from collections.abc import Callable, Sequence

import numpy as np

from weldctl.errors import DriverError

from ..drivers.optoforce import (
    BASE_RATE_HZ,
    BIAS_OFF,
    BIAS_ON,
    CMD_BIAS,
    CMD_FILTER,
    CMD_RATE,
    CMD_START,
    CMD_STOP,
    FILTER_CORNER_HZ,
    RECORD_LEN,
    decode_request,
    encode_record,
    wrench_to_counts,
)

WrenchSource = Callable[[float], tuple[Sequence[float], Sequence[float]]]

FAULT_KINDS = ("silence", "status", "garbage", "duplicate", "out_of_order", "rate_drop")

_TICK_S = 1.0 / BASE_RATE_HZ
_TICK_EPS = 1e-6  # ticks; absorbs float error in (now - epoch) * 1000 right on a tick boundary


def constant_source(
    force_n: Sequence[float] = (0.0, 0.0, 0.0), torque_nm: Sequence[float] = (0.0, 0.0, 0.0)
) -> WrenchSource:
    """A wrench source that always returns the same force (N) and torque (N*m)."""
    f = tuple(float(v) for v in force_n)
    tq = tuple(float(v) for v in torque_nm)
    if len(f) != 3 or len(tq) != 3:
        raise ValueError("constant_source needs 3 force and 3 torque components")
    return lambda t_s: (f, tq)


def sine_source(
    amplitude_n: float = 10.0,
    amplitude_nm: float = 0.5,
    freq_hz: float = 1.0,
    offset_force_n: Sequence[float] = (0.0, 0.0, 0.0),
    offset_torque_nm: Sequence[float] = (0.0, 0.0, 0.0),
) -> WrenchSource:
    """Test profile: axis i (Fx Fy Fz Tx Ty Tz) = offset + amplitude * sin(2 pi f t + i pi / 3).

    The phase step keeps the six axes distinguishable, so a swapped axis or unit shows in a test.
    """
    f0 = tuple(float(v) for v in offset_force_n)
    t0 = tuple(float(v) for v in offset_torque_nm)
    w = 2.0 * math.pi * freq_hz

    def source(t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
        force = tuple(f0[i] + amplitude_n * math.sin(w * t_s + i * math.pi / 3) for i in range(3))
        torque = tuple(t0[i] + amplitude_nm * math.sin(w * t_s + (i + 3) * math.pi / 3) for i in range(3))
        return force, torque

    return source


class FtSensorEmulator:
    """One emulated RDT sensor bound to a UDP port (127.0.0.1 by default; port 0 = ephemeral).

    Requests are decoded from the low 16 bits of the data field, which accepts both OnRobot's uint32
    and OptoForce's [hi, lo, hi, lo] packing. Malformed requests are counted and dropped.
    """

    def __init__(
        self,
        source: WrenchSource | None = None,
        port: int = 0,
        host: str = "127.0.0.1",
        counts_per_n: float = 10000.0,
        counts_per_nm: float = 100000.0,
        clock: Callable[[], float] = time.monotonic,
        epoch_s: float | None = None,
        seed: int = 0,
        max_burst: int = 200,
    ) -> None:
        """Bind the socket (raises DriverError if the port is taken). Not real-time safe."""
        self.source = source if source is not None else constant_source()
        self.counts_per_n = float(counts_per_n)
        self.counts_per_nm = float(counts_per_nm)
        self.max_burst = int(max_burst)
        self._clock = clock
        self._epoch_s = epoch_s
        self._rng = random.Random(seed)
        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
            family, _, _, _, sockaddr = infos[0]
            sock = socket.socket(family, socket.SOCK_DGRAM)
        except OSError as exc:
            raise DriverError(f"ft-sim {host}:{port}: cannot create socket: {exc}") from exc
        try:
            sock.bind(sockaddr)
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise DriverError(f"ft-sim {host}:{port}: cannot bind: {exc}") from exc
        self._sock: socket.socket | None = sock
        self._buf = bytearray(2048)
        self._view = memoryview(self._buf)

        self.streaming = False
        self.destination: tuple | None = None
        self.rate_div = 1
        self.filter_code = 0
        self.bias_on = False
        self.last_packing: str | None = None
        self._bias = np.zeros(6)
        self._remaining: int | None = None  # None = forever
        self._seq = 1
        self._next_tick = 0
        self._filter_y: np.ndarray | None = None
        self._filter_tick = 0
        self._held: bytes | None = None  # out_of_order: the first record of a pair, sent after the second
        self._faults: dict[str, dict] = {}
        self._stop_requested = False
        self._counters = dict.fromkeys(
            (
                "requests",
                "bad_requests",
                "records_sent",
                "records_silenced",
                "garbage_sent",
                "skipped_ticks",
                "send_errors",
            ),
            0,
        )

    # -- properties -----------------------------------------------------------------------------------

    @property
    def port(self) -> int:
        """The bound UDP port (useful with port=0)."""
        return self._address()[1]

    @property
    def address(self) -> tuple:
        """The bound (host, port)."""
        return self._address()

    @property
    def rate_hz(self) -> float:
        """Commanded output rate in Hz (1000 / divisor), ignoring an injected rate_drop."""
        return BASE_RATE_HZ / self.rate_div

    def fileno(self) -> int:
        """Socket descriptor, for a host loop that select()s on several emulators."""
        if self._sock is None:
            raise DriverError("ft-sim: closed")
        return self._sock.fileno()

    def counters(self) -> dict[str, int]:
        """Snapshot of the emulator's counters (plain ints)."""
        return dict(self._counters)

    # -- fault injection ------------------------------------------------------------------------------

    def inject(self, kind: str, **params) -> None:
        """Activate a fault until clear(); several may be active at once.

        silence: withhold every record (the sequence keeps counting).
        status(value=0x1): records carry this status word.
        garbage(every=1, max_len=80): after every `every`-th record also send a datagram of random
            bytes whose length is random in 0..max_len but never 36.
        duplicate(copies=2): send each record this many times.
        out_of_order: swap each pair of consecutive records.
        rate_drop(factor=2): send at rate / factor (factor >= 1); the sequence still rises by one.
        """
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; expected one of {', '.join(FAULT_KINDS)}")
        if kind == "status":
            params = {"value": int(params.get("value", 0x1)) & 0xFFFFFFFF}
        elif kind == "garbage":
            params = {"every": max(1, int(params.get("every", 1))), "max_len": int(params.get("max_len", 80))}
            params["count"] = 0
        elif kind == "duplicate":
            params = {"copies": max(1, int(params.get("copies", 2)))}
        elif kind == "rate_drop":
            factor = float(params.get("factor", 2.0))
            if not factor >= 1.0:
                raise ValueError(f"rate_drop factor = {factor} must be at least 1")
            params = {"factor": factor}
        else:
            params = {}
        self._faults[kind] = params

    def clear(self, kind: str | None = None) -> None:
        """Clear one fault, or all of them with no argument."""
        if kind is None:
            self._faults.clear()
        else:
            self._faults.pop(kind, None)
        if "out_of_order" not in self._faults and self._held is not None:
            self._send_record(self._held)
            self._held = None

    @property
    def faults(self) -> dict[str, dict]:
        """Active faults and their parameters."""
        return {k: dict(v) for k, v in self._faults.items()}

    # -- running --------------------------------------------------------------------------------------

    def poll(self, now_s: float | None = None) -> int:
        """Handle pending requests, then send every record due by now_s; returns records emitted.

        Non-blocking, so a host loop can call it every cycle. now_s defaults to the injected clock.
        """
        if self._sock is None:
            raise DriverError("ft-sim: poll() after close()")
        now = self._clock() if now_s is None else float(now_s)
        if self._epoch_s is None:
            self._epoch_s = now
        tick_now = math.floor((now - self._epoch_s) * BASE_RATE_HZ + _TICK_EPS)
        self._handle_requests(tick_now)
        return self._emit_due(tick_now) if self.streaming else 0

    def serve_forever(self) -> None:
        """Run the emulator's own loop until request_stop() (e.g. from a signal handler). Blocks."""
        self._stop_requested = False
        while not self._stop_requested and self._sock is not None:
            self.poll(self._clock())
            wait_s = 0.005
            if self.streaming and self._epoch_s is not None:
                due_s = self._epoch_s + self._next_tick * _TICK_S
                wait_s = min(wait_s, max(0.0, due_s - self._clock()))
            try:
                select.select([self._sock], [], [], wait_s)
            except (OSError, ValueError):
                return

    def request_stop(self) -> None:
        """Ask serve_forever() to return; safe to call from a signal handler."""
        self._stop_requested = True

    def close(self) -> None:
        """Close the socket. Idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> FtSensorEmulator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ------------------------------------------------------------------------------------

    def _address(self) -> tuple:
        if self._sock is None:
            raise DriverError("ft-sim: closed")
        return self._sock.getsockname()[:2]

    def _handle_requests(self, tick_now: int) -> None:
        sock = self._sock
        while True:
            try:
                n, src = sock.recvfrom_into(self._buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._counters["bad_requests"] += 1
                return
            req = decode_request(self._view[:n])
            if req is None:
                self._counters["bad_requests"] += 1
                continue
            command, value, packing = req
            if self._apply(command, value, src, tick_now):
                self._counters["requests"] += 1
                self.last_packing = packing
            else:
                self._counters["bad_requests"] += 1

    def _apply(self, command: int, value: int, src: tuple, tick_now: int) -> bool:
        if command == CMD_START:
            self.destination = src
            self.streaming = True
            self._remaining = value if value else None
            self._seq = 1
            self._next_tick = tick_now
            self._held = None
        elif command == CMD_STOP:
            self.streaming = False
            self._held = None
        elif command == CMD_BIAS:
            if value == BIAS_ON:
                self.bias_on = True
                self._bias = self._unbiased_now(tick_now)
            elif value == BIAS_OFF:
                self.bias_on = False
                self._bias = np.zeros(6)
            else:
                return False
        elif command == CMD_FILTER:
            if value not in FILTER_CORNER_HZ:
                return False
            self.filter_code = value
        elif command == CMD_RATE:
            if value == 0:
                return False
            self.rate_div = value
        else:
            return False
        return True

    def _unbiased_now(self, tick: int) -> np.ndarray:
        """The current (filtered) wrench, i.e. what a tare subtracts."""
        if self._filter_y is not None:
            return np.array(self._filter_y, dtype=float)  # a copy (the state may be a tuple)
        force, torque = self.source(tick * _TICK_S)
        return np.array([*force[:3], *torque[:3]], dtype=float)

    def _period_ticks(self) -> int:
        drop = self._faults.get("rate_drop")
        factor = drop["factor"] if drop else 1.0
        return max(1, int(round(self.rate_div * factor)))

    def _emit_due(self, tick_now: int) -> int:
        period = self._period_ticks()
        if self._next_tick > tick_now:
            return 0
        n_due = (tick_now - self._next_tick) // period + 1
        if n_due > self.max_burst:
            # A stalled host loop: a real sensor would not burst, so skip ahead to the newest records.
            skip = n_due - self.max_burst
            self._next_tick += skip * period
            self._counters["skipped_ticks"] += skip * period
        emitted = 0
        while self.streaming and self._next_tick <= tick_now:
            self._emit_record(self._next_tick)
            self._next_tick += period
            emitted += 1
        return emitted

    def _emit_record(self, tick: int) -> None:
        force, torque = self.source(tick * _TICK_S)
        corner_hz = FILTER_CORNER_HZ[self.filter_code]
        if corner_hz is None and not self.bias_on:
            # No filter, no tare (the simulated cell's case): the raw wrench as Python floats, kept as the
            # filter state (a 6-tuple, read back as an array where one is needed); same IEEE products.
            self._filter_y = y = (*force[:3], *torque[:3])
            self._filter_tick = tick
            counts = wrench_to_counts(y[:3], y[3:], self.counts_per_n, self.counts_per_nm)
        else:
            raw = np.array([*force[:3], *torque[:3]], dtype=float)
            if self._filter_y is None or corner_hz is None:
                y = raw
            else:
                # Exact first-order low-pass step for the elapsed time (internal rate may be divided).
                prev = np.asarray(self._filter_y, dtype=float)
                dt_s = max(tick - self._filter_tick, 1) * _TICK_S
                alpha = 1.0 - math.exp(-2.0 * math.pi * corner_hz * dt_s)
                y = prev + alpha * (raw - prev)
            self._filter_y = y
            self._filter_tick = tick
            out = y - self._bias if self.bias_on else y
            counts = wrench_to_counts(out[:3], out[3:], self.counts_per_n, self.counts_per_nm)
        status_fault = self._faults.get("status")
        status = status_fault["value"] if status_fault else 0
        record = encode_record(self._seq, tick, status, counts)
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        if self._remaining is not None:
            self._remaining -= 1
            if self._remaining <= 0:
                self.streaming = False
        self._deliver(record)

    def _deliver(self, record: bytes) -> None:
        if not self._faults:  # the usual case: one datagram, as _send_record would send it
            if self._send(record):
                self._counters["records_sent"] += 1
            return
        if "silence" in self._faults:
            self._counters["records_silenced"] += 1
            return
        if "out_of_order" in self._faults:
            if self._held is None:
                self._held = record
                return
            first, self._held = self._held, None
            self._send_record(record)
            self._send_record(first)
        else:
            self._send_record(record)
        garbage = self._faults.get("garbage")
        if garbage:
            garbage["count"] += 1
            if garbage["count"] % garbage["every"] == 0:
                self._send_garbage(garbage["max_len"])

    def _send_record(self, record: bytes) -> None:
        dup = self._faults.get("duplicate")
        for _ in range(dup["copies"] if dup else 1):
            if self._send(record):
                self._counters["records_sent"] += 1

    def _send_garbage(self, max_len: int) -> None:
        length = RECORD_LEN
        while length == RECORD_LEN:
            length = self._rng.randint(0, max(max_len, 0))
        if self._send(self._rng.randbytes(length)):
            self._counters["garbage_sent"] += 1

    def _send(self, data: bytes) -> bool:
        if self.destination is None or self._sock is None:
            return False
        try:
            self._sock.sendto(data, self.destination)
        except OSError:
            # full socket buffer or an ICMP error from a vanished client: a datagram lost, as on a wire
            self._counters["send_errors"] += 1
            return False
        return True
