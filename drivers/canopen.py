"""CANopen CiA 402 CSP master for one robot's axes on one bus: SDO/PDO setup, enable, cyclic read/write/sync.

Setup (`open`, `enable`, `fault_reset`) may block and uses the `canopen` library for NMT, SDO and PDO
configuration. The cycle (`read`, `write`, `sync`, `quick_stop`) is real-time safe and thread-free:
during the cycle no canopen Notifier thread runs (it is stopped at the end of `open`), frames are read
non-blockingly with `bus.recv(timeout=0)` in `read()`, and RPDOs then one SYNC go out in `sync()` from
weldctl's own timed loop. canopen's `sync.start()` / `rpdo.start()` periodic tasks are never used:
they are unsynchronised threads (PROTOCOLS.md section 2).

Over socketcand the group builds a `SocketcandBatchBus` (python-can's client plus a batched send and a
bulk, select-free receive), so one cycle costs one `sendall` and, per read, one or two `recv` calls
instead of one syscall per frame; the bytes on the wire are the same.
"""

from __future__ import annotations

import binascii
import re
import select
import socket
import struct
import threading
import time
from collections.abc import Callable, Sequence

import numpy as np

from weldctl.drivers.base import AxisCommand, AxisFeedback
from weldctl.drivers.cia402 import (
    CW_QUICK_STOP,
    decode_state,
    rad_to_counts,
)
from weldctl.drivers.cia402_group import Cia402Group
from weldctl.errors import ConfigError, DriverError

SYNC_ID = 0x080
FRAME_BITS_OVERHEAD = 55  # worst-case bit-stuffed standard frame: 55 + 10 n bits (PROTOCOLS.md)
FRAME_BITS_PER_BYTE = 10
DEFAULT_LOAD_LIMIT = 0.6

_RPDO_FMT = struct.Struct("<Hi")  # controlword, target position (lean CSP RPDO1, 6 bytes)
_TPDO_FMT = struct.Struct("<Hi")  # statusword, position actual value (lean CSP TPDO1, 6 bytes)
_AGE_MAX = np.iinfo(np.uint32).max
_STATE_OF_STATUSWORD: dict[int, int] = {}  # decode_state() memo, shared by every group
_HEX = tuple(f"{b:x}" for b in range(256))  # python-can writes each data byte as unpadded lower-case hex
_RECV_CHUNK = 65536
# One `< frame ID SECS.USECS HEXDATA >` element as socketcand (and weldctl.sim.socketcand) writes it.
_FRAME_RE = re.compile(rb"< frame ([0-9A-Fa-f]{1,8}) ([0-9]+\.[0-9]+) ((?:[0-9A-Fa-f]{2})*) >")
_MAX_ELEMENT_CHARS = 200  # as python-can's client: an unterminated `< ... >` longer than this is dropped


def socketcand_send_element(arbitration_id: int, data, is_extended: bool = False, dlc: int | None = None) -> str:
    """The `< send ID LEN B0 B1 .. >` text python-can 4.6's socketcand client writes for one frame
    (`convert_can_message_to_ascii_message`: id %03X / %08X, LEN = dlc in %X, then data[:dlc] as %x
    joined by spaces, so a frame without data ends in two spaces). RT-safe (one string)."""
    length = len(data) if dlc is None else int(dlc)
    ident = f"{arbitration_id & 0x1FFFFFFF:08X}" if is_extended else f"{arbitration_id & 0x7FF:03X}"
    return f"< send {ident} {length:X} {' '.join([_HEX[b] for b in data[:length]])} >"


