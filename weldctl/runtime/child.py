"""Helper processes of the daemon (telemetry writer, move planner): spawned once at setup, talked to over pipes.

A real-time daemon must not fork or exec inside its cycle (posix_spawn of even /bin/true takes 1.6-4 ms on
the 2-core dev VM) and must not share the GIL with worker threads, so work that blocks or takes milliseconds
goes to a child process started before the loop. `spawn_python` starts `python -m MODULE ARGS` with
posix_spawn so the child is SCHED_OTHER from its first instruction (a SCHED_FIFO parent would otherwise hand
its priority to ~0.1 s of Python start-up) and in a session of its own (a Ctrl-C aimed at the daemon's
terminal must not kill a child that still has data to write). Its stdin is the request pipe (written
non-blocking by the parent), its stdout the reply pipe (read non-blocking), its stderr kept for the error
message when it dies. `Child.poll_exit()` reaps without blocking; `Child.close()` blocks (setup/shutdown).

Framing on both pipes: `frame(payload)` = u32 little-endian length + payload (msgpack), and `FrameReader`
reassembles frames from whatever the non-blocking reads return.

Every process the project starts dies with its parent: the parent puts its pid in the child's environment
(`child_env`, `PARENT_PID_ENV`) and the child, first thing, asks the kernel for a signal when that parent
goes (`die_with_parent`, PR_SET_PDEATHSIG), then checks it has not gone already. Sessions of their own keep
a terminal's Ctrl-C from the children; this keeps a SIGKILL of the parent from leaving them running (the
drives enabled, the weld going on). Started by systemd (no such variable) nothing changes.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import struct
import sys
import time

from weldctl.errors import WeldctlError

_LEN = struct.Struct("<I")
PARENT_PID_ENV = "WELDCTL_PARENT_PID"  # set by the spawner to its own pid; read (and removed) by die_with_parent
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def child_env(env: dict | None = None) -> dict:
    """The environment for a child that must die with this process (see `die_with_parent`)."""
    return {**(os.environ if env is None else env), PARENT_PID_ENV: str(os.getpid())}


def die_with_parent(signum: int = signal.SIGTERM) -> bool:
    """In a child started with `child_env`: the kernel sends `signum` when the parent (its spawning thread)
    ends. Exits at once (status 128 + signum) if the parent is already gone: it may have died between the
    fork and this call, before the request was in place. The variable is removed so that a grandchild started
    otherwise does not inherit a stale parent. False (nothing done) without the variable or off Linux."""
    value = os.environ.pop(PARENT_PID_ENV, None)
    if not value:
        return False
    try:
        expected = int(value)
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signum), 0, 0, 0) != 0:
            return False
    except (ValueError, OSError, AttributeError):
        return False
    if os.getppid() != expected:
        os._exit(128 + int(signum))
    return True
MAX_FRAME_BYTES = 64 << 20  # a longer length prefix means a corrupt stream


def frame(payload: bytes) -> bytes:
    """One frame: the payload's length (u32 LE) then the payload."""
    return _LEN.pack(len(payload)) + payload


