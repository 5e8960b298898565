"""`weldctl bench latency`: the scheduler running empty cycles, wake-up lateness p50/p99/p99.9/max (cf. LinuxCNC's)."""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys

from weldctl.errors import WeldctlError
from weldctl.runtime.clock import SLEEPERS, Clock, MonotonicClock
from weldctl.runtime.scheduler import (
    DEFAULT_BUSY_WAIT_S,
    DEFAULT_TIMER_SLACK_NS,
    Scheduler,
    apply_realtime,
    counters_delta,
    process_counters,
    realtime_state,
    restore_realtime,
)

LATE_THRESHOLD_US = 200.0  # the p99 target: a cycle later than this is "late" in the attribution


class RunDelayProbe:
    """This process's run-queue delay (ns runnable but not running) from /proc/self/schedstat, read through one
    open descriptor so a read costs a few µs. None of it is real-time code: the latency test only."""

    def __init__(self) -> None:
        try:
            self._fd = os.open("/proc/self/schedstat", os.O_RDONLY)
        except OSError:
            self._fd = -1

    def read_ns(self) -> int:
        if self._fd < 0:
            return 0
        return int(os.pread(self._fd, 128, 0).split()[1])

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


def attribute_late_cycles(lateness_ns, run_delay_ns, threshold_ns: int) -> tuple[int, int]:
    """(late cycles, late cycles the run queue explains): a cycle later than `threshold_ns` whose run-delay
    growth over the same wait is at least half its lateness was held off the CPU by other tasks of this
    kernel; the rest were late with the CPU to themselves as far as this kernel knows (the timer, or the
    hypervisor taking the vCPU away)."""
    late = explained = 0
    for lat, delay in zip(lateness_ns, run_delay_ns, strict=True):
        if lat > threshold_ns:
            late += 1
            if 2 * delay >= lat:
                explained += 1
    return late, explained


def latency_test(duration_s: float, period_s: float, busy_wait_s: float, clock: Clock | None = None,
                 timer_slack_ns: int = DEFAULT_TIMER_SLACK_NS) -> dict:
    """Run the scheduler for `duration_s` doing nothing; return lateness statistics (µs), overrun counts, and
    what explains them: the wake-up lateness before the busy-wait tail, the timer slack and policy in effect,
    steal time, run-queue delay and context switches during the run, and the late cycles' attribution.

    Blocks for `duration_s` of the clock's time (instant on a VirtualClock)."""
    clock = clock if clock is not None else MonotonicClock()
    sched = Scheduler(period_s, clock, busy_wait_s=busy_wait_s, timer_slack_ns=timer_slack_ns)
    n_cycles = max(1, round(duration_s / sched.period_s))
    real = getattr(clock, "real_time", False)
    probe = RunDelayProbe() if real else None
    lateness_ns = [0] * n_cycles  # preallocated: the loop stores, it does not grow lists
    delay_ns = [0] * n_cycles
    try:
        before = process_counters()
        sched.start()
        prev = probe.read_ns() if probe else 0
        for k in range(n_cycles):
            lateness_ns[k] = sched.wait_next()
            if probe is not None:  # after the lateness is taken: the read delays nothing it measures
                now = probe.read_ns()
                delay_ns[k] = now - prev
                prev = now
        after = process_counters()
    finally:
        if probe is not None:
            probe.close()
    late, explained = attribute_late_cycles(lateness_ns, delay_ns, round(LATE_THRESHOLD_US * 1e3)) if real \
        else (sum(1 for v in lateness_ns if v > LATE_THRESHOLD_US * 1e3), 0)
    stats = sched.stats
    lat = stats["lateness"]
    wake = stats["wake_lateness"]
    return {
        "duration_s": duration_s,
        "period_s": sched.period_s,
        "busy_wait_s": sched.busy_wait_ns / 1e9,
        "cycles": stats["cycles"],
        "deadlines": stats["cycle"],
        "overruns": stats["overruns"],
        "missed_deadlines": stats["missed_deadlines"],
        "max_consecutive_overruns": stats["max_consecutive_overruns"],
        "lateness_p50_us": lat["p50_us"],
        "lateness_p99_us": lat["p99_us"],
        "lateness_p999_us": lat["p999_us"],
        "lateness_max_us": lat["max_us"],
        "lateness_mean_us": lat["mean_us"],
        # How late the kernel woke the thread relative to the start of the tail: above busy_wait_s, the tail
        # could not hide it.
        "wake_p50_us": wake["p50_us"], "wake_p99_us": wake["p99_us"], "wake_max_us": wake["max_us"],
        "sleeper": getattr(clock, "sleeper", type(clock).__name__),
        "timer_slack_ns": stats["timer_slack_ns"],
        "late_threshold_us": LATE_THRESHOLD_US,
        "late_cycles": late,
        "late_cycles_run_delay": explained,  # other tasks of this kernel had the CPU
        "late_cycles_unexplained": late - explained,  # timer or hypervisor (steal)
        "realtime": realtime_state() if real else None,
        **counters_delta(before, after),
    }