def _socketcand_bus_class():
    """SocketcandBatchBus, built on first use so importing this module does not import python-can."""
    global _BATCH_BUS
    if _BATCH_BUS is not None:
        return _BATCH_BUS
    import can
    from can.interfaces.socketcand.socketcand import SocketCanDaemonBus

    class SocketcandBatchBus(SocketCanDaemonBus):
        """python-can 4.6's socketcand client with a cheaper cycle path; handshake and send format unchanged.

        - `send_batch(msgs)` writes the `< send .. >` elements of several frames with ONE `sendall`
          (python-can's `send` is one `sendall` per frame: a loopback TCP round through the kernel each).
          socketcand's `receive_command()` (socketcand.c) reads into a command buffer and, through its
          `more_elements` flag, hands out every complete `< .. >` in it before reading again, so several
          in one segment are fine; `weldctl.sim.socketcand` parses its buffer the same way.
        - `recv_frames(max_frames)` returns raw `(arbitration_id, data, is_extended, is_error)` tuples
          without building can.Message objects, and with a zero timeout reads with MSG_DONTWAIT instead
          of a select() before each recv. `_recv_internal` uses the same buffer and parser, so
          `recv()` (canopen's Notifier during setup) and `recv_frames()` can be mixed.
        - Elements that are not frames (`< ok >`, `< echo >`, `< error unknown command >`) are counted in
          `counters["malformed"]` and dropped; python-can's parser raised CanError on the last one.

        Reaches python-can's socket through its name-mangled attribute `_SocketCanDaemonBus__socket`
        (python-can 4.6); the constructor fails with a clear error if that changes. Real-time safe:
        `send_batch` and `recv_frames` with timeout 0 (neither blocks on an idle socket).
        """

        def __init__(self, channel, host, port, tcp_tune=False, can_filters=None, **kwargs):
            super().__init__(channel, host, port, tcp_tune=tcp_tune, can_filters=can_filters, **kwargs)
            sock = getattr(self, "_SocketCanDaemonBus__socket", None)
            if not isinstance(sock, socket.socket):
                super().shutdown()
                raise can.CanInitializationError(
                    f"python-can {can.__version__}: socketcand client has no _SocketCanDaemonBus__socket")
            self._sock = sock
            self._quickack = bool(getattr(self, "_SocketCanDaemonBus__tcp_tune", False))
            self._rxbuf = bytearray()
            self._rx: list[tuple[int, bytes, bool, bool, float]] = []
            self._rx_head = 0
            self._chunk_full = False
            self.counters = {"malformed": 0, "recv_calls": 0, "send_calls": 0}
            self.peer_closed = False

        # ---------------------------------------------------------------- send
        def send(self, msg, timeout=None):
            """Transmit one frame (python-can's format). RT-safe as python-can's own send."""
            self.send_batch((msg,))

        def send_batch(self, msgs) -> None:
            """Transmit several frames, in order, with one sendall. Raises can.CanOperationError (from the
            OSError) if the socket fails. RT-safe."""
            self.send_encoded(self.encode_batch(msgs))

        @staticmethod
        def encode_batch(msgs) -> bytes:
            """The `< send .. >` elements of msgs, in order, as send_batch writes them. RT-safe."""
            return "".join([socketcand_send_element(m.arbitration_id, m.data, m.is_extended_id, m.dlc)
                            for m in msgs]).encode("ascii")

        def send_encoded(self, data: bytes) -> None:
            """One sendall of bytes from encode_batch (several batches may be joined). RT-safe."""
            try:
                self._sock.sendall(data)
                if self._quickack:
                    self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
            except OSError as e:
                raise can.CanOperationError(f"socketcand send failed: {e}") from e
            self.counters["send_calls"] += 1

        # ---------------------------------------------------------------- receive
        def _fill(self, timeout) -> None:
            """Read what the socket holds (waiting up to `timeout`; None = forever) and parse every complete
            element into the frame list."""
            sock = self._sock
            try:
                if timeout is not None and timeout <= 0:
                    chunk = sock.recv(_RECV_CHUNK, socket.MSG_DONTWAIT)
                else:
                    ready, _, _ = select.select([sock], [], [], timeout)
                    if not ready:
                        self._chunk_full = False
                        return
                    chunk = sock.recv(_RECV_CHUNK)
            except (BlockingIOError, InterruptedError):
                self._chunk_full = False
                return
            except OSError as e:
                self._chunk_full = False
                raise can.CanOperationError(f"socketcand receive failed: {e}") from e
            self.counters["recv_calls"] += 1
            self._chunk_full = len(chunk) == _RECV_CHUNK
            if not chunk:
                self.peer_closed = True  # python-can returns "nothing" here too; the caller sees silence
                return
            if self._quickack:
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_QUICKACK, 1)
            buf = self._rxbuf
            buf += chunk
            end = buf.rfind(b">")
            if end < 0:
                start = buf.find(b"<")
                if start < 0 or len(buf) - start > _MAX_ELEMENT_CHARS:
                    self.counters["malformed"] += 1
                    buf.clear()
                elif start:
                    del buf[:start]
                return
            block = bytes(buf[:end + 1])
            del buf[:end + 1]  # what follows the last `>` is the start of the next element
            # Fast path, one regex pass in C: every element of the block is a well-formed frame.
            frames = _FRAME_RE.findall(block)
            n = len(frames)
            if n == block.count(b">") == block.count(b"<"):
                self._rx.extend([(int(i, 16), binascii.unhexlify(h), len(i) != 3, False, float(t))
                                 for i, t, h in frames])
                return
            pos = 0
            while True:
                start = block.find(b"<", pos)
                if start < 0:
                    break
                stop = block.find(b">", start)
                if start > pos:
                    self.counters["malformed"] += 1  # junk between elements
                self._parse(block[start + 1:stop])
                pos = stop + 1
            if pos < len(block):
                self.counters["malformed"] += 1  # junk after the last element

        def _parse(self, element: bytes) -> None:
            tokens = element.split()
            try:
                kind = tokens[0]
                if kind == b"frame" and len(tokens) in (3, 4):
                    data = binascii.unhexlify(tokens[3]) if len(tokens) == 4 else b""
                    self._rx.append((int(tokens[1], 16), data, len(tokens[1]) != 3, False, float(tokens[2])))
                    return
                if kind == b"error" and len(tokens) >= 3:
                    # As python-can: socketcand's error frame carries no detail; one zero data byte.
                    self._rx.append((int(tokens[1], 16) & 0x1FFFFFFF, b"\x00", True, True, float(tokens[2])))
                    return
            except (IndexError, ValueError, binascii.Error):
                pass
            self.counters["malformed"] += 1

        def recv_frames(self, max_frames: int, timeout: float = 0.0) -> list:
            """Up to `max_frames` received frames as `(arbitration_id, data, is_extended, is_error,
            timestamp_s)`, oldest first, reading the socket until it is empty (or the limit is reached);
            with timeout 0 never blocks. Bus filters, if any were set, are applied. RT-safe with timeout 0
            (allocates only the returned list and the frames' tuples)."""
            out: list = []
            filled = False
            rx = self._rx
            while len(out) < max_frames:
                head = self._rx_head
                if head < len(rx):
                    take = rx[head:head + max_frames - len(out)]
                    self._rx_head = head + len(take)
                    if self._rx_head == len(rx):
                        rx.clear()
                        self._rx_head = 0
                    if self._filters is not None:
                        take = [f for f in take if self._matches_filters(can.Message(
                            arbitration_id=f[0], data=f[1], is_extended_id=f[2], is_error_frame=f[3]))]
                    out += take
                    continue
                if filled and not self._chunk_full:
                    break  # the last read took everything the socket held
                self._fill(0.0 if filled else timeout)
                filled = True
            return out

        def fileno(self) -> int:
            """The TCP socket's descriptor, for a caller that select()s on several buses (python-can's
            client has none)."""
            return self._sock.fileno()

        def pending(self) -> bool:
            """True if frames were parsed but not yet taken (recv_frames() returns them without a read)."""
            return self._rx_head < len(self._rx)

        def _pop(self):
            rx = self._rx
            if self._rx_head >= len(rx):
                return None
            item = rx[self._rx_head]
            self._rx_head += 1
            if self._rx_head == len(rx):
                rx.clear()
                self._rx_head = 0
            return item

        def _recv_internal(self, timeout):
            item = self._pop()
            if item is None:
                self._fill(timeout)
                item = self._pop()
                if item is None:
                    return None, False
            arb, data, ext, err, stamp = item
            msg = can.Message(timestamp=stamp, arbitration_id=arb, data=bytearray(data), dlc=len(data),
                              is_extended_id=ext, is_error_frame=err, is_rx=True)
            msg.channel = self.channel
            return msg, False

    _BATCH_BUS = SocketcandBatchBus
    return SocketcandBatchBus


