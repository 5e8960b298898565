"""The cycle's fixed-period scheduler (absolute deadlines, counted overruns) and the real-time process setup.

Deadlines are `start_ns + k * period_ns`, never "now + period", so the schedule cannot drift. A cycle that
ends after its next deadline is an overrun: if it is late by less than one period the next cycle starts at
once (phase kept); if one or more whole deadlines have passed they are counted as missed and the schedule
skips to the first deadline still in the future. Nothing is ever absorbed silently.

Garbage collection (documented choice): `warm_up_done()` runs a full collection, then `gc.freeze()` moves
every surviving object into the permanent generation, and turns automatic collection off. CPython triggers an
automatic collection when the count of newly allocated *container* objects passes a threshold, at whatever
allocation happens to cross it, and a full pass over the daemon's heap is whole cycles: measured on the
2-core dev box with numpy, pinocchio, both robot models and the cell loaded (~39 000 tracked objects), a
full gc.collect() took 12.6 ms p50 before the freeze; after it, collect(0), (1) and (2) took 0.1-0.3 µs
p50 and at most 6 µs. So the cycle calls `GcBudget.step()` from its publish stage: every `every_cycles`
cycles it collects generation 0, and every `full_every_steps` such steps generations 0-1, timing each
(`max_us`). Frozen objects are never scanned again, and a hot path that creates no containers leaves
nothing for either pass to do; `collected` counting up means some code builds reference cycles.

Wake-up lateness (measured on the shared 2-core KVM dev box, 5 ms period, `weldctl bench latency --matrix`):
the kernel's timer wake-up itself arrives 50-170 µs late at p50 whatever the sleeper (timerfd,
clock_nanosleep, time.sleep, select) or policy, and its p99 under SCHED_FIFO is 130-650 µs: that is the
virtual machine's timer delivery, and the busy-wait tail (`busy_wait_s`, default 300 µs) exists to absorb
it. Under SCHED_OTHER the p99 is 1-5 ms at any tail length, and /proc/self/schedstat's run delay accounts for
most late cycles: other processes on the box hold the CPU. Under SCHED_FIFO the run delay is ~0, yet about
1% of cycles are still 0.2-7 ms late: the hypervisor takes the vCPU away (a SCHED_FIFO busy loop pinned to
one CPU sees clock gaps of up to 4 ms, 1-7 % of wall time, with no run delay). No setting inside the
guest removes that part. The timer slack is set to 1 ns at `start()`: it does not touch timerfd (the
kernel arms it without slack) but shortens clock_nanosleep/select wake-ups by ~30-60 µs at p50.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import resource
import sys
import threading
import time

from weldctl.errors import WeldctlError
from weldctl.runtime.clock import Clock, MonotonicClock
from weldctl.runtime.stats import Histogram

log = logging.getLogger("weldctl.runtime")

MCL_CURRENT = 1  # <sys/mman.h>
MCL_FUTURE = 2
PR_SET_TIMERSLACK = 29  # <linux/prctl.h>
PR_GET_TIMERSLACK = 30
CAP_IPC_LOCK = 14  # <linux/capability.h>
DEFAULT_BUSY_WAIT_S = 0.0003  # see the module docstring: covers the VM's timer wake-up p99 under SCHED_FIFO
DEFAULT_TIMER_SLACK_NS = 1
# `weldctl demo` and `weldctl bench io` run the daemon SCHED_FIFO at this priority where permitted: on two
# cores shared with sim-cell (and whatever else runs), a time-shared daemon is preempted for milliseconds
# (lateness p99 1.3 ms) and overruns; under SCHED_FIFO its lateness p99 was 0.12 ms (`weldctl bench latency
# --matrix`). The simulated cell runs SCHED_FIFO 10 below it: it stands for hardware, which does not stall for
# the 30-40 ms its drives' watchdogs take for a lost master (it did, time-shared, while other work loaded both
# cores). The kernel's RT throttling keeps 5 % for others.
DEMO_FIFO_PRIORITY = 50
POLICY_NAMES = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR",
                os.SCHED_BATCH: "SCHED_BATCH", os.SCHED_IDLE: "SCHED_IDLE"}


class Scheduler:
    """Fixed-period wake-ups on absolute deadlines of an injected clock.

    Usage: `start()` once, then each cycle `lateness_ns = wait_next()` followed by the cycle's work.
    `wait_next()` returns how late the wake-up was relative to the deadline it served (>= 0 on a
    real clock with the busy-wait tail; 0 on a virtual clock unless the caller ran past the deadline).
    `wake_lateness` records how late the kernel woke the thread relative to the start of the busy-wait
    tail (clocks that report it): where it exceeds `busy_wait_s`, the tail was too short for that wake-up.

    `start()` sets the calling thread's timer slack to `timer_slack_ns` on a real clock (0 leaves it): the
    slack is per thread, and the thread that starts the schedule is the one that sleeps on it.
    """

    def __init__(self, period_s: float, clock: Clock | None = None, busy_wait_s: float = DEFAULT_BUSY_WAIT_S,
                 timer_slack_ns: int = DEFAULT_TIMER_SLACK_NS) -> None:
        if not period_s > 0.0:
            raise WeldctlError(f"scheduler period_s = {period_s} must be positive")
        if not 0.0 <= busy_wait_s < period_s:
            raise WeldctlError(
                f"scheduler busy_wait_s = {busy_wait_s} must lie in [0, period_s = {period_s})"
            )
        self.period_ns = round(period_s * 1e9)
        self.period_s = self.period_ns * 1e-9
        if timer_slack_ns < 0:
            raise WeldctlError(f"scheduler timer_slack_ns = {timer_slack_ns} must not be negative")
        self.busy_wait_ns = round(busy_wait_s * 1e9)
        self.timer_slack_ns = int(timer_slack_ns)
        self.timer_slack_ns_in_effect = -1  # read back at start() on a real clock
        self.warnings: list[str] = []
        self.clock = clock if clock is not None else MonotonicClock()
        self._reports_wake = hasattr(self.clock, "last_wake_late_ns")
        self.lateness = Histogram(bin_ns=1000, n_bins=max(1000, 4 * self.period_ns // 1000))
        self.wake_lateness = Histogram(bin_ns=1000, n_bins=max(1000, 4 * self.period_ns // 1000))
        self.start_ns = 0
        self.deadline_ns = 0  # deadline served by the last wait_next()
        self.cycle = 0  # index k of that deadline: deadline_ns == start_ns + k * period_ns
        self.cycles = 0  # wake-ups served (cycle minus the deadlines skipped)
        self.overruns = 0  # cycles whose work ended after the next deadline
        self.missed_deadlines = 0  # deadlines skipped because the work ended a whole period or more late
        self.consecutive_overruns = 0
        self.max_consecutive_overruns = 0
        self.last_skipped = 0  # deadlines skipped by the last wait_next()
        self.last_lateness_ns = 0
        self._started = False

    @classmethod
    def from_config(cls, cfg, clock: Clock | None = None) -> Scheduler:
        """From a `weldctl.config.Scheduler` section (period_s, busy_wait_s, timer_slack_ns)."""
        return cls(cfg.period_s, clock, busy_wait_s=cfg.busy_wait_s,
                   timer_slack_ns=getattr(cfg, "timer_slack_ns", DEFAULT_TIMER_SLACK_NS))

    def start(self, start_ns: int | None = None) -> None:
        """Anchor the schedule: deadline k is `start_ns + k * period_ns`; the first wait_next() serves k = 1.
        Defaults to the clock's now. Not real-time safe (call once before the loop)."""
        if getattr(self.clock, "real_time", False):
            if self.timer_slack_ns > 0:
                warning = set_timer_slack(self.timer_slack_ns)
                if warning is not None and warning not in self.warnings:
                    self.warnings.append(warning)
                    log.warning("scheduler: %s", warning)
            self.timer_slack_ns_in_effect = read_timer_slack_ns()
        self.start_ns = self.clock.now_ns() if start_ns is None else int(start_ns)
        self.deadline_ns = self.start_ns
        self.cycle = 0
        self._started = True

    def wait_next(self) -> int:
        """Sleep to the next deadline and return the wake-up lateness in ns. Real-time safe: never blocks
        beyond the deadline, allocates nothing, logs nothing; overruns and skips are only counted."""
        if not self._started:
            self.start()
        clock = self.clock
        period = self.period_ns
        nxt = self.deadline_ns + period
        now = clock.now_ns()
        skipped = 0
        if now > nxt:
            self.overruns += 1
            self.consecutive_overruns += 1
            if self.consecutive_overruns > self.max_consecutive_overruns:
                self.max_consecutive_overruns = self.consecutive_overruns
            late = now - nxt
            if late >= period:
                # Whole periods passed without a cycle: count them and rejoin the grid at the next future
                # deadline instead of firing a burst of catch-up cycles.
                skipped = late // period + 1
                nxt += skipped * period
                self.missed_deadlines += skipped
        else:
            self.consecutive_overruns = 0
        clock.sleep_until_ns(nxt, self.busy_wait_ns)
        lateness = clock.now_ns() - nxt
        if self._reports_wake:
            wake = clock.last_wake_late_ns
            if wake >= 0:
                self.wake_lateness.record(wake)
        self.deadline_ns = nxt
        self.cycle += skipped + 1
        self.cycles += 1
        self.last_skipped = skipped
        self.last_lateness_ns = lateness
        self.lateness.record(lateness)
        return lateness

    @property
    def overrun_fraction(self) -> float:
        """Overruns per served cycle (0 before the first)."""
        return self.overruns / self.cycles if self.cycles else 0.0

    @property
    def stats(self) -> dict:
        """Plain numbers for status and telemetry. Not real-time safe (computes percentiles)."""
        return {
            "period_s": self.period_s,
            "cycle": self.cycle,
            "cycles": self.cycles,
            "overruns": self.overruns,
            "missed_deadlines": self.missed_deadlines,
            "consecutive_overruns": self.consecutive_overruns,
            "max_consecutive_overruns": self.max_consecutive_overruns,
            "overrun_fraction": self.overrun_fraction,
            "lateness": self.lateness.summary_us(),
            "wake_lateness": self.wake_lateness.summary_us(),
            "busy_wait_s": self.busy_wait_ns * 1e-9,
            "timer_slack_ns": self.timer_slack_ns_in_effect,
        }

    def reset_stats(self) -> None:
        """Forget counters and lateness (e.g. after warm-up); the schedule itself is kept."""
        self.lateness.reset()
        self.wake_lateness.reset()
        self.cycles = self.overruns = self.missed_deadlines = 0
        self.consecutive_overruns = self.max_consecutive_overruns = 0


