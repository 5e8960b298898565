"""socketcand-protocol server on 127.0.0.1 serving emulated CiA 402 drive buses, one channel per robot.

Speaks the ASCII protocol of linux-can/socketcand (doc/protocol.md) the way python-can's client
(`can/interfaces/socketcand/socketcand.py`) expects it: greeting `< hi >`, `< open CH >` -> `< ok >`,
`< rawmode >` -> `< ok >`, `< send ID LEN B0 B1 .. >` in, `< frame ID SECS.USECS HEXDATA >` out (id as
%03X / %08X, data as contiguous %02X like socketcand's state_raw.c, so a frame without data ends in two
spaces before `>`). Non-blocking sockets and one selector, pumped by `poll(now_s)` from the host loop:
no threads. The cyclic path is kept lean: a read's elements are walked in place and `< send >` is split as
bytes; the SYNCs and heartbeats of a read feed the drives' watchdogs before its frames are handled; with
`poll(step_all=False)` only the buses that got frames are stepped, so their answers leave at once.
Clients on one channel see each other's frames but not their own (CAN_RAW default). TCP only: the UDP
discovery beacon is never sent, so nothing leaves the loopback address.
"""

from __future__ import annotations

import argparse
import binascii
import selectors
import signal
import socket
import struct
import sys
import time
from collections.abc import Callable, Iterable

from weldctl.sim.drive import DriveBus, DriveConfig

MAX_COMMAND_CHARS = 200  # socketcand's own limit for one `< ... >` element is similar
MAX_OUTBUF_BYTES = 1 << 20  # a client this far behind is dropped
RAW_HOLDOFF_S = 0.05  # frames to a new raw client wait until it has read `< ok >` (see _Client.gate_open)
_ID11 = tuple(b"%03X" % i for i in range(0x800))  # the %03X text of every standard identifier
# Kernel receive timestamps on the TCP sockets (Linux tcp_recv_timestamp: a SCM_TIMESTAMPNS cmsg with the
# CLOCK_REALTIME arrival of the newest segment read). Python does not export the constant; 35 is
# SO_TIMESTAMPNS(_OLD) in asm-generic/socket.h, which x86-64 and arm64 use.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TS_CMSG_BYTES = socket.CMSG_SPACE(16)  # struct timespec on 64-bit Linux
_TIMESPEC = struct.Struct("qq")
# A master that writes one frame per send() with Nagle on (python-can's socketcand client by default, canopen
# on top of it) sends its RPDO, and then holds the SYNC behind it until that segment is ACKed. The receiving
# kernel delays the ACK of a segment it has nothing to answer to (an RPDO) by up to 40 ms (TCP_ATO_MIN), so
# the SYNC came 40 ms late and the drives saw SYNC loss. Quick ACKs on every socket, set again after each
# read and write (the kernel drops back to delayed ACKs once it sees request/answer traffic), release the SYNC
# within a loopback round trip.
TCP_QUICKACK = getattr(socket, "TCP_QUICKACK", None)


class _Client:
    __slots__ = ("sock", "inbuf", "outbuf", "channel", "raw", "raw_since", "spoke_raw", "held", "last_sync_s")

    def __init__(self, sock: socket.socket):
        self.sock = sock
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.channel: str | None = None
        self.raw = False
        self.raw_since = 0.0
        self.spoke_raw = False
        self.held: list[bytes] = []
        self.last_sync_s = 0.0  # when the newest SYNC from this client was handled (0.0: none yet)

    def gate_open(self, now: float) -> bool:
        """True once frames may flow: python-can's client compares its `< ok >` recv() exactly, so a
        frame must not share that TCP segment. Anything the client sends proves it read the `< ok >`."""
        return self.raw and (self.spoke_raw or now - self.raw_since >= RAW_HOLDOFF_S)


def format_frame(arbitration_id: int, data: bytes, timestamp_s: float, is_extended: bool = False) -> bytes:
    """One `< frame ... >` element exactly as socketcand's raw mode writes it."""
    secs = int(timestamp_s)
    usecs = int(round((timestamp_s - secs) * 1e6))
    if usecs >= 1_000_000:
        secs, usecs = secs + 1, usecs - 1_000_000
    ident = b"%08X" % (arbitration_id & 0x1FFFFFFF) if is_extended else _ID11[arbitration_id & 0x7FF]
    # bytes %-formatting and binascii: the same text as the f-string would give, without str round trips.
    return b"< frame %s %d.%06d %s >" % (ident, secs, usecs, binascii.hexlify(data).upper())