_BATCH_BUS = None


def make_socketcand_bus(channel: str, host: str, port: int, tcp_tune: bool = True):
    """A connected `SocketcandBatchBus` (see `_socketcand_bus_class`). Blocks (connect + handshake)."""
    return _socketcand_bus_class()(channel=channel, host=host, port=port, tcp_tune=tcp_tune)


def frame_bits(n_data_bytes: int) -> int:
    """Worst-case length in bits of one bit-stuffed standard CAN frame with n data bytes."""
    return FRAME_BITS_OVERHEAD + FRAME_BITS_PER_BYTE * int(n_data_bytes)


def drive_cycle_time_s(bitrate: float, rpdo_bytes: int = 6, tpdo_bytes: int = 6) -> float:
    """Bus time one drive costs per cycle (its RPDO and its TPDO), in seconds."""
    return (frame_bits(rpdo_bytes) + frame_bits(tpdo_bytes)) / float(bitrate)


def bus_load_fraction(n_drives: int, period_s: float, bitrate: float, rpdo_bytes: int = 6,
                      tpdo_bytes: int = 6) -> float:
    """Estimated bus load of one CSP cycle: one SYNC plus one RPDO and one TPDO per drive, over period_s.

    Heartbeats (65 bits every heartbeat period per node) and EMCY are left out: below 1 % at 10 ms.
    """
    bits = frame_bits(0) + n_drives * (frame_bits(rpdo_bytes) + frame_bits(tpdo_bytes))
    return bits / float(bitrate) / float(period_s)


