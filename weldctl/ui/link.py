"""The UI's one connection to the daemon: an asyncio client of its socket, a poll loop, commands in between.

However many browsers watch, the daemon sees one client: `status` every `poll_period_s` (20 Hz by default)
and `stats` every `stats_period_s`, one request at a time (the daemon serves IPC from its cycle within a
budget, so one request in flight is the least this process can cost it). Commands go over the same
connection between two polls. When the daemon is gone (not started, restarting, crashed) the loop reports
"down" with the reason and tries again every `retry_s`.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import time
from collections.abc import Callable

import msgpack

from weldctl.errors import WeldctlError
from weldctl.runtime.ipc import FRAME_HEADER, encode_frame

MAX_REPLY_BYTES = 16 << 20


class AsyncIpcClient:
    """The daemon's request protocol (weldctl.runtime.ipc) over asyncio: `await call(cmd, **args)`.

    Raises WeldctlError with the daemon's own message when it refuses (ok=false), and DaemonDown when it
    cannot be reached or does not answer within `timeout_s`. One call at a time (a lock orders them)."""

    def __init__(self, path: str | os.PathLike, timeout_s: float = 2.0) -> None:
        self.path = os.fspath(path)
        self.timeout_s = float(timeout_s)
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._lock = asyncio.Lock()
        self._next_id = 1

    @property
    def connected(self) -> bool:
        return self._writer is not None

    async def _connect(self) -> None:
        try:
            self._reader, self._writer = await asyncio.wait_for(
                asyncio.open_unix_connection(self.path, limit=MAX_REPLY_BYTES), self.timeout_s)
        except (OSError, TimeoutError) as exc:
            raise DaemonDown(f"cannot connect to the weldctl daemon at {self.path}: {exc}") from None

    async def call(self, cmd: str, **args) -> object:
        async with self._lock:
            if self._writer is None:
                await self._connect()
            rid = self._next_id
            self._next_id += 1
            try:
                self._writer.write(encode_frame({"id": rid, "cmd": cmd, "args": args}))
                reply = await asyncio.wait_for(self._read_reply(rid), self.timeout_s)
            except TimeoutError:
                await self.close()
                raise DaemonDown(f"no reply from the weldctl daemon at {self.path} within {self.timeout_s} s "
                                 f"to {cmd!r}") from None
            except (OSError, asyncio.IncompleteReadError, EOFError) as exc:
                await self.close()
                raise DaemonDown(f"connection to the weldctl daemon at {self.path} lost: "
                                 f"{exc or type(exc).__name__}") from None
        if not reply.get("ok"):
            raise WeldctlError(str(reply.get("error", "the daemon refused without a reason")))
        return reply.get("result")

    async def _read_reply(self, rid: int) -> dict:
        while True:
            head = await self._reader.readexactly(FRAME_HEADER.size)
            (n,) = FRAME_HEADER.unpack(head)
            if n > MAX_REPLY_BYTES:
                raise EOFError(f"reply of {n} bytes above {MAX_REPLY_BYTES}")
            body = await self._reader.readexactly(n)
            try:
                reply = msgpack.unpackb(body, raw=False)
            except Exception as exc:
                raise EOFError(f"malformed reply: {exc}") from None
            if isinstance(reply, dict) and reply.get("id") in (rid, None):
                return reply

    async def close(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            with contextlib.suppress(OSError, ConnectionError):
                await writer.wait_closed()


class DaemonDown(WeldctlError):
    """The daemon's socket is not there, refused, closed or did not answer in time."""


class DaemonLink:
    """The poll loop: calls `on_update(snapshot)` after every poll (and every failed attempt while down).

    snapshot: {"daemon": "up"|"down", "reason", "status", "stats", "t_wall", "polls"}; status/stats are the
    daemon's own replies (the last ones seen are kept while it is down, marked stale by "daemon": "down")."""

    def __init__(self, socket_path: str | os.PathLike, on_update: Callable[[dict], None], *,
                 poll_period_s: float = 0.05, stats_period_s: float = 1.0, retry_s: float = 1.0,
                 timeout_s: float = 2.0) -> None:
        self.client = AsyncIpcClient(socket_path, timeout_s)
        self.on_update = on_update
        self.poll_period_s = float(poll_period_s)
        self.stats_period_s = float(stats_period_s)
        self.retry_s = float(retry_s)
        self.up = False
        self.reason = "not connected yet"
        self.status: dict | None = None
        self.stats: dict | None = None
        self.polls = 0
        self.requests = 0  # every request this process sent the daemon (polls and commands)
        self._task: asyncio.Task | None = None

    def snapshot(self) -> dict:
        return {"daemon": "up" if self.up else "down", "reason": None if self.up else self.reason,
                "status": self.status, "stats": self.stats, "t_wall": time.time(), "polls": self.polls}

    async def call(self, cmd: str, **args) -> object:
        """A request over the link's connection (a command, or `calibration`); WeldctlError as the daemon says."""
        self.requests += 1
        try:
            return await self.client.call(cmd, **args)
        except DaemonDown as exc:
            self._mark_down(str(exc))
            raise

    def _mark_down(self, reason: str) -> None:
        self.up = False
        self.reason = reason

    async def run(self) -> None:
        next_stats = 0.0
        loop = asyncio.get_running_loop()
        next_poll = loop.time()
        while True:
            try:
                self.requests += 1
                self.status = await self.client.call("status")
                now = loop.time()
                if now >= next_stats:
                    self.requests += 1
                    self.stats = await self.client.call("stats")
                    next_stats = now + self.stats_period_s
                self.up = True
                self.reason = None
                self.polls += 1
                self.on_update(self.snapshot())
                next_poll += self.poll_period_s
                delay = next_poll - loop.time()
                if delay < -self.poll_period_s:  # fell behind (a stalled process): start again from now
                    next_poll, delay = loop.time(), 0.0
                await asyncio.sleep(max(0.0, delay))
            except asyncio.CancelledError:
                raise
            except WeldctlError as exc:  # DaemonDown, or a refusal of status itself (a different server)
                self._mark_down(str(exc))
                await self.client.close()
                self.on_update(self.snapshot())
                next_stats = 0.0
                await asyncio.sleep(self.retry_s)
                next_poll = loop.time()

    def start(self) -> asyncio.Task:
        self._task = asyncio.get_running_loop().create_task(self.run(), name="daemon-link")
        return self._task

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self.client.close()
