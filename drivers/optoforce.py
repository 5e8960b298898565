"""OptoForce / OnRobot HEX force/torque sensor over UDP (ATI Net F/T "RDT" protocol): codec and driver.

Protocol facts are in /work/shared/PROTOCOLS.md section 1: 8-byte big-endian requests `>HHI` with
header 0x1234 and 36-byte big-endian records `>III6i`. The pure codec functions at the top are shared
by the driver below, the loopback emulator (weldctl.sim.ft_sensor) and the tests.
"""

from __future__ import annotations

import ipaddress
import select
import socket
import struct
import time
from collections.abc import Callable, Sequence

import numpy as np

from weldctl.errors import ConfigError, DriverError

from .base import WrenchSample

# ---------------------------------------------------------------------------
# Protocol constants
# ---------------------------------------------------------------------------

RDT_PORT = 49152
RDT_HEADER = 0x1234

CMD_STOP = 0x0000
CMD_START = 0x0002
CMD_BIAS = 0x0042
CMD_FILTER = 0x0081
CMD_RATE = 0x0082

BIAS_ON = 0xFF
BIAS_OFF = 0x00

#: Low-pass corner frequency per filter code; None = no filtering.
FILTER_CORNER_HZ: dict[int, float | None] = {0: None, 1: 500.0, 2: 150.0, 3: 50.0, 4: 15.0, 5: 5.0, 6: 1.5}

#: The sensor's internal sample rate; the rate command divides it (rate_hz = 1000 / value).
BASE_RATE_HZ = 1000.0

REQUEST_LEN = 8
RECORD_LEN = 36

PACKING_UINT32 = "uint32"  # OnRobot: a proper big-endian uint32
PACKING_OPTOFORCE = "optoforce"  # OptoForce's own driver: [hi, lo, hi, lo] of the low 16 bits

_REQUEST = struct.Struct(">HHI")
_REQUEST_RAW = struct.Struct(">HH4B")
_RECORD = struct.Struct(">III6i")

_U32 = 1 << 32
_I32_MIN = -(1 << 31)
_I32_MAX = (1 << 31) - 1


# ---------------------------------------------------------------------------
# Pure codec
# ---------------------------------------------------------------------------


def encode_request(command: int, data: int = 0, packing: str = PACKING_UINT32) -> bytes:
    """8-byte RDT request. `packing` selects OnRobot's uint32 or OptoForce's [hi, lo, hi, lo] data field.

    Raises ValueError for an out-of-range command or data value or an unknown packing.
    """
    if not 0 <= command <= 0xFFFF:
        raise ValueError(f"RDT command {command:#x} does not fit 16 bits")
    if packing == PACKING_UINT32:
        if not 0 <= data < _U32:
            raise ValueError(f"RDT data {data} does not fit a uint32")
        return _REQUEST.pack(RDT_HEADER, command, data)
    if packing == PACKING_OPTOFORCE:
        if not 0 <= data <= 0xFFFF:
            raise ValueError(f"RDT data {data} does not fit the 16 bits the OptoForce packing carries")
        hi, lo = data >> 8, data & 0xFF
        return _REQUEST_RAW.pack(RDT_HEADER, command, hi, lo, hi, lo)
    raise ValueError(f"unknown RDT packing {packing!r}: expected {PACKING_UINT32!r} or {PACKING_OPTOFORCE!r}")


def decode_request(buf: bytes | bytearray | memoryview) -> tuple[int, int, str] | None:
    """(command, value, packing) of an RDT request, or None if it is not 8 bytes with header 0x1234.

    `value` is the low 16 bits of the data field, which is all the devices evidently read, so both
    packings decode to the same value. `packing` is a guess for diagnostics: "optoforce" when the two
    halves are equal and nonzero, else "uint32".
    """
    if len(buf) != REQUEST_LEN:
        return None
    header, command, data = _REQUEST.unpack_from(buf)
    if header != RDT_HEADER:
        return None
    high, low = data >> 16, data & 0xFFFF
    packing = PACKING_OPTOFORCE if high == low and low != 0 else PACKING_UINT32
    return command, low, packing