class FrameReader:
    """Reassembles frames from a byte stream delivered in arbitrary pieces. Not thread safe."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[bytes]:
        """Add bytes; return every frame now complete, in order. Raises WeldctlError on a corrupt length."""
        self._buf += data
        out = []
        while len(self._buf) >= 4:
            (n,) = _LEN.unpack_from(self._buf, 0)
            if n > MAX_FRAME_BYTES:
                raise WeldctlError(f"corrupt frame stream: length {n} above {MAX_FRAME_BYTES}")
            if len(self._buf) < 4 + n:
                break
            out.append(bytes(self._buf[4:4 + n]))
            del self._buf[:4 + n]
        return out


class Child:
    """A spawned `python -m module` with its three pipes (parent ends: `stdin_fd` write, `stdout_fd` and
    `stderr_fd` read, all non-blocking)."""

    def __init__(self, module: str, args: list[str], what: str) -> None:
        """Spawn it. Not real-time safe (1-10 ms). Raises WeldctlError naming `what` if it cannot start."""
        self.what = what
        self.returncode: int | None = None
        argv = [sys.executable, "-m", module, *args]
        in_r, in_w = os.pipe()
        out_r, out_w = os.pipe()
        err_r, err_w = os.pipe()
        actions = [(os.POSIX_SPAWN_DUP2, in_r, 0), (os.POSIX_SPAWN_DUP2, out_w, 1), (os.POSIX_SPAWN_DUP2, err_w, 2)]
        try:
            self.pid = os.posix_spawn(sys.executable, argv, child_env(), file_actions=actions, setsid=True,
                                      setsigmask=(), scheduler=(os.SCHED_OTHER, os.sched_param(0)))
        except OSError as exc:
            for fd in (in_w, out_r, err_r):
                os.close(fd)
            raise WeldctlError(f"cannot start the {what} process: {exc}") from exc
        finally:
            for fd in (in_r, out_w, err_w):
                os.close(fd)
        self.stdin_fd, self.stdout_fd, self.stderr_fd = in_w, out_r, err_r
        for fd in (in_w, out_r, err_r):
            os.set_blocking(fd, False)
        self._queued = bytearray()  # request bytes the pipe has not taken yet (queue / flush)

    def queue(self, *parts) -> None:
        """Append whole requests (bytes-like parts) to the outgoing queue; `flush` moves them on."""
        for part in parts:
            self._queued += part

    @property
    def queued_bytes(self) -> int:
        return len(self._queued)

    def flush(self) -> None:
        """Write what the request pipe takes now of the queue. Never blocks; OSError (EPIPE) once the child
        is gone, after which the queue is dropped."""
        if not self._queued:
            return
        try:
            k = self.write(self._queued)
        except OSError:
            self._queued.clear()
            raise
        if k:
            del self._queued[:k]

    def write(self, data) -> int:
        """Write what the request pipe takes now (0 when full); raises OSError (EPIPE) if the child is gone."""
        if self.stdin_fd < 0:
            raise BrokenPipeError(f"{self.what}: input already closed")
        try:
            return os.write(self.stdin_fd, data)
        except (BlockingIOError, InterruptedError):
            return 0

    def read(self, max_bytes: int = 1 << 20) -> bytes:
        """What the reply pipe holds now (b"" when empty or at EOF). Never blocks."""
        if self.stdout_fd < 0:
            return b""
        try:
            return os.read(self.stdout_fd, max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""

    def end_input(self) -> None:
        """EOF on the request pipe (never blocks); the child finishes its work and exits."""
        if self.stdin_fd >= 0:
            os.close(self.stdin_fd)
            self.stdin_fd = -1

    def stderr_text(self) -> str:
        try:
            return os.read(self.stderr_fd, 4096).decode(errors="replace").strip() if self.stderr_fd >= 0 else ""
        except OSError:
            return ""

    def poll_exit(self) -> bool:
        """True once the child has exited (reaped; `returncode` set). Never blocks."""
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid == 0:
                return False
            self.returncode = os.waitstatus_to_exitcode(status)
        return True

    def error(self) -> str | None:
        """Why an exited child failed (its stderr), None while it runs or after a clean exit."""
        if self.returncode in (None, 0):
            return None
        return f"{self.what} exited with {self.returncode}: {self.stderr_text() or 'no message'}"

    def close(self, timeout_s: float = 10.0) -> None:
        """EOF, wait for the exit (then kill it), close the pipes. Blocks; not for the cycle. Idempotent."""
        self.end_input()
        deadline = time.monotonic() + timeout_s
        while not self.poll_exit():
            if time.monotonic() > deadline:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(self.pid, 9)
                deadline = float("inf")
            time.sleep(0.005)
        for name in ("stdout_fd", "stderr_fd"):
            fd = getattr(self, name)
            if fd >= 0:
                os.close(fd)
                setattr(self, name, -1)


def become_background(avoid_cpu: int = -1) -> None:
    """In a child: SCHED_OTHER (posix_spawn already did it; a child started otherwise inherits the parent's
    SCHED_FIFO), every CPU but the cycle's (an inherited pinning is given up), nice 5. Each step where
    permitted."""
    with contextlib.suppress(OSError, AttributeError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    with contextlib.suppress(OSError, AttributeError):
        cpus = set(range(os.cpu_count() or 1)) - {avoid_cpu}
        if cpus:
            os.sched_setaffinity(0, cpus)
    with contextlib.suppress(OSError):
        os.nice(5)
