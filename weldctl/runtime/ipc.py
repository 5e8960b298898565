"""Control socket of the daemon: msgpack requests over a Unix stream socket, served from the cycle within a budget.

Wire format (both directions): a frame is a 4-byte big-endian unsigned length N, then N bytes holding exactly
one msgpack map. Request `{"id": int, "cmd": str, "args": map}`; response `{"id": int, "ok": true, "result":
any}` or `{"id": int | nil, "ok": false, "error": str}` (id nil when the request's id could not be read).
Example: `call("status")` with id 1 is the request frame 00 00 00 16 83 a2 69 64 01 a3 63 6d 64 a6 73 74 61
74 75 73 a4 61 72 67 73 80. A length prefix (rather than a streaming unpacker) lets the server refuse an
oversized message before buffering it and keeps the stream in step after a malformed body.

The server has no threads: the daemon calls `poll(budget_s)` from its publish stage; one call accepts, reads,
decodes, dispatches and writes until the budget is spent, leaving the rest for the next cycle. Every socket
is non-blocking, every buffer is bounded, and nothing a client sends can make `poll()` raise.

Fairness: each poll first does the cheap I/O (accept, flush, one bounded read per readable client), then
serves requests round-robin, one frame per turn, over a queue of clients holding complete frames that
persists across polls: a client the budget did not reach keeps its place and is first in the next poll, so
a client with a backlog of thousands of requests delays a quiet one by at most one frame per other busy
client. A client gets at most `max_frames_per_poll` frames per poll (its unparsed rest stays buffered and
it queues again next poll), and one that never reads its replies is dropped when `max_output_bytes` of them
are queued.
"""

from __future__ import annotations

import contextlib
import errno
import os
import select
import socket
import stat
import struct
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

import msgpack

from weldctl.errors import WeldctlError

FRAME_HEADER = struct.Struct(">I")
MAX_ITEMS = 4096  # longest array / map a request may hold
MAX_DEPTH = 8  # deepest nesting of containers inside "args"
MAX_CMD_LEN = 64
# Frames one client may have served in one poll (the round-robin turns are one frame each): bounds what one
# client costs a cycle while leaving a lone burst its throughput (the budget binds long before this).
MAX_FRAMES_PER_POLL = 16
SOCKET_MODE = 0o660
RECV_CHUNK = 65536
REQUEST_KEYS = frozenset(("id", "cmd", "args"))

Handler = Callable[[dict], object]


class MalformedRequest(ValueError):
    """A frame that is not a valid request; `request_id` is its id when that much could be read."""

    def __init__(self, message: str, request_id: int | None = None) -> None:
        super().__init__(message)
        self.request_id = request_id


def encode_frame(obj: object) -> bytes:
    """One frame: 4-byte big-endian length, then the msgpack of `obj`."""
    body = msgpack.packb(obj, use_bin_type=True)
    return FRAME_HEADER.pack(len(body)) + body


def _depth_ok(obj: object, max_depth: int) -> bool:
    # Iterative, so a hostile nesting cannot hit Python's recursion limit.
    stack = [(obj, 0)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, dict):
            if depth >= max_depth:
                return False
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            if depth >= max_depth:
                return False
            stack.extend((v, depth + 1) for v in node)
    return True