def parse_send(tokens: list[str] | list[bytes]) -> tuple[int, bytes, bool] | None:
    """Decode the tokens of `< send ID LEN B.. >` (str, or bytes as the server splits them); None if
    malformed (length and byte count must agree)."""
    if len(tokens) < 3:
        return None
    try:
        ident = int(tokens[1], 16)
        length = int(tokens[2], 16)
        data = bytes([int(b, 16) for b in tokens[3:]])
    except ValueError:
        return None
    is_ext = len(tokens[1]) == 8
    if length > 8 or len(data) != length or ident > (0x1FFFFFFF if is_ext else 0x7FF) or ident < 0:
        return None
    return ident, data, is_ext


class SocketcandServer:
    """socketcand server for emulated buses: `channels` maps a channel name to its DriveBus."""

    def __init__(self, channels: dict[str, DriveBus], port: int = 0, host: str = "127.0.0.1",
                 wall_clock: Callable[[], float] = time.time, rx_timestamps: bool = False):
        """rx_timestamps: frames are handled at the kernel's arrival time of their segment (CLOCK_MONOTONIC,
        converted from the CLOCK_REALTIME stamp) instead of poll()'s now_s, when that is earlier. Only for
        a host whose now_s is time.monotonic(): a SYNC then latches when the master sent it, not when this
        loop got round to reading it (a bus read after another bus's frames were handled would otherwise
        lag by that work, and its robot with it)."""
        if host not in ("127.0.0.1", "localhost"):
            raise ValueError(f"socketcand emulator serves loopback only, not {host}")
        self.channels = dict(channels)
        self.wall_clock = wall_clock
        self.rx_timestamps = bool(rx_timestamps) and sys.platform.startswith("linux")
        self._sel = selectors.DefaultSelector()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind(("127.0.0.1", int(port)))
        self._listener.listen(16)
        self._listener.setblocking(False)
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self.port = self._listener.getsockname()[1]
        self._clients: list[_Client] = []
        self._fed: set[str] = set()  # channels that received frames since the last poll() stepped them
        self.counters = {"clients": 0, "frames_in": 0, "frames_out": 0, "malformed": 0, "dropped_clients": 0,
                         "syncs_retimed": 0}
        self._closed = False

    def poll(self, now_s: float, timeout_s: float = 0.0, step_all: bool = True) -> None:
        """Accept, read and parse clients, feed and step the drive buses, write frames out. Never raises
        on client input.

        step_all False steps only the buses that received frames in this call (answers such as TPDOs
        go out at once); the host then steps every bus on its own schedule with a step_all call, which
        is what runs the drives' timers (heartbeats, watchdogs, ramps)."""
        fed = self._fed
        for key, _ in self._sel.select(timeout_s):
            if key.data is None:
                self._accept()
            else:
                self._read(key.data, now_s)
        for name, drive_bus in self.channels.items():
            if step_all or name in fed:
                for arb, data in drive_bus.step(now_s):
                    self._broadcast(name, arb, data, False, None, now_s)
        fed.clear()
        wall_now = time.monotonic()
        for c in list(self._clients):
            if c.held and c.gate_open(wall_now):
                for elem in c.held:
                    c.outbuf += elem
                c.held.clear()
            self._flush(c)

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if TCP_QUICKACK is not None:
            sock.setsockopt(socket.IPPROTO_TCP, TCP_QUICKACK, 1)
        if self.rx_timestamps:
            try:
                sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
            except OSError:
                self.rx_timestamps = False
        c = _Client(sock)
        self._clients.append(c)
        self._sel.register(sock, selectors.EVENT_READ, c)
        self.counters["clients"] += 1
        c.outbuf += b"< hi >"
        self._flush(c)

    def _drop(self, c: _Client) -> None:
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        c.sock.close()
        if c in self._clients:
            self._clients.remove(c)

    def _read(self, c: _Client, now_s: float) -> None:
        try:
            if self.rx_timestamps:
                chunk, anc, _, _ = c.sock.recvmsg(65536, _TS_CMSG_BYTES)
                for level, kind, data in anc:
                    if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
                        sec, nsec = _TIMESPEC.unpack_from(data)
                        t_rx = sec + 1e-9 * nsec - (time.time() - time.monotonic())
                        if now_s - 0.1 < t_rx < now_s:  # a sane stamp that is earlier: use it
                            now_s = t_rx
            else:
                chunk = c.sock.recv(65536)
            self._quickack(c)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(c)
            return
        if not chunk:
            self._drop(c)
            return
        buf = c.inbuf
        buf += chunk
        if c.raw:
            c.spoke_raw = True
        # Walk the elements by position and drop the consumed prefix once (not once per element); the
        # outcome per element is the same as taking them off the front one by one.
        pos = 0
        n = len(buf)
        sync_at = sync_t = None
        if c.channel is not None:
            syncs = self._note_arrivals(c, buf, now_s)
            if syncs:
                if len(syncs) > 1:
                    sync_at, sync_t = syncs, self._backlog_sync_times(c, len(syncs), now_s)
                c.last_sync_s = now_s
        k = 0
        t_elem = now_s
        while True:
            start = buf.find(b"<", pos)
            if start < 0:
                if pos < n and buf[pos:n].strip():
                    self.counters["malformed"] += 1
                buf.clear()
                return
            if start > pos and buf[pos:start].strip():  # bytes between elements: counted however they came
                self.counters["malformed"] += 1
            end = buf.find(b">", start)
            if end < 0:
                if n - start > MAX_COMMAND_CHARS:
                    self.counters["malformed"] += 1
                    buf.clear()
                else:
                    del buf[:start]
                return
            element = bytes(buf[start + 1:end])
            pos = end + 1
            if sync_at is not None:  # a backlog: each cycle's frames at the instant of the SYNC that ends it
                while k < len(sync_at) and sync_at[k] < start:
                    k += 1
                t_elem = sync_t[k] if k < len(sync_at) else now_s
            self._command(c, element, t_elem)
            if c not in self._clients:
                return
            if pos >= n:
                buf.clear()
                return

    def _note_arrivals(self, c: _Client, buf: bytearray, now_s: float) -> None:
        """SYNCs and heartbeats among this read's `< send ... >` elements feed the drives' watchdogs
        before any frame of it is handled: after a stall the backlog is handled at one late now_s, and
        its first frames would otherwise run the watchdogs before the SYNC behind them is seen."""
        drive_bus = self.channels[c.channel]
        ids = []
        patterns = drive_bus.watched_patterns()
        syncs = []  # buffer offsets of the SYNC elements: every pattern but the last (heartbeats) is a SYNC's
        # Only whole elements: a SYNC split over two reads (a master writing a frame at a time, or a segment
        # boundary) arrived with its last byte, and is noted once, then.
        end = buf.rfind(b">") + 1
        for p, pattern in enumerate(patterns):  # `< send 080 `, `< send 7`: C-speed scans, no parsing
            pos = buf.find(pattern, 0, end)
            while pos >= 0:
                head = buf[pos + 7:pos + 11]
                if head[3:4] == b" ":  # a standard identifier, %03X
                    try:
                        ids.append(int(head[:3], 16))
                    except ValueError:
                        pass
                    else:
                        if p < len(patterns) - 1:
                            syncs.append(pos)
                pos = buf.find(pattern, pos + 7, end)
        if ids:
            drive_bus.note_arrivals(ids, now_s)
        if len(syncs) > 1:
            syncs.sort()
        return syncs

    def _backlog_sync_times(self, c: _Client, k: int, now_s: float) -> list[float]:
        """When the k SYNCs of one read arrived. TCP merges a backlog into one segment with one stamp (the
        newest's), and the elements carry no time; on a wire each would have come one SYNC period (the
        drives' 0x1006) after the one before, and none before the client's previous SYNC. So the last is at
        now_s and each earlier one a period before it, spread evenly after the previous SYNC where that is
        later. Without a period (0x1006 = 0) all k are at now_s, as before."""
        period_s = self.channels[c.channel].sync_period_s()
        self.counters["syncs_retimed"] += k - 1
        last = c.last_sync_s
        out = []
        for i in range(k):
            t = now_s - (k - 1 - i) * period_s
            if last > 0.0:
                t = max(t, last + (i + 1) * (now_s - last) / k)
            out.append(min(t, now_s))
        return out

    def _command(self, c: _Client, element: bytes, now_s: float) -> None:
        if c.channel is not None and element[:6] == b" send ":
            # The cyclic case: split the bytes, no decode. A token that parses here is plain ASCII hex, so
            # str.split() (which also splits at \x1c-\x1f) would give the same tokens; anything that does
            # not parse goes the general way below and gets the same verdict as before.
            tokens = element.split()
            parsed = parse_send(tokens) if tokens[0] == b"send" else None
            if parsed is not None:
                arb, data, is_ext = parsed
                self.counters["frames_in"] += 1
                self.channels[c.channel].on_frame(arb, data, now_s, is_ext)
                self._fed.add(c.channel)
                self._broadcast(c.channel, arb, data, is_ext, c, now_s)
                return
        try:
            tokens = element.decode("ascii").split()
        except UnicodeDecodeError:
            self.counters["malformed"] += 1
            return
        if not tokens:
            self.counters["malformed"] += 1
            return
        cmd = tokens[0]
        if c.channel is None:  # NO_BUS mode: only `open`
            if cmd == "open" and len(tokens) == 2 and tokens[1] in self.channels:
                c.channel = tokens[1]
                c.outbuf += b"< ok >"
            else:
                self.counters["malformed"] += 1
                c.outbuf += b"< error could not open bus >"
                self._flush(c)
                self._drop(c)
            return
        if cmd == "rawmode":
            c.raw, c.raw_since, c.spoke_raw = True, time.monotonic(), False
            c.outbuf += b"< ok >"
        elif cmd == "bcmmode":
            c.raw = False
            c.outbuf += b"< ok >"
        elif cmd == "echo":
            c.outbuf += b"< echo >"
        elif cmd == "send":
            parsed = parse_send(tokens)
            if parsed is None:
                self.counters["malformed"] += 1
                return
            arb, data, is_ext = parsed
            self.counters["frames_in"] += 1
            self.channels[c.channel].on_frame(arb, data, now_s, is_ext)
            self._fed.add(c.channel)
            self._broadcast(c.channel, arb, data, is_ext, c, now_s)
        else:
            self.counters["malformed"] += 1
            c.outbuf += b"< error unknown command >"

    def _broadcast(self, channel: str, arb: int, data: bytes, is_ext: bool, sender: _Client | None,
                   now_s: float) -> None:
        elem = None
        for c in self._clients:
            if c is sender or c.channel != channel or not c.raw:
                continue
            if elem is None:
                elem = format_frame(arb, data, self.wall_clock(), is_ext)
                wall_now = time.monotonic()
            if c.gate_open(wall_now):
                c.outbuf += elem
            else:
                c.held.append(elem)
            self.counters["frames_out"] += 1

    def _quickack(self, c: _Client) -> None:
        """ACK what comes in at once (see TCP_QUICKACK above). Raises OSError on a dead socket."""
        if TCP_QUICKACK is not None:
            c.sock.setsockopt(socket.IPPROTO_TCP, TCP_QUICKACK, 1)

    def _flush(self, c: _Client) -> None:
        if not c.outbuf:
            return
        try:
            sent = c.sock.send(c.outbuf)
            self._quickack(c)
        except (BlockingIOError, InterruptedError):
            sent = 0
        except OSError:
            self._drop(c)
            return
        del c.outbuf[:sent]
        if len(c.outbuf) > MAX_OUTBUF_BYTES:
            self.counters["dropped_clients"] += 1
            self._drop(c)

    def close(self) -> None:
        """Close every client and the listening socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        for c in list(self._clients):
            self._drop(c)
        self._sel.unregister(self._listener)
        self._listener.close()
        self._sel.close()


def parse_nodes(text: str) -> list[int]:
    """'1-6' or '1,2,5' or '1-3,7' -> sorted node ids."""
    out: set[int] = set()
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            a, b = part.split("-", 1)
            out.update(range(int(a), int(b) + 1))
        else:
            out.add(int(part))
    return sorted(out)


def build_server(channels: Iterable[str], node_ids: Iterable[int], port: int = 0,
                 config: DriveConfig | None = None) -> SocketcandServer:
    """A server with one DriveBus per channel, each holding drives `node_ids` with `config`."""
    nodes = list(node_ids)
    buses = {}
    for k, name in enumerate(channels):
        cfg = DriveConfig(**{**(config or DriveConfig()).__dict__})
        cfg.seed = cfg.seed + 1000 * k
        buses[name] = DriveBus.with_nodes(nodes, cfg)
    return SocketcandServer(buses, port=port)


def main(argv: list[str] | None = None) -> int:
    """Serve emulated drives over socketcand until SIGTERM/SIGINT; prints `listening 127.0.0.1:PORT`."""
    ap = argparse.ArgumentParser(prog="python -m weldctl.sim.socketcand", description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=29536)
    ap.add_argument("--channels", default="can0,can1,can2")
    ap.add_argument("--nodes", default="1-6")
    ap.add_argument("--bandwidth-hz", type=float, default=30.0)
    ap.add_argument("--damping", type=float, default=1.0)
    ap.add_argument("--sync-timeout-factor", type=float, default=3.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--poll-s", type=float, default=0.0005, help="selector wait per loop iteration")
    args = ap.parse_args(argv)
    if argv is None:  # a process of its own: it dies with the test or tool that started it
        from weldctl.runtime.child import die_with_parent

        die_with_parent()
    cfg = DriveConfig(servo_bandwidth_hz=args.bandwidth_hz, damping=args.damping,
                      sync_timeout_factor=args.sync_timeout_factor, seed=args.seed)
    channels = [c for c in args.channels.split(",") if c]
    server = build_server(channels, parse_nodes(args.nodes), args.port, cfg)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    print(f"listening 127.0.0.1:{server.port} channels {','.join(channels)}", flush=True)
    try:
        while not stop:
            server.poll(time.monotonic(), args.poll_s)
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