def _libc():
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def _has_capability(bit: int) -> bool:
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except OSError:
        return False
    return False


def set_timer_slack(slack_ns: int) -> str | None:
    """prctl(PR_SET_TIMERSLACK, slack_ns) for the calling thread; a warning string if refused, else None.
    Not real-time safe."""
    try:
        if _libc().prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(slack_ns), 0, 0, 0) != 0:
            return f"prctl(PR_SET_TIMERSLACK, {slack_ns}) failed: {os.strerror(ctypes.get_errno())}"
    except (OSError, AttributeError) as exc:
        return f"prctl(PR_SET_TIMERSLACK) unavailable: {exc}"
    return None


def read_timer_slack_ns() -> int:
    """The calling thread's timer slack in ns (prctl PR_GET_TIMERSLACK: /proc only has the main thread's),
    -1 if unavailable. Not real-time safe."""
    try:
        prctl = _libc().prctl
        prctl.restype = ctypes.c_long
        slack = prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    except (OSError, AttributeError):
        return -1
    return int(slack) if slack >= 0 else -1


def apply_realtime(
    *, cpu: int = -1, fifo_priority: int = 0, mlockall: bool = False, timer_slack_ns: int = DEFAULT_TIMER_SLACK_NS
) -> list[str]:
    """Apply the process's real-time settings where permitted; return one warning per setting that failed
    (each also logged once). Not real-time safe: call at setup, before the loop.

    cpu >= 0 pins the process to that CPU; fifo_priority > 0 requests SCHED_FIFO at that priority; mlockall
    locks current and future pages; timer_slack_ns > 0 sets the timer slack of the calling thread
    (prctl PR_SET_TIMERSLACK: the kernel otherwise lets SCHED_OTHER sleeps end up to 50 µs late).
    """
    warnings: list[str] = []
    if threading.active_count() > 1:
        warnings.append(
            f"{threading.active_count() - 1} other Python thread(s) alive: each can hold the GIL for up to "
            f"sys.getswitchinterval() = {sys.getswitchinterval() * 1e3:.1f} ms inside a cycle"
        )
    if cpu >= 0:
        try:
            os.sched_setaffinity(0, {cpu})
        except (OSError, ValueError) as exc:
            warnings.append(f"scheduler.cpu = {cpu}: sched_setaffinity refused ({exc}); running unpinned")
    if fifo_priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
        except (OSError, ValueError) as exc:
            warnings.append(
                f"scheduler.fifo_priority = {fifo_priority}: SCHED_FIFO refused ({exc}); needs CAP_SYS_NICE "
                f"or LimitRTPRIO >= {fifo_priority}; running SCHED_OTHER"
            )
    if mlockall:
        warnings.extend(_mlockall())
    if timer_slack_ns > 0:
        warning = set_timer_slack(timer_slack_ns)
        if warning is not None:
            warnings.append(warning)
    for w in warnings:
        log.warning("real-time setup: %s", w)
    return warnings