def check_bus_load(bus_name: str, n_drives: int, period_s: float, bitrate: float,
                   limit: float = DEFAULT_LOAD_LIMIT, rpdo_bytes: int = 6, tpdo_bytes: int = 6) -> float:
    """Return the estimated load, or raise ConfigError naming the bus if it is above `limit`."""
    load = bus_load_fraction(n_drives, period_s, bitrate, rpdo_bytes, tpdo_bytes)
    if load > limit:
        raise ConfigError(
            f"bus {bus_name}: estimated load {100 * load:.1f} % ({n_drives} drives, {period_s * 1e3:g} ms "
            f"cycle, {bitrate / 1e3:g} kbit/s) above limit {100 * limit:.1f} %: use one bus per robot")
    return load


def master_object_dictionary():
    """The slice of a CiA 402 drive's object dictionary the master configures (PDO1 and CSP objects)."""
    from canopen import objectdictionary as odm
    from canopen.objectdictionary import datatypes as dt

    def var(name, index, sub, data_type, access="rw"):
        v = odm.ODVariable(name, index, sub)
        v.data_type = data_type
        v.access_type = access
        return v

    od = odm.ObjectDictionary()
    for comm, mapping, label in ((0x1400, 0x1600, "RPDO1"), (0x1800, 0x1A00, "TPDO1")):
        rec = odm.ODRecord(f"{label} communication parameter", comm)
        rec.add_member(var("Highest sub-index supported", comm, 0, dt.UNSIGNED8, "ro"))
        rec.add_member(var("COB-ID", comm, 1, dt.UNSIGNED32))
        rec.add_member(var("Transmission type", comm, 2, dt.UNSIGNED8))
        od.add_object(rec)
        rec = odm.ODRecord(f"{label} mapping parameter", mapping)
        rec.add_member(var("Number of mapped objects", mapping, 0, dt.UNSIGNED8))
        for s in range(1, 9):
            rec.add_member(var(f"Mapped object {s}", mapping, s, dt.UNSIGNED32))
        od.add_object(rec)
    od.add_object(var("Controlword", 0x6040, 0, dt.UNSIGNED16))
    od.add_object(var("Statusword", 0x6041, 0, dt.UNSIGNED16, "ro"))
    od.add_object(var("Target position", 0x607A, 0, dt.INTEGER32))
    od.add_object(var("Position actual value", 0x6064, 0, dt.INTEGER32, "ro"))
    return od


