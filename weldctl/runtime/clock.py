"""Clocks for the cycle: CLOCK_MONOTONIC with absolute-deadline sleeps, and a virtual clock for lockstep."""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import os
import time
from typing import Protocol

from weldctl.errors import WeldctlError

CLOCK_MONOTONIC = time.CLOCK_MONOTONIC
TFD_CLOEXEC = os.O_CLOEXEC  # timerfd_create(2): TFD_CLOEXEC has the value of O_CLOEXEC
TFD_TIMER_ABSTIME = 1  # <sys/timerfd.h>: TFD_TIMER_ABSTIME = 1 << 0
TIMER_ABSTIME = 1  # <time.h>, for clock_nanosleep(2)
SLEEPERS = ("timerfd", "nanosleep", "sleep")


class Clock(Protocol):
    """What the scheduler needs from a clock: read it, and sleep until an absolute time on it."""

    def now_ns(self) -> int:
        """Nanoseconds on this clock. Real-time safe."""
        ...

    def sleep_until_ns(self, deadline_ns: int, spin_ns: int = 0) -> None:
        """Return at or after `deadline_ns`; the last `spin_ns` before it are busy-waited. Real-time safe."""
        ...

    # Optional: `last_wake_late_ns`, how late the kernel's wake-up came relative to the sleep's own target
    # (`deadline_ns - spin_ns`), -1 when the last call did not sleep. The scheduler records it when present.


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


class _TimerFd:
    """A CLOCK_MONOTONIC timerfd armed with absolute expiry times (timerfd_create(2)), through ctypes.

    An absolute expiry is immune to the gap between reading the clock and arming the timer, and the kernel's
    timerfd hrtimer is started without the per-task timer slack that nanosleep applies to SCHED_OTHER tasks.
    """

    def __init__(self) -> None:
        libc_name = ctypes.util.find_library("c") or "libc.so.6"
        try:
            libc = ctypes.CDLL(libc_name, use_errno=True)
            self._create = libc.timerfd_create
            self._settime = libc.timerfd_settime
        except (OSError, AttributeError) as exc:
            raise WeldctlError(f"timerfd is not available through {libc_name}: {exc}") from exc
        self._create.argtypes = (ctypes.c_int, ctypes.c_int)
        self._create.restype = ctypes.c_int
        self._settime.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec), ctypes.c_void_p)
        self._settime.restype = ctypes.c_int
        fd = self._create(CLOCK_MONOTONIC, TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise WeldctlError(f"timerfd_create(CLOCK_MONOTONIC) failed: {os.strerror(err)}")
        self.fd = fd
        # Preallocated: arming the timer in the cycle touches only these two fields and this buffer.
        self._spec = _Itimerspec()
        self._spec_ref = ctypes.byref(self._spec)
        self._read_bufs = [bytearray(8)]

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self._spec.it_value.tv_sec = deadline_ns // 1_000_000_000
        self._spec.it_value.tv_nsec = deadline_ns % 1_000_000_000
        if self._settime(self.fd, TFD_TIMER_ABSTIME, self._spec_ref, None) != 0:
            # Cannot happen with a valid fd and a normalised timespec; fall back, never raise in the cycle.
            delay_ns = deadline_ns - time.clock_gettime_ns(CLOCK_MONOTONIC)
            if delay_ns > 0:
                time.sleep(delay_ns * 1e-9)
            return
        # Blocks until expiry (an expiry already in the past returns at once); PEP 475 retries on EINTR.
        os.readv(self.fd, self._read_bufs)

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class _NanoSleep:
    """clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) through ctypes (Python's stdlib does not expose it).

    Unlike timerfd, the kernel applies the thread's timer slack to this sleep (50 µs by default for
    SCHED_OTHER threads; none under SCHED_FIFO), so it is only as good as `prctl(PR_SET_TIMERSLACK)` makes it.
    """

    def __init__(self) -> None:
        libc_name = ctypes.util.find_library("c") or "libc.so.6"
        try:
            self._nanosleep = ctypes.CDLL(libc_name, use_errno=True).clock_nanosleep
        except (OSError, AttributeError) as exc:
            raise WeldctlError(f"clock_nanosleep is not available through {libc_name}: {exc}") from exc
        self._nanosleep.argtypes = (ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Timespec), ctypes.c_void_p)
        self._nanosleep.restype = ctypes.c_int
        self._ts = _Timespec()  # preallocated, as for the timerfd
        self._ts_ref = ctypes.byref(self._ts)

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self._ts.tv_sec = deadline_ns // 1_000_000_000
        self._ts.tv_nsec = deadline_ns % 1_000_000_000
        # Returns EINTR (as its return value, not errno) on a signal: sleep again to the same absolute time.
        while self._nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, self._ts_ref, None) == errno.EINTR:
            pass

    def close(self) -> None:
        """Nothing to release."""