def _mlockall() -> list[str]:
    soft, hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and hard != soft:
        try:
            resource.setrlimit(resource.RLIMIT_MEMLOCK, (hard, hard))
        except (OSError, ValueError) as exc:
            log.debug("raising RLIMIT_MEMLOCK to its hard limit failed: %s", exc)
        soft = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
    if soft != resource.RLIM_INFINITY and not _has_capability(CAP_IPC_LOCK):
        # With MCL_FUTURE under a finite limit, every later mmap beyond the limit fails: numpy allocations
        # would start raising MemoryError mid-run. Better to run unlocked and say so.
        return [f"scheduler.mlockall = true: skipped, RLIMIT_MEMLOCK is {soft} bytes and no CAP_IPC_LOCK "
                f"(set LimitMEMLOCK=infinity); memory stays pageable"]
    try:
        if _libc().mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return [f"scheduler.mlockall = true: mlockall failed ({os.strerror(ctypes.get_errno())}); "
                    f"memory stays pageable"]
    except (OSError, AttributeError) as exc:
        return [f"scheduler.mlockall = true: mlockall unavailable ({exc})"]
    return []


def apply_realtime_config(cfg) -> list[str]:
    """`apply_realtime` from a `weldctl.config.Scheduler` section. Not real-time safe."""
    return apply_realtime(cpu=cfg.cpu, fifo_priority=cfg.fifo_priority, mlockall=cfg.mlockall,
                          timer_slack_ns=getattr(cfg, "timer_slack_ns", DEFAULT_TIMER_SLACK_NS))