def decode_request(body: bytes, max_items: int = MAX_ITEMS, max_depth: int = MAX_DEPTH) -> tuple[int, str, dict]:
    """Decode and type-check one request body into (id, cmd, args); raise MalformedRequest otherwise."""
    n = len(body)
    try:
        obj = msgpack.unpackb(
            body, raw=False, strict_map_key=True, use_list=True,
            max_str_len=n, max_bin_len=n, max_array_len=min(n, max_items), max_map_len=min(n, max_items),
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises ValueError, ExtraData, FormatError, StackError, UnicodeError...
        raise MalformedRequest(f"malformed msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise MalformedRequest(f"request must be a map, got {type(obj).__name__}")
    rid = obj.get("id")
    if type(rid) is not int:  # bool is an int subclass; true/false are not ids
        raise MalformedRequest(f"request id must be an integer, got {type(rid).__name__}")
    extra = set(obj) - REQUEST_KEYS
    if extra:
        raise MalformedRequest(f"unknown request key(s) {sorted(map(str, extra))}", rid)
    cmd = obj.get("cmd")
    if not isinstance(cmd, str) or not 0 < len(cmd) <= MAX_CMD_LEN:
        raise MalformedRequest(f"request cmd must be a string of 1 to {MAX_CMD_LEN} characters", rid)
    args = obj.get("args")
    if not isinstance(args, dict) or not all(isinstance(k, str) for k in args):
        raise MalformedRequest("request args must be a map with string keys", rid)
    if not _depth_ok(args, max_depth):
        raise MalformedRequest(f"request args nest deeper than {max_depth} levels", rid)
    return rid, cmd, args


class _Client:
    __slots__ = ("sock", "fd", "inbuf", "outbuf", "eof", "queued", "turns", "poll_id")

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fd = sock.fileno()
        self.inbuf = bytearray()
        self.outbuf = bytearray()
        self.eof = False
        self.queued = False  # in the server's round-robin queue
        self.turns = 0  # frames served in poll number poll_id
        self.poll_id = -1


class IpcServer:
    """Non-blocking msgpack request server on a Unix stream socket, driven by `poll(budget_s)`.

    Handlers are `handler(args: dict) -> result` (result: plain msgpack-able values); a WeldctlError they
    raise becomes `ok: false` with its message, anything else is counted as an internal error. Handlers run
    inside the cycle's budget, so they must be quick (read a snapshot, set a flag).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        handlers: dict[str, Handler] | None = None,
        *,
        max_clients: int = 16,
        max_message_bytes: int = 65536,
        max_output_bytes: int | None = None,
        max_items: int = MAX_ITEMS,
        max_depth: int = MAX_DEPTH,
        max_frames_per_poll: int = MAX_FRAMES_PER_POLL,
        clock_ns: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.path = Path(path)
        self.handlers: dict[str, Handler] = dict(handlers or {})
        self.max_clients = int(max_clients)
        self.max_message_bytes = int(max_message_bytes)
        # A client that stops reading may have this many reply bytes queued before it is dropped.
        self.max_output_bytes = int(max_output_bytes if max_output_bytes is not None else 4 * max_message_bytes)
        self.max_items = max_items
        self.max_depth = max_depth
        self._clock_ns = clock_ns
        self._listener: socket.socket | None = None
        self._inode = None
        self._poller = select.poll()
        self._clients: dict[int, _Client] = {}
        self.max_frames_per_poll = max(1, int(max_frames_per_poll))
        # Round-robin queue of clients with work (a complete frame, an oversized header, or EOF to act on);
        # it outlives a poll, so a client the budget did not reach is served first next time.
        self._queue: deque[_Client] = deque()
        self._poll_id = 0
        self._packer = msgpack.Packer(use_bin_type=True)
        self.counters = dict.fromkeys(
            ("accepted", "rejected", "malformed", "oversized", "disconnects", "requests", "responses",
             "handler_errors", "internal_errors", "output_overflows"), 0)

    @classmethod
    def from_config(cls, cfg, handlers: dict[str, Handler] | None = None) -> IpcServer:
        """From a `weldctl.config.Scheduler` section (ipc_socket, ipc_max_clients, ipc_max_message_bytes)."""
        return cls(cfg.ipc_socket, handlers, max_clients=cfg.ipc_max_clients,
                   max_message_bytes=cfg.ipc_max_message_bytes)

    def register(self, cmd: str, handler: Handler) -> None:
        """Serve `cmd` with `handler(args) -> result`. Not real-time safe (setup)."""
        self.handlers[cmd] = handler

    # -- setup -------------------------------------------------------------------------------------------
    def open(self) -> None:
        """Create the listening socket (mode 0660, parent created, a stale socket file removed). Blocks
        briefly; raises WeldctlError when the path is taken by a live daemon or by something not a socket."""
        path = self.path
        if len(os.fsencode(path)) >= 108:  # sun_path is 108 bytes with its NUL (unix(7))
            raise WeldctlError(f"ipc socket path {path} is {len(os.fsencode(path))} bytes, limit 107")
        try:
            path.parent.mkdir(mode=0o750, parents=True, exist_ok=True)
        except OSError as exc:
            raise WeldctlError(f"cannot create ipc socket directory {path.parent}: {exc}") from exc
        self._remove_stale(path)
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        old_umask = os.umask(0o117)  # the socket is born 0660, with no window of wider access
        try:
            sock.bind(os.fspath(path))
            os.chmod(path, SOCKET_MODE)
            sock.listen(self.max_clients)
        except OSError as exc:
            sock.close()
            raise WeldctlError(f"cannot listen on ipc socket {path}: {exc}") from exc
        finally:
            os.umask(old_umask)
        sock.setblocking(False)
        self._listener = sock
        self._inode = os.stat(path).st_ino
        self._poller.register(sock.fileno(), select.POLLIN)

    @staticmethod
    def _remove_stale(path: Path) -> None:
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise WeldctlError(f"ipc socket path {path} exists and is not a socket; refusing to replace it")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        probe.settimeout(0.5)
        try:
            probe.connect(os.fspath(path))
        except OSError:
            os.unlink(path)  # nobody listens: left behind by a daemon that died
            return
        finally:
            probe.close()
        raise WeldctlError(f"ipc socket {path} is served by a running process; is another daemon up?")

    def close(self) -> None:
        """Disconnect every client, close the listener, remove our socket file. Idempotent."""
        for fd in list(self._clients):
            self._drop(self._clients[fd], count=False)
        if self._listener is not None:
            try:
                self._poller.unregister(self._listener.fileno())
            except (KeyError, ValueError):
                self.counters["internal_errors"] += 1
            self._listener.close()
            self._listener = None
            try:
                if os.stat(self.path).st_ino == self._inode:
                    os.unlink(self.path)
            except OSError:
                self.counters["internal_errors"] += 1

    @property
    def n_clients(self) -> int:
        return len(self._clients)

    @property
    def stats(self) -> dict:
        return {**self.counters, "clients": len(self._clients)}

    # -- the cycle's part ----------------------------------------------------------------------------------
    def poll(self, budget_s: float) -> int:
        """Serve sockets for at most about `budget_s` (plus one handler's run time); return the requests
        answered. Real-time safe in the sense of the cycle: never blocks, never raises."""
        try:
            return self._poll(self._clock_ns() + int(budget_s * 1e9))
        except Exception:
            # Last line of defence: a bug here must cost a counter, not the cycle.
            self.counters["internal_errors"] += 1
            return 0

    def _poll(self, deadline_ns: int) -> int:
        if self._listener is None:
            return 0
        self._poll_id += 1
        # I/O first (cheap and bounded: one recv per readable client), so every client with a request is
        # in the queue before any handler runs. A client that hung up with nothing complete left goes now,
        # and only then are new connections accepted, into the slots this poll freed.
        listener_fd = self._listener.fileno()
        accept = False
        for fd, events in self._poller.poll(0):
            if fd == listener_fd:
                accept = True
                continue
            client = self._clients.get(fd)
            if client is None:
                continue
            if events & select.POLLOUT and not self._flush(client):
                continue
            if events & (select.POLLIN | select.POLLHUP | select.POLLERR | select.POLLNVAL):
                if not self._read(client):
                    continue
                if client.eof and not self._has_frame(client):
                    self._flush(client)
                    self._drop(client)
                    continue
                self._enqueue(client)
        if accept and self._listener is not None and self._clock_ns() < deadline_ns:
            self._accept(deadline_ns)
        return self._serve_round_robin(deadline_ns)

    def _has_frame(self, client: _Client) -> bool:
        """A complete frame, or a header already known to be oversized, is at the front of its input."""
        buf = client.inbuf
        if len(buf) < FRAME_HEADER.size:
            return False
        (n,) = FRAME_HEADER.unpack_from(buf, 0)
        return n > self.max_message_bytes or len(buf) >= FRAME_HEADER.size + n

    def _enqueue(self, client: _Client) -> None:
        if not client.queued and (client.eof or self._has_frame(client)):
            client.queued = True
            self._queue.append(client)

    def _serve_round_robin(self, deadline_ns: int) -> int:
        """One frame per turn over the queue until the budget is spent or nobody has a frame; a client at its
        per-poll cap waits, in order, for the next poll. At least one turn is taken even when the I/O already
        used the budget, so the queue always advances. Returns the requests answered."""
        served = 0
        queue, pid = self._queue, self._poll_id
        capped: list[_Client] = []
        turns = 0
        while queue:
            if turns and self._clock_ns() >= deadline_ns:
                break
            client = queue.popleft()
            client.queued = False
            if self._clients.get(client.fd) is not client:
                continue  # dropped meanwhile
            if client.poll_id != pid:
                client.poll_id, client.turns = pid, 0
            if client.turns >= self.max_frames_per_poll:
                capped.append(client)
                continue
            client.turns += 1
            turns += 1
            served += self._serve_one(client)
            if self._clients.get(client.fd) is client:
                self._enqueue(client)
        for client in capped:
            if self._clients.get(client.fd) is client:
                self._enqueue(client)
        return served

    def _serve_one(self, client: _Client) -> int:
        """Handle the client's first frame (or its oversized header, or its EOF once nothing complete is left);
        1 if a request was answered."""
        if self._has_frame(client):
            buf = client.inbuf
            (n,) = FRAME_HEADER.unpack_from(buf, 0)
            if n > self.max_message_bytes:
                self.counters["oversized"] += 1
                self._reply_error(client, None, f"message of {n} bytes above limit {self.max_message_bytes}")
                self._flush(client)
                self._drop(client)
                return 0
            end = FRAME_HEADER.size + n
            body = bytes(buf[FRAME_HEADER.size:end])
            del buf[:end]
            self._handle(client, body)
            if self._clients.get(client.fd) is client and client.eof and not self._has_frame(client):
                self._flush(client)
                self._drop(client)
            return 1
        if client.eof:  # peer shut down its side: what it asked is answered, then it goes
            self._flush(client)
            self._drop(client)
        return 0

    def _accept(self, deadline_ns: int) -> None:
        while self._clock_ns() < deadline_ns:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.counters["internal_errors"] += 1  # e.g. EMFILE: leave it queued for a later cycle
                return
            sock.setblocking(False)
            if len(self._clients) >= self.max_clients:
                self.counters["rejected"] += 1
                with contextlib.suppress(OSError):  # a client already gone needs no explanation
                    sock.send(encode_frame({"id": None, "ok": False,
                                            "error": f"too many clients (limit {self.max_clients})"}))
                sock.close()
                continue
            client = _Client(sock)
            self._clients[client.fd] = client
            self._poller.register(client.fd, select.POLLIN)
            self.counters["accepted"] += 1

    def _read(self, client: _Client) -> bool:
        """Read what fits into the client's input buffer; False when the client was dropped."""
        room = FRAME_HEADER.size + self.max_message_bytes - len(client.inbuf)
        if room <= 0:
            return True  # a complete frame is still waiting for budget
        try:
            data = client.sock.recv(min(room, RECV_CHUNK))
        except (BlockingIOError, InterruptedError):
            return True
        except OSError:
            self._drop(client)
            return False
        if not data:
            client.eof = True  # peer shut down its side: answer what is buffered, then go
            return True
        client.inbuf += data
        return True

    def _handle(self, client: _Client, body: bytes) -> None:
        try:
            rid, cmd, args = decode_request(body, self.max_items, self.max_depth)
        except MalformedRequest as exc:
            self.counters["malformed"] += 1
            self._reply_error(client, exc.request_id, str(exc))
            return
        self.counters["requests"] += 1
        handler = self.handlers.get(cmd)
        if handler is None:
            self._reply_error(client, rid, f"unknown command {cmd!r}; known: {', '.join(sorted(self.handlers))}")
            return
        try:
            result = handler(args)
        except WeldctlError as exc:
            self.counters["handler_errors"] += 1
            self._reply_error(client, rid, str(exc))
            return
        except Exception as exc:
            self.counters["internal_errors"] += 1
            self._reply_error(client, rid, f"internal error in {cmd!r}: {type(exc).__name__}: {exc}")
            return
        self._reply(client, {"id": rid, "ok": True, "result": result})

    def _reply_error(self, client: _Client, rid: int | None, message: str) -> None:
        self._reply(client, {"id": rid, "ok": False, "error": message})

    def _reply(self, client: _Client, response: dict) -> None:
        try:
            body = self._packer.pack(response)
        except Exception as exc:
            self.counters["internal_errors"] += 1
            self._packer.reset()
            body = self._packer.pack({"id": response.get("id"), "ok": False,
                                      "error": f"internal error: reply not serialisable ({exc})"})
        if len(body) > self.max_output_bytes:
            self.counters["internal_errors"] += 1
            body = self._packer.pack({"id": response.get("id"), "ok": False,
                                      "error": f"reply of {len(body)} bytes above limit {self.max_output_bytes}"})
        client.outbuf += FRAME_HEADER.pack(len(body))
        client.outbuf += body
        self.counters["responses"] += 1
        if len(client.outbuf) > self.max_output_bytes:
            # The client is not reading its replies; bound our memory rather than queue without end.
            self.counters["output_overflows"] += 1
            self._drop(client)
            return
        self._flush(client)

    def _flush(self, client: _Client) -> bool:
        """Send what the socket takes now; keep POLLOUT armed while bytes remain. False if dropped."""
        if self._clients.get(client.fd) is not client:
            return False  # already dropped (its fd number may belong to a newer client by now)
        if client.outbuf:
            try:
                n = client.sock.send(client.outbuf)
                del client.outbuf[:n]
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                self._drop(client)
                return False
        if self._clients.get(client.fd) is client:
            self._poller.modify(client.fd, select.POLLIN | (select.POLLOUT if client.outbuf else 0))
        return True

    def _drop(self, client: _Client, count: bool = True) -> None:
        if self._clients.get(client.fd) is not client:
            return
        del self._clients[client.fd]
        try:
            self._poller.unregister(client.fd)
        except (KeyError, ValueError):
            self.counters["internal_errors"] += 1
        client.sock.close()
        if count:
            self.counters["disconnects"] += 1


class IpcClient:
    """Blocking client of the daemon's socket for the CLI: `call(cmd, **args) -> result`.

    Not real-time safe (blocks up to `timeout_s`). Raises WeldctlError with the daemon's message when the
    reply says ok=false, and with the cause when the daemon cannot be reached or does not answer in time.
    """

    def __init__(self, path: str | os.PathLike, timeout_s: float = 2.0,
                 max_message_bytes: int = 16 << 20) -> None:
        self.path = os.fspath(path)
        self.timeout_s = timeout_s
        self.max_message_bytes = max_message_bytes
        self._sock: socket.socket | None = None
        self._buf = bytearray()
        self._next_id = 1

    def __enter__(self) -> IpcClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _connect(self) -> socket.socket:
        if self._sock is None:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            sock.settimeout(self.timeout_s)
            try:
                sock.connect(self.path)
            except OSError as exc:
                sock.close()
                hint = " (is `weldctl daemon` running?)" if exc.errno in (errno.ENOENT, errno.ECONNREFUSED) else ""
                raise WeldctlError(f"cannot connect to the weldctl daemon at {self.path}: {exc}{hint}") from exc
            self._sock = sock
        return self._sock

    def call(self, cmd: str, **args) -> object:
        """Send one request and wait for its reply; return its result."""
        sock = self._connect()
        rid = self._next_id
        self._next_id += 1
        try:
            sock.sendall(encode_frame({"id": rid, "cmd": cmd, "args": args}))
            while True:
                reply = self._read_frame(sock)
                if not isinstance(reply, dict):
                    raise WeldctlError(f"daemon at {self.path} sent a non-map reply")
                if reply.get("id") in (rid, None):
                    break
        except TimeoutError as exc:
            self.close()
            raise WeldctlError(f"no reply from the weldctl daemon at {self.path} within {self.timeout_s} s "
                               f"to {cmd!r}") from exc
        except OSError as exc:
            self.close()
            raise WeldctlError(f"connection to the weldctl daemon at {self.path} failed: {exc}") from exc
        if not reply.get("ok"):
            if reply.get("id") is None:
                self.close()  # the server closes after an id-less error (rejected, oversized)
            raise WeldctlError(str(reply.get("error", "daemon reported an error without a message")))
        return reply.get("result")

    def _read_frame(self, sock: socket.socket) -> object:
        while True:
            if len(self._buf) >= FRAME_HEADER.size:
                (n,) = FRAME_HEADER.unpack_from(self._buf)
                if n > self.max_message_bytes:
                    raise WeldctlError(f"daemon reply of {n} bytes above limit {self.max_message_bytes}")
                if len(self._buf) >= FRAME_HEADER.size + n:
                    break
            chunk = sock.recv(RECV_CHUNK)
            if not chunk:
                raise WeldctlError(f"the weldctl daemon at {self.path} closed the connection")
            self._buf += chunk
        n = FRAME_HEADER.unpack_from(self._buf)[0]
        body = bytes(self._buf[FRAME_HEADER.size:FRAME_HEADER.size + n])
        del self._buf[:FRAME_HEADER.size + n]
        try:
            return msgpack.unpackb(body, raw=False)
        except Exception as exc:
            raise WeldctlError(f"daemon at {self.path} sent malformed msgpack: {exc}") from exc

    def close(self) -> None:
        """Close the connection; the next call reconnects. Idempotent."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._buf.clear()