MATRIX = (  # (name, extra CLI arguments): the options the issue asks about, side by side
    ("timerfd slack-default", ["--sleeper", "timerfd", "--slack-ns", "0"]),
    ("timerfd", ["--sleeper", "timerfd"]),
    ("timerfd tail0", ["--sleeper", "timerfd", "--busy-wait-us", "0"]),
    ("nanosleep slack-default tail0", ["--sleeper", "nanosleep", "--slack-ns", "0", "--busy-wait-us", "0"]),
    ("nanosleep tail0", ["--sleeper", "nanosleep", "--busy-wait-us", "0"]),
    ("sleep tail0", ["--sleeper", "sleep", "--busy-wait-us", "0"]),
    ("timerfd tail200", ["--busy-wait-us", "200"]),
    ("timerfd tail500", ["--busy-wait-us", "500"]),
    ("timerfd tail1000", ["--busy-wait-us", "1000"]),
    ("fifo tail0", ["--fifo", "50", "--busy-wait-us", "0"]),
    ("fifo tail200", ["--fifo", "50", "--busy-wait-us", "200"]),
    ("fifo", ["--fifo", "50"]),
    ("fifo tail1000", ["--fifo", "50", "--busy-wait-us", "1000"]),
    ("fifo cpu1 mlockall", ["--fifo", "50", "--cpu", "1", "--mlockall"]),
)
MATRIX_KEYS = ("lateness_p50_us", "lateness_p99_us", "lateness_p999_us", "lateness_max_us", "wake_p50_us",
               "wake_p99_us", "late_cycles", "late_cycles_run_delay", "steal_ms", "run_delay_ms",
               "involuntary_ctxt_switches", "cpu_percent")


def median_rows(runs: dict[str, list[dict]], keys=MATRIX_KEYS) -> dict[str, dict]:
    """Per configuration, the median of each key over its runs (configurations with no run are left out)."""
    return {name: {k: statistics.median(r[k] for r in rs) for k in keys} for name, rs in runs.items() if rs}