def encode_record(seq: int, ft_seq: int, status: int, counts: Sequence[int]) -> bytes:
    """36-byte RDT record. seq, ft_seq and status wrap modulo 2**32 as on the wire; counts are
    Fx Fy Fz Tx Ty Tz as int32 and raise ValueError when out of range (saturate before calling)."""
    if len(counts) != 6:
        raise ValueError(f"an RDT record carries 6 counts, got {len(counts)}")
    values = [int(c) for c in counts]
    if min(values) < _I32_MIN or max(values) > _I32_MAX:  # one C-level pass; then name the first culprit
        for c in values:
            if not _I32_MIN <= c <= _I32_MAX:
                raise ValueError(f"count {c} does not fit an int32")
    return _RECORD.pack(int(seq) % _U32, int(ft_seq) % _U32, int(status) % _U32, *values)


def decode_record(buf: bytes | bytearray | memoryview) -> tuple[int, ...] | None:
    """(seq, ft_seq, status, Fx, Fy, Fz, Tx, Ty, Tz) in raw counts, or None unless exactly 36 bytes."""
    if len(buf) != RECORD_LEN:
        return None
    return _RECORD.unpack_from(buf)


def counts_to_wrench(
    counts: Sequence[int], counts_per_n: float, counts_per_nm: float
) -> tuple[np.ndarray, np.ndarray]:
    """(force_n (3,), torque_nm (3,)) from the six raw counts."""
    c = np.asarray(counts, dtype=float)
    return c[:3] / counts_per_n, c[3:6] / counts_per_nm


def wrench_to_counts(
    force_n: Sequence[float], torque_nm: Sequence[float], counts_per_n: float, counts_per_nm: float
) -> list[int]:
    """Six int32 counts, rounded to nearest and saturated at the int32 limits (as a sensor ADC clips)."""
    # _saturate_i32 written out inline: this runs for every record the emulator sends (1 kHz per sensor).
    return [0 if (x := v * counts_per_n) != x else _I32_MAX if x >= _I32_MAX else _I32_MIN if x <= _I32_MIN
            else int(round(x)) for v in force_n[:3]] \
        + [0 if (x := v * counts_per_nm) != x else _I32_MAX if x >= _I32_MAX else _I32_MIN if x <= _I32_MIN
           else int(round(x)) for v in torque_nm[:3]]


def _saturate_i32(x: float) -> int:
    if x != x:  # NaN: a sensor cannot report it; zero is the neutral count
        return 0
    if x >= _I32_MAX:
        return _I32_MAX
    if x <= _I32_MIN:
        return _I32_MIN
    return int(round(x))


def seq_diff(seq: int, last: int) -> int:
    """int32(seq - last): the signed distance between two wrapping 32-bit sequence numbers."""
    d = (seq - last) % _U32
    return d - _U32 if d > _I32_MAX else d


def rate_divisor(rate_hz: float) -> int:
    """Value of the rate command for `rate_hz` (1000 / rate, rounded); ValueError outside 1..65535."""
    if not rate_hz > 0:
        raise ValueError(f"rate_hz = {rate_hz} must be positive")
    div = int(round(BASE_RATE_HZ / rate_hz))
    if not 1 <= div <= 0xFFFF:
        raise ValueError(f"rate_hz = {rate_hz} gives divisor {div}, outside 1..65535 (rate 0.0153..1000 Hz)")
    return div


# ---------------------------------------------------------------------------
# Driver
# ---------------------------------------------------------------------------

#: A sequence jump further back than this is a sensor restart, not a late datagram.
RESTART_BACKJUMP = 1000
#: Consecutive stale records with this many distinct ascending sequence numbers are a restarted stream.
RESTART_STALE_RUN = 3

_RX_BUF_LEN = 2048  # larger than any valid datagram, so an oversized one shows its length and is dropped
#: Bound on datagrams taken per read(), so a flood cannot hold the cycle; more than a socket buffer holds.
MAX_DATAGRAMS_PER_READ = 1024