class CanopenServoGroup(Cia402Group):
    """CSP master for one robot's CiA 402 drives on one CAN bus (python-can `interface` + `channel`).

    `counts_per_rad` (n,) and `offset_counts` (n,) scale joint rad to encoder counts. `bus` injects a
    python-can Bus (tests); otherwise `open()` creates one (`host`/`port` for socketcand) and `close()`
    shuts it down. `heartbeat_ms` is both the drives' producer period (0x1017) and the master's own
    heartbeat period; the drives watch the master with a consumer time (0x1016) of
    `heartbeat_consumer_ms` (default 3 heartbeat periods) and apply 0x6007 = 3 (quick stop) on loss.
    """

    def __init__(self, channel: str, interface: str, node_ids: Sequence[int], counts_per_rad,
                 period_s: float = 0.005, bitrate: int = 1_000_000, host: str | None = None,
                 port: int | None = None, heartbeat_ms: int = 10, heartbeat_consumer_ms: int | None = None,
                 master_node_id: int = 0x7F, offset_counts=None, axis_names: Sequence[str] | None = None,
                 clock: Callable[[], float] = time.monotonic, sleep: Callable[[float], None] = time.sleep,
                 bus=None, sdo_timeout_s: float = 0.5, bootup_timeout_s: float = 2.0,
                 load_limit: float = DEFAULT_LOAD_LIMIT):
        self.channel = str(channel)
        self.interface = interface
        self.node_ids = tuple(int(n) for n in node_ids)
        n = len(self.node_ids)
        if n == 0 or len(set(self.node_ids)) != n or not all(1 <= i <= 127 for i in self.node_ids):
            raise ConfigError(f"bus {self.channel}: node ids {self.node_ids} must be distinct, in 1..127")
        if master_node_id in self.node_ids or not 1 <= master_node_id <= 127:
            raise ConfigError(
                f"bus {self.channel}: master node id {master_node_id} clashes or is not in 1..127")
        self.counts_per_rad = np.asarray(counts_per_rad, dtype=np.float64).reshape(n)
        if not np.all(np.abs(self.counts_per_rad) > 0):
            raise ConfigError(f"bus {self.channel}: counts_per_rad {self.counts_per_rad} must be non-zero")
        self.offset_counts = (np.zeros(n) if offset_counts is None
                              else np.asarray(offset_counts, dtype=np.float64).reshape(n))
        self._cpr_list = self.counts_per_rad.tolist()
        self._offset_list = self.offset_counts.tolist()
        self._quick_stop_cws = [CW_QUICK_STOP] * n
        self.axis_names = (tuple(axis_names) if axis_names is not None
                           else tuple(f"node{i}" for i in self.node_ids))
        self.period_s = float(period_s)
        self.bitrate = int(bitrate)
        self.host, self.port = host, port
        self.heartbeat_ms = int(heartbeat_ms)
        self.heartbeat_consumer_ms = int(heartbeat_consumer_ms or 3 * self.heartbeat_ms)
        # The master's heartbeat goes out with the first SYNC at least heartbeat_ms minus half a cycle after the
        # last one: compared with the full heartbeat_ms, a cycle a few microseconds early would wait for the next
        # one, and the drives would see 15 ms gaps where 10 ms were configured, half their consumer margin gone.
        self._hb_due_s = max(0.0, self.heartbeat_ms * 1e-3 - 0.5 * float(period_s))
        self.master_node_id = int(master_node_id)
        self.clock, self.sleep = clock, sleep
        self.sdo_timeout_s = sdo_timeout_s
        self.bootup_timeout_s = bootup_timeout_s
        self.bus_load = check_bus_load(self.channel, n, self.period_s, self.bitrate, load_limit)

        self._bus = bus
        self._own_bus = bus is None
        self._network = None
        self._opened = False
        self._enabled = False
        self._closed = False
        self._quick_stop = False
        self.fb = AxisFeedback.empty(n)
        self._pos_counts = np.zeros(n, dtype=np.int64)
        self._cmd_counts = np.zeros(n, dtype=np.int64)
        self._last_cw = np.zeros(n, dtype=np.uint16)
        self._hb_t = np.full(n, -np.inf)
        self._last_master_hb_t = -np.inf
        self.counters = {"rx_frames": 0, "rx_malformed": 0, "rx_ignored": 0, "tx_errors": 0, "cycles": 0}
        self._route: dict[int, tuple[int, int]] = {}
        for i, nid in enumerate(self.node_ids):
            self._route[0x180 + nid] = (0, i)  # TPDO1
            self._route[0x080 + nid] = (1, i)  # EMCY
            self._route[0x700 + nid] = (2, i)  # heartbeat
            self._route[0x580 + nid] = (3, i)  # SDO response (setup only)
        self._rpdo_msgs = []
        self._sync_msg = None
        self._hb_msg = None
        self._batch: tuple = ()
        self._tx: bytes | None = None  # the cycle's RPDOs + SYNC as socket text (socketcand), see _encode
        self._hb_tx = b""

    # ------------------------------------------------------------------ setup
    def _make_bus(self):
        import can

        if self.interface == "socketcand":
            # tcp_tune: TCP_NODELAY, so a cycle's segment never waits behind Nagle for the last ACK.
            return make_socketcand_bus(self.channel, self.host, self.port, tcp_tune=True)
        return can.Bus(interface=self.interface, channel=self.channel, bitrate=self.bitrate)

    def open(self) -> None:
        """NMT reset communication, SDO configuration of every drive, NMT start. Blocks; not RT-safe.

        Per drive, in this order: 0x6060 = 8 (CSP), 0x60C2 = (5, -3) for a 5 ms period (the period in
        ms), 0x1006 = period in us (enables the drive's SYNC watchdog), RPDO1 = 0x6040 + 0x607A and
        TPDO1 = 0x6041 + 0x6064 with transmission type 1, 0x1017 producer heartbeat, 0x1016:1 consumer
        heartbeat of the master, 0x6007 = 3, 0x605A = 2; then NMT start. Raises DriverError naming the
        bus, node and object.
        """
        if self._opened:
            return
        if self._closed:
            raise DriverError(f"bus {self.channel}: servo group already closed")
        import can
        import canopen

        try:
            if self._bus is None:
                self._bus = self._make_bus()
        except (can.CanError, OSError, ValueError, TimeoutError) as e:
            raise DriverError(f"bus {self.channel}: cannot open {self.interface} bus: {e}") from e
        self._build_messages()
        network = canopen.Network(self._bus)
        # Short notifier cycle: stopping it at the end of open() joins the thread within ~20 ms.
        network.notifier = can.Notifier(self._bus, network.listeners, 0.02)
        self._network = network
        try:
            nodes = []
            for nid in self.node_ids:
                node = canopen.RemoteNode(nid, master_object_dictionary())
                network.add_node(node)
                node.sdo.RESPONSE_TIMEOUT = self.sdo_timeout_s
                nodes.append(node)
            for node in nodes:
                self._reset_communication(node)
            for node in nodes:
                self._configure(node)
            for node in nodes:
                network.send_message(0x000, bytes([0x01, node.id]))
        except DriverError:
            self._stop_notifier()
            raise
        except (can.CanError, OSError) as e:
            self._stop_notifier()
            raise DriverError(f"bus {self.channel}: bus failed during setup: {e}") from e
        self._stop_notifier()
        self._opened = True
        self.read()

    def _stop_notifier(self) -> None:
        if self._network is not None and self._network.notifier is not None:
            self._network.notifier.stop(1.0)
            self._network.notifier = None

    def _reset_communication(self, node) -> None:
        booted = threading.Event()

        def on_bootup(can_id, data, timestamp):
            if len(data) == 1 and data[0] == 0x00:
                booted.set()

        self._network.subscribe(0x700 + node.id, on_bootup)
        try:
            self._network.send_message(0x000, bytes([0x82, node.id]))
            if not booted.wait(self.bootup_timeout_s):
                raise DriverError(f"bus {self.channel}: drive node {node.id} sent no boot-up within "
                                  f"{self.bootup_timeout_s:g} s after NMT reset communication")
        finally:
            self._network.unsubscribe(0x700 + node.id, on_bootup)

    def _configure(self, node) -> None:
        from canopen.sdo.exceptions import SdoError

        nid = node.id
        period_ms = self.period_s * 1e3
        if abs(period_ms - round(period_ms)) > 1e-9 or not 1 <= round(period_ms) <= 255:
            raise ConfigError(
                f"bus {self.channel}: period {self.period_s} s is not a whole number of ms in 1..255")
        steps = [
            (0x6060, 0, struct.pack("<b", 8)),
            (0x60C2, 1, struct.pack("<B", round(period_ms))),
            (0x60C2, 2, struct.pack("<b", -3)),
            (0x1006, 0, struct.pack("<I", round(self.period_s * 1e6))),
        ]
        post = [
            (0x1017, 0, struct.pack("<H", self.heartbeat_ms)),
            (0x1016, 1, struct.pack("<I", (self.master_node_id << 16) | self.heartbeat_consumer_ms)),
            (0x6007, 0, struct.pack("<h", 3)),
            (0x605A, 0, struct.pack("<h", 2)),
        ]
        where = ""
        try:
            for index, sub, data in steps:
                where = f"0x{index:04X}:{sub:02X}"
                node.sdo.download(index, sub, data)
            for pdo, cob, objs, label in ((node.rpdo[1], 0x200 + nid, (0x6040, 0x607A), "RPDO1"),
                                          (node.tpdo[1], 0x180 + nid, (0x6041, 0x6064), "TPDO1")):
                where = f"{label} mapping"
                pdo.clear()
                for index in objs:
                    pdo.add_variable(index)
                pdo.cob_id = cob
                pdo.trans_type = 1
                pdo.enabled = True
                pdo.save()
            for index, sub, data in post:
                where = f"0x{index:04X}:{sub:02X}"
                node.sdo.download(index, sub, data)
        except SdoError as e:
            raise DriverError(f"bus {self.channel}: drive node {nid}: SDO write {where} failed: {e}") from e

    def _build_messages(self) -> None:
        import can

        self._rpdo_msgs = [can.Message(arbitration_id=0x200 + nid, data=bytearray(6), is_extended_id=False)
                           for nid in self.node_ids]
        self._sync_msg = can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False)
        self._hb_msg = can.Message(arbitration_id=0x700 + self.master_node_id, data=bytes([0x05]),
                                   is_extended_id=False)
        # The same Message objects (their data is staged in place): what _encode turns into the cycle's text.
        self._batch = (*self._rpdo_msgs, self._sync_msg)
        encode = getattr(self._bus, "encode_batch", None)
        self._hb_tx = encode((self._hb_msg,)) if encode is not None else b""
        self._tx = None

    # enable, enable_step, disable_step, fault_reset, stuck_description: drivers/cia402_group.py
    LABEL = "bus"
    NO_FEEDBACK = "no TPDO"

    def _who(self, i: int) -> str:
        return f"drive node {self.node_ids[i]} ({self.axis_names[i]})"

    def fileno(self) -> int:
        """The bus's socket descriptor, so a caller outside the cycle (a benchmark waiting for the TPDOs)
        can select() on it; -1 when the bus has none or is closed."""
        bus = self._bus
        if bus is None:
            return -1
        try:
            return int(bus.fileno())
        except (NotImplementedError, AttributeError, OSError, ValueError):
            return -1

    # ------------------------------------------------------------------ cycle
    def read(self) -> AxisFeedback:
        """Ingest every frame waiting on the bus and return the (reused, in-place) feedback. RT-safe.

        Non-blocking (`bus.recv(timeout=0)`, or one bulk `recv_frames` on a SocketcandBatchBus), bounded
        to 64 frames per axis per call; malformed and foreign frames are counted and dropped.
        """
        bus = self._bus
        if bus is None:
            return self.fb
        now = self.clock()
        budget = 64 * len(self.node_ids)
        try:
            recv_frames = getattr(bus, "recv_frames", None)
            if recv_frames is not None:
                ingest, counters = self.ingest, self.counters
                for arb, data, ext, err, _ in recv_frames(budget):
                    if ext or err:
                        counters["rx_ignored"] += 1
                    else:
                        ingest(arb, data, now)
                budget = 0
            while budget:
                msg = bus.recv(timeout=0.0)
                if msg is None:
                    break
                budget -= 1
                if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                    self.counters["rx_ignored"] += 1
                    continue
                self.ingest(msg.arbitration_id, msg.data, now)
        except Exception:  # noqa: BLE001 - a transport failure must not escape the cycle; counted
            self.counters["rx_malformed"] += 1
        np.subtract(now, self._hb_t, out=self.fb.heartbeat_age_s)
        return self.fb

    def ingest(self, arbitration_id: int, data, now_s: float) -> None:
        """Decode one received standard frame into the feedback. RT-safe; never raises."""
        try:
            route = self._route.get(int(arbitration_id))
            if route is None:
                self.counters["rx_ignored"] += 1
                return
            payload = bytes(data)
        except (TypeError, ValueError, OverflowError):
            self.counters["rx_malformed"] += 1
            return
        kind, i = route
        fb = self.fb
        if kind == 0:
            if len(payload) != _TPDO_FMT.size:
                self.counters["rx_malformed"] += 1
                return
            sw, pos = _TPDO_FMT.unpack(payload)
            state = _STATE_OF_STATUSWORD.get(sw)
            if state is None:  # first sighting of this statusword: at most 65536 entries, a handful in use
                state = _STATE_OF_STATUSWORD[sw] = int(decode_state(sw))
            fb.statusword[i] = sw
            fb.state[i] = state
            fb.fault[i] = bool(sw & 0x08)
            self._pos_counts[i] = pos
            # Python floats, not numpy scalars: the same IEEE arithmetic at a fraction of the cost.
            fb.pos_fb_rad[i] = (pos - self._offset_list[i]) / self._cpr_list[i]
            fb.age_cycles[i] = 0
        elif kind == 1:
            if len(payload) != 8:
                self.counters["rx_malformed"] += 1
                return
            fb.last_emcy[i] = payload[0] | payload[1] << 8
            fb.emcy_count[i] += 1
        elif kind == 2:
            if len(payload) != 1:
                self.counters["rx_malformed"] += 1
                return
            fb.nmt_state[i] = payload[0]
            self._hb_t[i] = now_s
        else:
            self.counters["rx_ignored"] += 1
            return
        self.counters["rx_frames"] += 1

    def write(self, cmd: AxisCommand) -> None:
        """Stage position targets (rad -> counts) and controlwords for the next sync(). RT-safe.

        Refused (DriverError) before enable(). After quick_stop() every controlword is forced to 0x02.
        """
        if not self._enabled:
            raise DriverError(f"bus {self.channel}: write refused, servo group not enabled")
        rad_to_counts(cmd.pos_cmd_rad, self.counts_per_rad, self.offset_counts, out=self._cmd_counts)
        # One tolist() per array instead of a numpy scalar per axis; _stage's packing and bookkeeping inline.
        targets = self._cmd_counts.tolist()
        cws = self._quick_stop_cws if self._quick_stop else cmd.controlword[:len(self._rpdo_msgs)].tolist()
        pack = _RPDO_FMT.pack_into
        for msg, cw, target in zip(self._rpdo_msgs, cws, targets, strict=False):
            pack(msg.data, 0, cw & 0xFFFF, target)
        self._last_cw[:] = cws
        self._encode()

    def _stage(self, i: int, controlword: int, target_counts: int) -> None:
        _RPDO_FMT.pack_into(self._rpdo_msgs[i].data, 0, controlword & 0xFFFF, target_counts)
        self._last_cw[i] = controlword
        self._tx = None  # encoded again by sync()

    def _encode(self) -> None:
        """The cycle's socket text (RPDOs + SYNC), encoded while staging, so that sync() is one sendall and
        the three buses' SYNCs leave within microseconds of each other (the robots move together)."""
        encode = getattr(self._bus, "encode_batch", None)
        self._tx = encode(self._batch) if encode is not None else None

    def sync(self) -> None:
        """Send every RPDO, then ONE SYNC (and the master heartbeat when due). RT-safe.

        A failing send is counted in counters['tx_errors'], not raised: the drives' watchdogs and the
        feedback ages report the consequence.
        """
        bus = self._bus
        if bus is None or not self._opened:
            return
        try:
            now = self.clock()
            heartbeat = bool(self.heartbeat_ms) and now - self._last_master_hb_t >= self._hb_due_s
            send_encoded = getattr(bus, "send_encoded", None)
            if send_encoded is not None:
                # One socket write for the cycle: RPDOs, SYNC, then the heartbeat when due (same order).
                if self._tx is None:
                    self._encode()
                send_encoded(self._tx + self._hb_tx if heartbeat else self._tx)
            else:
                for msg in self._rpdo_msgs:
                    bus.send(msg)
                bus.send(self._sync_msg)
                if heartbeat:
                    bus.send(self._hb_msg)
            if heartbeat:
                self._last_master_hb_t = now
        except Exception:  # noqa: BLE001 - counted, see docstring
            self.counters["tx_errors"] += 1
        age = self.fb.age_cycles
        np.add(age, 1, out=age, where=age < _AGE_MAX)
        self.counters["cycles"] += 1

    def quick_stop(self) -> None:
        """Force controlword 0x02 (quick stop) on every axis from the next sync() on. RT-safe.

        Lasts until enable(); the targets staged last stay in the RPDOs (drives ignore them in QUICK
        STOP ACTIVE).
        """
        self._quick_stop = True
        for i, msg in enumerate(self._rpdo_msgs):
            _, target = _RPDO_FMT.unpack_from(msg.data, 0)
            self._stage(i, CW_QUICK_STOP, target)

    def close(self) -> None:
        """Put the drives to NMT pre-operational (their abort-connection option stops motion), release
        the bus if this group created it. Idempotent; not RT-safe."""
        if self._closed:
            return
        self._closed = True
        self._enabled = False
        self._stop_notifier()
        bus = self._bus
        if bus is not None and self._opened:
            for nid in self.node_ids:
                try:
                    import can

                    bus.send(can.Message(arbitration_id=0x000, data=bytes([0x80, nid]), is_extended_id=False))
                except Exception:  # noqa: BLE001 - best effort on the way out
                    self.counters["tx_errors"] += 1
        if bus is not None and self._own_bus:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - best effort on the way out
                self.counters["tx_errors"] += 1
        self._bus = None
        self._opened = False