def _status_fields(text: str, names: tuple[str, ...]) -> dict[str, int]:
    """Integer fields (first number after the colon) of a /proc/<pid>/status text."""
    out = {}
    for line in text.splitlines():
        key, _, rest = line.partition(":")
        if key in names:
            try:
                out[key] = int(rest.split()[0])
            except (IndexError, ValueError):
                pass
    return out


def realtime_state() -> dict:
    """What is in effect for this process now: policy, priority, nice, CPUs, timer slack, locked memory.
    For reports and for `restore_realtime`. Not real-time safe."""
    policy = os.sched_getscheduler(0)
    try:
        with open("/proc/self/status") as f:
            locked_kb = _status_fields(f.read(), ("VmLck",)).get("VmLck", -1)
    except OSError:
        locked_kb = -1
    return {"policy": POLICY_NAMES.get(policy, str(policy)), "priority": os.sched_getparam(0).sched_priority,
            "nice": os.getpriority(os.PRIO_PROCESS, 0), "cpus": sorted(os.sched_getaffinity(0)),
            "timer_slack_ns": read_timer_slack_ns(), "locked_kb": locked_kb}


def restore_realtime(state: dict) -> list[str]:
    """Put back what `realtime_state()` returned (policy, CPUs, timer slack; unlock memory if it was not
    locked), e.g. after a benchmark inside a longer-lived process. Returns a warning per failure. Not
    real-time safe."""
    warnings = []
    inverse = {name: num for num, name in POLICY_NAMES.items()}
    try:
        os.sched_setscheduler(0, inverse[state["policy"]], os.sched_param(state["priority"]))
    except (KeyError, OSError, ValueError) as exc:
        warnings.append(f"restoring {state['policy']} failed: {exc}")
    try:
        os.sched_setaffinity(0, state["cpus"])
    except (OSError, ValueError) as exc:
        warnings.append(f"restoring the CPU set {state['cpus']} failed: {exc}")
    if state["timer_slack_ns"] > 0:
        warning = set_timer_slack(state["timer_slack_ns"])
        if warning is not None:
            warnings.append(warning)
    if state["locked_kb"] == 0 and realtime_state()["locked_kb"] > 0:
        try:
            _libc().munlockall()
        except (OSError, AttributeError) as exc:
            warnings.append(f"munlockall unavailable: {exc}")
    return warnings


def _clk_tck() -> int:
    try:
        return os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError):
        return 100


def read_stat_steal_ticks(text: str) -> int:
    """The steal column (8th value) of /proc/stat's aggregate `cpu` line, in USER_HZ ticks; 0 if absent."""
    for line in text.splitlines():
        if line.startswith("cpu "):
            fields = line.split()
            return int(fields[8]) if len(fields) > 8 else 0
    return 0