_COUNTER_KEYS = (
    "received",
    "accepted",
    "dropped_length",
    "foreign_source",
    "stale",
    "gaps",
    "restarts",
    "status_errors",
    "socket_errors",
)


class OptoForceSensor:
    """RDT UDP client for an OptoForce HEX / OnRobot HEX / ATI Net F/T sensor.

    Sequence rule (see `ingest`): with d = int32(seq - last accepted seq),
    d >= 1 is accepted (d - 1 counts as gap), d < 1 is stale and dropped, except that a sensor restart
    is detected, counted and resynchronised on (the record is accepted and becomes the new reference)
    when d < -RESTART_BACKJUMP, or when consecutive stale records (no accepted one between them) reach
    RESTART_STALE_RUN distinct ascending sequence numbers: a stream that restarted at a low number such
    as 1. A stale duplicate or a swapped pair never forms such a run, because every accepted record
    ends it.
    A nonzero status word latches in `status_latched` (first cause wins); the sample is still returned.
    """

    def __init__(
        self,
        address: str,
        port: int = RDT_PORT,
        counts_per_n: float = 10000.0,
        counts_per_nm: float = 100000.0,
        rate_hz: float = 1000.0,
        filter_code: int = 0,
        hardware_bias: bool = False,
        local_port: int = 0,
        clock: Callable[[], float] = time.monotonic,
        start_retries: int = 5,
        start_timeout_s: float = 0.5,
        packing: str = PACKING_UINT32,
    ) -> None:
        """Validate the settings; nothing touches the network until open(). Not real-time safe."""
        if not 0 < port <= 0xFFFF:
            raise ConfigError(f"sensor port = {port} must be in 1..65535")
        if not 0 <= local_port <= 0xFFFF:
            raise ConfigError(f"sensor local_port = {local_port} must be in 0..65535")
        if not counts_per_n > 0 or not counts_per_nm > 0:
            raise ConfigError(
                f"sensor counts_per_n = {counts_per_n}, counts_per_nm = {counts_per_nm} must be positive"
            )
        try:
            self._rate_div = rate_divisor(rate_hz)
        except ValueError as exc:
            raise ConfigError(f"sensor {exc}") from exc
        if filter_code not in FILTER_CORNER_HZ:
            raise ConfigError(f"sensor filter_code = {filter_code} must be in 0..6")
        if start_retries < 1:
            raise ConfigError(f"sensor start_retries = {start_retries} must be at least 1")
        if not start_timeout_s > 0:
            raise ConfigError(f"sensor start_timeout_s = {start_timeout_s} must be positive")
        if packing not in (PACKING_UINT32, PACKING_OPTOFORCE):
            raise ConfigError(
                f"sensor packing = {packing!r} must be {PACKING_UINT32!r} or {PACKING_OPTOFORCE!r}"
            )
        self.address = address
        self.port = port
        self.counts_per_n = float(counts_per_n)
        self.counts_per_nm = float(counts_per_nm)
        self._wrench_scale = np.array([self.counts_per_n] * 3 + [self.counts_per_nm] * 3)
        self.rate_hz = BASE_RATE_HZ / self._rate_div
        self.filter_code = filter_code
        self.hardware_bias = hardware_bias
        self.local_port = local_port
        self.start_retries = start_retries
        self.start_timeout_s = float(start_timeout_s)
        self.packing = packing
        self._clock = clock

        self._sock: socket.socket | None = None
        self._peer: tuple | None = None  # (host, port) as recvfrom reports it
        self._buf = bytearray(_RX_BUF_LEN)
        self._view = memoryview(self._buf)
        self._counters = dict.fromkeys(_COUNTER_KEYS, 0)
        self._reset_stream_state()
        self._status_latched = 0

    # -- lifecycle ------------------------------------------------------------------------------------

    def open(self) -> None:
        """Bind, send the start sequence and resend it until data flows. Blocks up to
        start_retries * start_timeout_s; raises DriverError naming the address. Not real-time safe."""
        if self._sock is not None:
            return
        where = f"{self.address}:{self.port}"
        try:
            infos = socket.getaddrinfo(self.address, self.port, type=socket.SOCK_DGRAM)
        except (socket.gaierror, UnicodeError) as exc:
            raise DriverError(f"F/T sensor {where}: cannot resolve address: {exc}") from exc
        # IPv4 first: "localhost" may resolve to ::1 first while sensors and the emulator speak IPv4.
        infos.sort(key=lambda info: info[0] != socket.AF_INET)
        family, _, _, _, sockaddr = infos[0]
        # Talking to a loopback sensor (the simulated cell) binds loopback too, so nothing listens outside.
        bind_host = _loopback_for(family) if _is_loopback(sockaddr[0]) else ""
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((bind_host, self.local_port))
            sock.setblocking(False)
        except OSError as exc:
            sock.close()
            raise DriverError(
                f"F/T sensor {where}: cannot bind local UDP port {self.local_port}: {exc}"
            ) from exc
        self._sock = sock
        self._peer = tuple(sockaddr[:2])
        self._sockaddr = sockaddr
        self._reset_stream_state()
        try:
            for _ in range(self.start_retries):
                self._send_start_sequence()
                if self._wait_for_data(self.start_timeout_s):
                    return
        except OSError as exc:
            self.close()
            raise DriverError(f"F/T sensor {where}: sending the start sequence failed: {exc}") from exc
        self.close()
        raise DriverError(
            f"F/T sensor {where}: no data after {self.start_retries} start attempts "
            f"({self.start_timeout_s:g} s each)"
        )

    def close(self) -> None:
        """Send stop (best effort) and close the socket. Idempotent; not real-time safe."""
        if self._sock is None:
            return
        try:
            self._sock.sendto(encode_request(CMD_STOP, 0, self.packing), self._sockaddr)
        except OSError:
            # stop is best effort (UDP may lose it anyway); closing must still succeed
            self._counters["socket_errors"] += 1
        self._sock.close()
        self._sock = None

    def __enter__(self) -> OptoForceSensor:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- cyclic ---------------------------------------------------------------------------------------

    def read(self) -> WrenchSample | None:
        """Drain the socket and return the newest valid sample not returned before, else None.

        Real-time safe: never blocks (non-blocking recv_into a preallocated buffer until EAGAIN, at most
        MAX_DATAGRAMS_PER_READ per call); malformed, foreign and stale datagrams are counted and dropped,
        never raised. Raises DriverError only when called on a closed sensor (a programming error).
        """
        sock = self._sock
        if sock is None:
            raise DriverError(f"F/T sensor {self.address}:{self.port}: read() before open()")
        self._drain(sock)
        if not self._fresh:
            return None
        self._fresh = False
        # One array for the six values (the same IEEE quotients as two), frozen before its two views are
        # taken, so they are read-only too: the sample is frozen, since consumers share it.
        wrench = np.array(self._last_counts, dtype=float)
        wrench /= self._wrench_scale
        wrench.flags.writeable = False
        force_n = wrench[0:3]
        torque_nm = wrench[3:6]
        return WrenchSample(
            t_s=self._last_t_s,
            seq=self._last_seq,
            ft_seq=self._last_ft_seq,
            status=self._last_status,
            force_n=force_n,
            torque_nm=torque_nm,
        )

    def ingest(self, data: bytes | bytearray | memoryview, source: tuple) -> bool:
        """Apply one datagram as if received from `source`; True if it became the newest sample.

        Real-time safe. Every datagram lands in exactly one of accepted, dropped_length,
        foreign_source or stale, so received == accepted + dropped_length + foreign_source + stale.
        """
        counters = self._counters
        counters["received"] += 1
        peer = self._peer
        if peer is not None and source != peer and tuple(source[:2]) != peer:  # IPv6 sources carry 4 fields
            counters["foreign_source"] += 1
            return False
        if len(data) != RECORD_LEN:
            counters["dropped_length"] += 1
            return False
        seq, ft_seq, status, *counts = _RECORD.unpack_from(data)
        last = self._last_seq
        if last is not None:
            d = seq_diff(seq, last)
            if d >= 1:
                counters["gaps"] += d - 1
            elif d < -RESTART_BACKJUMP or self._extends_stale_run(seq):
                counters["restarts"] += 1
            else:
                counters["stale"] += 1
                return False
        self._stale_run = 0
        counters["accepted"] += 1
        if status != 0:
            counters["status_errors"] += 1
            if self._status_latched == 0:
                self._status_latched = status
        self._last_seq = seq
        self._last_ft_seq = ft_seq
        self._last_status = status
        self._last_counts = counts
        self._last_t_s = self._clock()
        self._fresh = True
        return True

    # -- diagnostics ----------------------------------------------------------------------------------

    def counters(self) -> dict[str, int]:
        """Snapshot of the datagram counters (plain ints). Real-time safe."""
        return dict(self._counters)

    @property
    def status_latched(self) -> int:
        """First nonzero status word seen since construction or the last clear, 0 if none.
        Real-time safe."""
        return self._status_latched

    def clear_status_latch(self) -> None:
        """Forget the latched status (operator acknowledgement). Real-time safe."""
        self._status_latched = 0

    @property
    def last_seq(self) -> int | None:
        """RDT sequence of the newest accepted record (the resynchronisation reference), None before any.
        Real-time safe."""
        return self._last_seq

    @property
    def local_address(self) -> tuple | None:
        """(host, port) the socket is bound to, None when closed. Real-time safe."""
        return None if self._sock is None else self._sock.getsockname()[:2]

    def fileno(self) -> int:
        """Socket descriptor, so a non-real-time caller (the CLI) can select() on it."""
        if self._sock is None:
            raise DriverError(f"F/T sensor {self.address}:{self.port}: not open")
        return self._sock.fileno()

    # -- internals ------------------------------------------------------------------------------------

    def _reset_stream_state(self) -> None:
        self._last_seq: int | None = None
        self._last_ft_seq = 0
        self._last_status = 0
        self._last_counts: list[int] = [0] * 6
        self._last_t_s = 0.0
        self._fresh = False
        self._stale_run = 0
        self._stale_run_seq = 0

    def _extends_stale_run(self, seq: int) -> bool:
        """Count distinct ascending sequence numbers among consecutive stale records; True once there
        are RESTART_STALE_RUN of them. Duplicates and swapped pairs inside the run neither extend nor
        break it, so a restarted stream that also reorders still resynchronises."""
        if self._stale_run == 0:
            self._stale_run = 1
            self._stale_run_seq = seq
        elif seq_diff(seq, self._stale_run_seq) >= 1:
            self._stale_run += 1
            self._stale_run_seq = seq
        return self._stale_run >= RESTART_STALE_RUN

    def _drain(self, sock: socket.socket) -> None:
        view = self._view
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                n, source = sock.recvfrom_into(self._buf)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # e.g. ECONNREFUSED from an ICMP error: count it and stop this drain, the next read retries
                self._counters["socket_errors"] += 1
                return
            self.ingest(view[:n], source)

    def _send_start_sequence(self) -> None:
        # Bias off is sent explicitly, so a tare left on by a previous client does not persist.
        bias = BIAS_ON if self.hardware_bias else BIAS_OFF
        for command, data in (
            (CMD_RATE, self._rate_div),
            (CMD_FILTER, self.filter_code),
            (CMD_BIAS, bias),
            (CMD_START, 0),
        ):
            self._sock.sendto(encode_request(command, data, self.packing), self._sockaddr)

    def _wait_for_data(self, timeout_s: float) -> bool:
        """Block up to timeout_s (wall time) until one valid record has been accepted."""
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return False
            readable, _, _ = select.select([self._sock], [], [], remaining)
            if readable:
                self._drain(self._sock)
                if self._fresh:
                    return True


RdtSensor = OptoForceSensor


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.split("%", 1)[0]).is_loopback
    except ValueError:
        return False


def _loopback_for(family: int) -> str:
    return "::1" if family == socket.AF_INET6 else "127.0.0.1"