class MonotonicClock:
    """CLOCK_MONOTONIC (never stepped by NTP or date changes) with an absolute-deadline sleep.

    sleeper="timerfd" arms a timerfd at the absolute deadline; sleeper="nanosleep" calls
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME) through ctypes; sleeper="sleep" uses
    time.sleep(deadline - now), which on Python >= 3.11 is clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)
    on the deadline CPython derives from its own monotonic read (bpo-21302), so both are absolute to within
    one clock read. Python's stdlib has no clock_nanosleep of its own. Compare them on the target with
    `weldctl bench latency --sleeper ...` (or all at once with `--matrix`).

    `last_wake_late_ns` is how late the kernel woke the thread relative to the sleep's target (the deadline
    minus the busy-wait tail), -1 if the last call did not sleep: when its tail exceeds the tail length, the
    tail was too short for that wake-up (or the CPU was taken away).
    """

    real_time = True  # a real clock: the scheduler sets the thread's timer slack for it

    def __init__(self, sleeper: str = "timerfd") -> None:
        if sleeper not in SLEEPERS:
            raise WeldctlError(f"clock sleeper {sleeper!r} is not one of {', '.join(SLEEPERS)}")
        self.sleeper = sleeper
        self._timerfd = _TimerFd() if sleeper == "timerfd" else None
        self._nanosleep = _NanoSleep() if sleeper == "nanosleep" else None
        self.last_wake_late_ns = -1

    def now_ns(self) -> int:
        """CLOCK_MONOTONIC in ns. Real-time safe."""
        return time.clock_gettime_ns(CLOCK_MONOTONIC)

    def sleep_until_ns(self, deadline_ns: int, spin_ns: int = 0) -> None:
        """Sleep to `deadline_ns - spin_ns`, then busy-wait to `deadline_ns`. Real-time safe (never early)."""
        coarse_ns = deadline_ns - spin_ns
        now = time.clock_gettime_ns(CLOCK_MONOTONIC)
        if coarse_ns > now:
            if self._timerfd is not None:
                self._timerfd.sleep_until_ns(coarse_ns)
            elif self._nanosleep is not None:
                self._nanosleep.sleep_until_ns(coarse_ns)
            else:
                time.sleep((coarse_ns - now) * 1e-9)
            self.last_wake_late_ns = time.clock_gettime_ns(CLOCK_MONOTONIC) - coarse_ns
        else:
            self.last_wake_late_ns = -1
        # The tail spins on the clock itself, so the wake-up can only be late, never early.
        while time.clock_gettime_ns(CLOCK_MONOTONIC) < deadline_ns:
            pass

    def close(self) -> None:
        """Release the timerfd. Not real-time safe; idempotent."""
        if self._timerfd is not None:
            self._timerfd.close()


class VirtualClock:
    """A clock that only moves when told: a sleep jumps straight to the deadline (lockstep runs, tests)."""

    real_time = False

    def __init__(self, start_ns: int = 0) -> None:
        self._now_ns = int(start_ns)
        self.sleeps = 0

    def now_ns(self) -> int:
        """Current virtual time in ns. Real-time safe."""
        return self._now_ns

    def sleep_until_ns(self, deadline_ns: int, spin_ns: int = 0) -> None:
        """Jump to `deadline_ns` if it lies ahead; a past deadline leaves the clock alone. Real-time safe."""
        self.sleeps += 1
        if deadline_ns > self._now_ns:
            self._now_ns = int(deadline_ns)

    def advance_ns(self, dt_ns: int) -> None:
        """Let `dt_ns` of virtual time pass, e.g. the simulated compute time of one cycle."""
        if dt_ns < 0:
            raise ValueError(f"a virtual clock cannot run backwards (dt_ns = {dt_ns})")
        self._now_ns += int(dt_ns)

    def close(self) -> None:
        """Nothing to release; present so both clocks share one lifecycle."""