def process_counters() -> dict:
    """Counters that explain lateness, to difference over a run (`counters_delta`): the host's steal time
    over all CPUs (/proc/stat), this process's run-queue delay (/proc/self/schedstat: runnable but not
    running, i.e. other tasks of this kernel had the CPU), its voluntary/involuntary context switches, its
    CPU time and the wall clock. Not real-time safe."""
    out = {"wall_ns": time.monotonic_ns(), "cpu_ns": time.process_time_ns(), "steal_ns": -1, "run_delay_ns": -1,
           "voluntary_ctxt_switches": -1, "nonvoluntary_ctxt_switches": -1}
    try:
        with open("/proc/stat") as f:
            out["steal_ns"] = read_stat_steal_ticks(f.read()) * 1_000_000_000 // _clk_tck()
    except OSError:
        pass
    try:
        with open("/proc/self/schedstat") as f:
            out["run_delay_ns"] = int(f.read().split()[1])
    except (OSError, IndexError, ValueError):
        pass
    try:
        with open("/proc/self/status") as f:
            fields = _status_fields(f.read(), ("voluntary_ctxt_switches", "nonvoluntary_ctxt_switches"))
        out.update(fields)
    except OSError:
        pass
    return out


def counters_delta(before: dict, after: dict) -> dict:
    """What happened between two `process_counters()`: steal_ms (all CPUs; the hypervisor's own count, which
    can read low), run_delay_ms, voluntary/involuntary context switches, cpu_percent of one CPU. A counter
    unreadable at either end reads -1."""
    def d(key):
        return after[key] - before[key] if after[key] >= 0 and before[key] >= 0 else -1

    wall = after["wall_ns"] - before["wall_ns"]
    steal, delay = d("steal_ns"), d("run_delay_ns")
    return {"steal_ms": steal / 1e6 if steal >= 0 else -1.0, "run_delay_ms": delay / 1e6 if delay >= 0 else -1.0,
            "voluntary_ctxt_switches": d("voluntary_ctxt_switches"),
            "involuntary_ctxt_switches": d("nonvoluntary_ctxt_switches"),
            "cpu_percent": 100.0 * (after["cpu_ns"] - before["cpu_ns"]) / wall if wall > 0 else 0.0}


class GcBudget:
    """Garbage collection under the cycle's control (see the module docstring for the reasoning).

    `warm_up_done()` after the first cycles (imports done, workspaces allocated, caches filled);
    `step()` once per cycle from the publish stage; `restore()` at shutdown.
    """

    def __init__(self, every_cycles: int = 20, full_every_steps: int = 50) -> None:
        if every_cycles < 1 or full_every_steps < 1:
            raise ValueError(f"every_cycles = {every_cycles}, full_every_steps = {full_every_steps} "
                             "must be at least 1")
        self.every_cycles = every_cycles
        self.full_every_steps = full_every_steps
        self._cycle = 0
        self._steps = 0
        self.collections = 0
        self.collected = 0  # unreachable objects found (should stay 0 for a well-behaved cycle)
        self.last_ns = 0
        self.max_ns = 0
        self._was_enabled = gc.isenabled()
        self.frozen = 0

    def warm_up_done(self) -> int:
        """Collect everything, freeze the survivors, disable automatic collection; returns the frozen
        object count. Not real-time safe (a full collection)."""
        self._was_enabled = gc.isenabled()
        gc.collect()
        gc.freeze()
        gc.disable()
        self.frozen = gc.get_freeze_count()
        return self.frozen

    def step(self) -> None:
        """Every `every_cycles` calls collect generation 0 (every `full_every_steps` such collections
        generations 0 and 1); time it. Real-time safe within the measured budget (`max_ns`)."""
        self._cycle += 1
        if self._cycle < self.every_cycles:
            return
        self._cycle = 0
        self._steps += 1
        generation = 0
        if self._steps >= self.full_every_steps:
            self._steps = 0
            generation = 1
        t0 = time.perf_counter_ns()
        self.collected += gc.collect(generation)
        dt = time.perf_counter_ns() - t0
        self.collections += 1
        self.last_ns = dt
        if dt > self.max_ns:
            self.max_ns = dt

    def restore(self) -> None:
        """Unfreeze and give automatic collection back its previous state. Not real-time safe."""
        gc.unfreeze()
        if self._was_enabled:
            gc.enable()

    @property
    def stats(self) -> dict:
        return {"collections": self.collections, "collected": self.collected, "frozen": self.frozen,
                "last_us": self.last_ns / 1e3, "max_us": self.max_ns / 1e3}