def run_matrix(args) -> int:
    """Every MATRIX configuration in its own process, round-robin `--repeat` times so that the box's load
    falls on all of them alike; prints the medians (and each run's JSON with --json)."""
    base = [sys.executable, "-m", "weldctl.cli", "bench", "latency", "--json", "--seconds", str(args.seconds),
            "--period-ms", str(args.period_ms)]
    runs: dict[str, list[dict]] = {name: [] for name, _ in MATRIX}
    warnings: dict[str, list[str]] = {}
    for _ in range(args.repeat):
        for name, extra in MATRIX:
            out = subprocess.run(base + extra, capture_output=True, text=True, check=False)
            if out.returncode != 0:
                warnings[name] = [out.stderr.strip().splitlines()[-1] if out.stderr.strip() else "failed"]
                continue
            r = json.loads(out.stdout)
            runs[name].append(r)
            if r["warnings"]:
                warnings[name] = r["warnings"]
    rows = median_rows(runs)
    if args.json:
        print(json.dumps({"repeat": args.repeat, "seconds": args.seconds, "medians": rows, "runs": runs,
                          "warnings": warnings, "loadavg": os.getloadavg()}))
        return 0
    print(f"latency matrix: {args.repeat} x {args.seconds:g} s per configuration, round-robin, medians; "
          f"{os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f}")
    heads = ("p50", "p99", "p99.9", "max", "wake50", "wake99", "late", "byRQ", "steal", "rundelay", "invcs", "cpu%")
    print(f"  {'configuration':<30}" + "".join(f"{h:>9}" for h in heads))
    for name, row in rows.items():
        print(f"  {name:<30}" + "".join(f"{row[k]:>9.1f}" for k in MATRIX_KEYS))
    print(f"  (us; late = cycles over {LATE_THRESHOLD_US:g} us, byRQ = of those, explained by run-queue delay; "
          "steal, rundelay in ms)")
    for name, ws in warnings.items():
        for w in ws:
            print(f"  warning ({name}): {w}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("latency", help="scheduler wake-up lateness with empty cycles")
    parser.add_argument("--seconds", type=float, default=5.0, help="run time per configuration")
    parser.add_argument("--period-ms", type=float, default=5.0)
    parser.add_argument("--busy-wait-us", type=float, default=DEFAULT_BUSY_WAIT_S * 1e6,
                        help="busy-wait tail before each deadline (default %(default)g)")
    parser.add_argument("--sleeper", choices=SLEEPERS, default="timerfd")
    parser.add_argument("--cpu", type=int, default=-1, help="pin to this CPU (-1: no affinity)")
    parser.add_argument("--fifo", type=int, default=0, help="SCHED_FIFO priority (0: stay SCHED_OTHER)")
    parser.add_argument("--mlockall", action="store_true", help="lock current and future pages")
    parser.add_argument("--slack-ns", type=int, default=DEFAULT_TIMER_SLACK_NS,
                        help="timer slack for the thread (default %(default)s; 0 keeps the kernel's)")
    parser.add_argument("--default-slack", action="store_true", help="same as --slack-ns 0")
    parser.add_argument("--matrix", action="store_true",
                        help="run every configuration the scheduler docs compare, side by side, and print medians")
    parser.add_argument("--repeat", type=int, default=3, help="with --matrix: rounds (default %(default)s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args) -> int:
    if args.seconds <= 0:
        raise WeldctlError(f"--seconds = {args.seconds} must be positive")
    if args.matrix:
        if args.repeat < 1:
            raise WeldctlError(f"--repeat = {args.repeat} must be at least 1")
        return run_matrix(args)
    slack_ns = 0 if args.default_slack else args.slack_ns
    saved = realtime_state()
    warnings = apply_realtime(cpu=args.cpu, fifo_priority=args.fifo, mlockall=args.mlockall, timer_slack_ns=0)
    clock = MonotonicClock(args.sleeper)
    try:
        result = latency_test(args.seconds, args.period_ms * 1e-3, args.busy_wait_us * 1e-6, clock,
                              timer_slack_ns=slack_ns)
    finally:
        clock.close()
        restore_realtime(saved)  # `main()` may be called inside a longer-lived process (the tests)
    result.update({"cpu": args.cpu, "fifo": args.fifo, "host": platform.node(), "cpus": os.cpu_count(),
                   "python": platform.python_version(), "loadavg": os.getloadavg(), "warnings": warnings})
    if args.json:
        print(json.dumps(result))
        return 0
    print(format_latency(result))
    for w in warnings:
        print(f"  warning: {w}")
    return 0


def format_latency(r: dict, indent: str = "  ") -> str:
    """The human-readable lines of one latency_test result: figures, then what was in effect."""
    rt = r["realtime"] or {}
    lines = [
        f"latency: {r['cycles']} cycles of {r['period_s'] * 1e3:g} ms, sleeper {r['sleeper']}, busy-wait "
        f"{r['busy_wait_s'] * 1e6:g} us, timer slack {r['timer_slack_ns']} ns, {rt.get('policy', '?')} "
        f"priority {rt.get('priority', '?')}, CPUs {rt.get('cpus', '?')}, locked {rt.get('locked_kb', '?')} kB",
        f"{indent}lateness us: p50 {r['lateness_p50_us']:.1f}  p99 {r['lateness_p99_us']:.1f}  "
        f"p99.9 {r['lateness_p999_us']:.1f}  max {r['lateness_max_us']:.1f}; kernel wake-up before the tail: "
        f"p50 {r['wake_p50_us']:.1f}  p99 {r['wake_p99_us']:.1f}  max {r['wake_max_us']:.1f}",
        f"{indent}overruns {r['overruns']}  missed deadlines {r['missed_deadlines']}  "
        f"max consecutive {r['max_consecutive_overruns']}",
        f"{indent}{r['late_cycles']} cycles over {r['late_threshold_us']:g} us late, {r['late_cycles_run_delay']} of "
        f"them while other tasks had the CPU (run-queue delay), {r['late_cycles_unexplained']} not (timer or "
        f"hypervisor); during the run: steal {r['steal_ms']:.0f} ms (all CPUs), run delay {r['run_delay_ms']:.1f} "
        f"ms, {r['involuntary_ctxt_switches']} involuntary context switches, CPU {r['cpu_percent']:.1f} %",
    ]
    return "\n".join(lines)
