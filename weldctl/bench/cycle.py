"""`weldctl bench cycle`: the full 18-axis daemon cycle's compute time (driven without sleeping) and scheduler lateness.

Part 1 builds the real `Daemon` over the in-process plant drivers (`weldctl.sim.inproc`), brings it through
enable -> approach -> weld to `welding` in lockstep, then times `daemon.step()` alone for up to N cycles of
the weld (the plant step between cycles is not timed), with the collector frozen and automatic collection off
exactly as `run_forever` does (its generation-0 budget runs between cycles, untimed). Per-stage figures come
from the daemon's own `CycleStats`. Part 2 is `weldctl bench latency`'s scheduler test for S seconds with
the cell's scheduler settings (put back afterwards), reporting what was in effect (timer slack, busy-wait tail,
policy, CPUs) and what explains the tail (wake-up lateness before the tail, steal time, run-queue delay, context
switches, late cycles with other tasks on the CPU). The machine is a shared 2-core box: its load average is part of
the output.
"""

from __future__ import annotations

import json
import os
import platform
import time

import numpy as np

from weldctl.errors import WeldctlError

# Bounds on the lockstep walk to `welding` (cycles), far above what the paper's scenario needs.
ENABLE_LIMIT_CYCLES = 400
APPROACH_LIMIT_CYCLES = 20_000
ENGAGE_LIMIT_CYCLES = 20_000
WARM_UP_CYCLES = 50  # welding cycles run untimed first: caches filled, warm starts settled
TARGETS = {"compute_us_p99": 250.0, "compute_us_p999": 500.0, "lateness_us_p99": 200.0}


class LockstepRig:
    """The daemon over in-process plant drivers, advanced one lockstep cycle at a time (as the tests do)."""

    def __init__(self, scenario_name: str = "paper"):
        from weldctl.planning.plan import Planner
        from weldctl.scenario import load_scenario
        from weldctl.sim.inproc import lockstep_rig

        scenario = load_scenario(scenario_name)
        self.cell = scenario.cell
        planner = Planner(self.cell)
        plan = planner.plan(optimise=False)
        self.daemon, self.plant, self.servos, self.sensors = lockstep_rig(scenario, planner, plan)
        self.q_prev = self.plant.q_fb_rad.copy()
        self.q_target = np.zeros_like(self.q_prev)

    def advance_plant(self) -> None:
        """Move the plant one period towards the drives' CSP targets (what `lockstep_daemon_cycle` does
        after `daemon.step()`), reusing one target buffer."""
        for j, g in enumerate(self.servos):
            self.q_target[6 * j:6 * j + 6] = g.target_rad
        self.plant.step(self.plant.t_s, self.q_target, self.daemon.period_s, ramp_from=self.q_prev)
        self.q_prev[:] = self.q_target

    def run_until(self, state: str, limit: int) -> int:
        """Lockstep cycles until the daemon is in `state`; raises WeldctlError (naming the state and any
        fault) after `limit` cycles."""
        d = self.daemon
        for i in range(limit):
            if d.state == state:
                return i
            d.step()
            self.advance_plant()
        fault = f", fault {d.fault.source}: {d.fault.message}" if d.fault else ""
        raise WeldctlError(f"bench cycle: daemon never reached {state} in {limit} cycles (state {d.state}{fault})")

    def bring_to_welding(self) -> None:
        """enable -> enabled -> approach -> ready -> weld -> engaging -> welding, in lockstep."""
        d = self.daemon
        d.command("enable")
        self.run_until("enabled", ENABLE_LIMIT_CYCLES)
        d.command("approach")
        self.run_until("ready", APPROACH_LIMIT_CYCLES)
        d.command("weld")
        self.run_until("welding", ENGAGE_LIMIT_CYCLES)


def time_cycles(rig: LockstepRig, cycles: int) -> dict:
    """Time up to `cycles` welding cycles of `rig.daemon.step()`; fewer if the weld ends first (the count
    timed is returned). Figures in µs; the stages' p99 from the daemon's CycleStats."""
    from weldctl.runtime.scheduler import GcBudget

    d = rig.daemon
    for _ in range(WARM_UP_CYCLES):
        if d.state != "welding":
            break
        d.step()
        rig.advance_plant()
    if d.state != "welding":
        raise WeldctlError(f"bench cycle: the weld ended during warm-up (state {d.state})")
    samples_ns = np.zeros(cycles, dtype=np.int64)
    cpu_ns = np.zeros(cycles, dtype=np.int64)
    d.stats.reset()  # ~13 ms: outside the timed window
    pc, tt = time.perf_counter_ns, time.thread_time_ns
    gcb = GcBudget()
    gcb.warm_up_done()
    n = 0
    try:
        while n < cycles and d.state == "welding":
            c0 = tt()
            t0 = pc()
            d.step()
            samples_ns[n] = pc() - t0
            cpu_ns[n] = tt() - c0
            n += 1
            rig.advance_plant()
            gcb.step()
    finally:
        gcb.restore()
    if n == 0:
        raise WeldctlError("bench cycle: no welding cycle was timed")
    us = samples_ns[:n] / 1e3
    cpu_us = cpu_ns[:n] / 1e3
    snap = d.stats.snapshot()
    p50, p99, p999 = np.percentile(us, [50.0, 99.0, 99.9])
    c50, c99, c999 = np.percentile(cpu_us, [50.0, 99.0, 99.9])
    return {
        "cycles": n,
        "compute_us_p50": float(p50), "compute_us_p99": float(p99), "compute_us_p999": float(p999),
        "compute_us_max": float(us.max()), "compute_us_mean": float(us.mean()),
        # The thread's own CPU time per cycle: wall minus this is time the box gave to other processes.
        "cpu_us_p50": float(c50), "cpu_us_p99": float(c99), "cpu_us_p999": float(c999),
        "cpu_us_max": float(cpu_us.max()),
        "preempted_cycles": int(np.count_nonzero(us - cpu_us > 100.0)),
        "stages": {name: s["p99_us"] for name, s in snap["stages"].items()},
        "stages_p50": {name: s["p50_us"] for name, s in snap["stages"].items()},
        "daemon_compute_us_p99": snap["compute"]["p99_us"],
        "gc": {"collections": gcb.collections, "max_us": gcb.max_ns / 1e3, "frozen": gcb.frozen},
        "fault": None if d.fault is None else f"{d.fault.source}: {d.fault.message}",
        "state_after": d.state,
    }


def machine_info() -> dict:
    """Where the figures were measured (the box is shared: its load average at the end of the run)."""
    model = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    model = line.split(":", 1)[1].strip()
                    break
    except OSError:
        model = platform.processor()
    return {"host": platform.node(), "cpus": os.cpu_count(), "cpu_model": model,
            "python": platform.python_version(), "platform": platform.platform(),
            "loadavg": list(os.getloadavg()), "shared": True}


def run_bench(cycles: int, latency_seconds: float, scenario: str = "paper", fifo_priority: int | None = None,
              cpu: int | None = None) -> dict:
    """Both parts; one plain dict with the JSON keys of issue 6 item 9 plus details.

    fifo_priority / cpu (None: the cell's `scheduler` table) override the cell's real-time settings, e.g. to
    measure as `weldctl demo` runs the daemon (SCHED_FIFO 50 on the last CPU); both parts run under them."""
    import dataclasses

    from weldctl.bench.latency import latency_test
    from weldctl.runtime.clock import MonotonicClock
    from weldctl.runtime.scheduler import apply_realtime_config, realtime_state, restore_realtime

    t_setup = time.monotonic()
    rig = LockstepRig(scenario)
    rig.bring_to_welding()
    setup_s = time.monotonic() - t_setup
    sched_cfg = rig.cell.scheduler
    overrides = {k: v for k, v in (("fifo_priority", fifo_priority), ("cpu", cpu)) if v is not None}
    sched_cfg = dataclasses.replace(sched_cfg, **overrides)
    saved = realtime_state()
    # The cell's own settings (or the overrides), as the daemon applies them, for both parts; put back afterwards
    # since this may be a longer-lived process (the tests call `main()` in-process, and must not go on under
    # SCHED_FIFO).
    warnings = apply_realtime_config(sched_cfg)
    try:
        result = time_cycles(rig, cycles)
    except BaseException:
        restore_realtime(saved)
        raise
    result["cycles_requested"] = cycles
    result["setup_s"] = setup_s
    result["realtime"] = realtime_state()
    if latency_seconds > 0:
        clock = MonotonicClock()
        try:
            lat = latency_test(latency_seconds, sched_cfg.period_s, sched_cfg.busy_wait_s, clock,
                               timer_slack_ns=sched_cfg.timer_slack_ns)
        finally:
            clock.close()
            restore_realtime(saved)
        result.update({"lateness_us_p50": lat["lateness_p50_us"], "lateness_us_p99": lat["lateness_p99_us"],
                       "lateness_us_p999": lat["lateness_p999_us"], "lateness_us_max": lat["lateness_max_us"],
                       "latency": lat})
    else:
        restore_realtime(saved)
        result.update({"lateness_us_p50": 0.0, "lateness_us_p99": 0.0, "lateness_us_p999": 0.0,
                       "lateness_us_max": 0.0, "latency": None})
    result["realtime_warnings"] = warnings
    result["targets"] = TARGETS
    result["machine"] = machine_info()
    return result


def register(subparsers) -> None:
    parser = subparsers.add_parser("cycle", help="full 18-axis daemon cycle compute time + scheduler lateness")
    parser.add_argument("--cycles", type=int, default=2000, help="welding cycles to time (default 2000)")
    parser.add_argument("--latency-seconds", type=float, default=10.0,
                        help="scheduler latency test length (default 10; 0 skips it)")
    parser.add_argument("--scenario", default="paper", help="scenario to weld (default: %(default)s)")
    parser.add_argument("--fifo-priority", type=int, default=None, metavar="N",
                        help="SCHED_FIFO priority for both parts (default: the cell's scheduler.fifo_priority; "
                             "the demo runs the daemon at 50)")
    parser.add_argument("--cpu", type=int, default=None, metavar="N",
                        help="pin both parts to this CPU (default: the cell's scheduler.cpu)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def _verdict(value: float, limit: float) -> str:
    return "ok" if value <= limit else "ABOVE"


def run(args) -> int:
    if args.cycles < 1:
        raise WeldctlError(f"--cycles = {args.cycles} must be at least 1")
    if args.latency_seconds < 0:
        raise WeldctlError(f"--latency-seconds = {args.latency_seconds} must not be negative")
    if args.fifo_priority is not None and not 0 <= args.fifo_priority <= 99:
        raise WeldctlError(f"--fifo-priority = {args.fifo_priority} must be in 0..99")
    if args.cpu is not None and args.cpu not in os.sched_getaffinity(0) and args.cpu != -1:
        raise WeldctlError(f"--cpu = {args.cpu} is not one of this process's CPUs {sorted(os.sched_getaffinity(0))}")
    r = run_bench(args.cycles, args.latency_seconds, args.scenario, fifo_priority=args.fifo_priority, cpu=args.cpu)
    if args.json:
        print(json.dumps(r))
        return 0
    m = r["machine"]
    print(f"bench cycle: {r['cycles']} welding cycles timed ({r['cycles_requested']} asked), daemon over in-process "
          f"plant drivers, on {m['host']} ({m['cpus']} CPUs, {m['cpu_model']}, shared), load "
          f"{m['loadavg'][0]:.2f}")
    t = r["targets"]
    print(f"  full cycle compute us: p50 {r['compute_us_p50']:.0f}  p99 {r['compute_us_p99']:.0f} "
          f"[{_verdict(r['compute_us_p99'], t['compute_us_p99'])} vs {t['compute_us_p99']:g}]  "
          f"p99.9 {r['compute_us_p999']:.0f} [{_verdict(r['compute_us_p999'], t['compute_us_p999'])} vs "
          f"{t['compute_us_p999']:g}]  max {r['compute_us_max']:.0f}")
    print(f"  same cycles, this thread's CPU time us: p50 {r['cpu_us_p50']:.0f}  p99 {r['cpu_us_p99']:.0f}  "
          f"p99.9 {r['cpu_us_p999']:.0f}  max {r['cpu_us_max']:.0f}; {r['preempted_cycles']} cycles lost over "
          "100 us to other processes")
    print("  stage        p50 us   p99 us")
    for name, p99 in r["stages"].items():
        print(f"  {name:<12} {r['stages_p50'][name]:>6.1f}   {p99:>6.1f}")
    if r["latency"] is not None:
        lat = r["latency"]
        rt = lat["realtime"] or {}
        print(f"  scheduler lateness us ({lat['cycles']} cycles of {lat['period_s'] * 1e3:g} ms, busy-wait "
              f"{lat['busy_wait_s'] * 1e6:g} us, slack {lat['timer_slack_ns']} ns, {rt.get('policy', '?')} "
              f"{rt.get('priority', '?')}, CPUs {rt.get('cpus', '?')}): p50 {r['lateness_us_p50']:.1f}  p99 "
              f"{r['lateness_us_p99']:.1f} [{_verdict(r['lateness_us_p99'], t['lateness_us_p99'])} vs "
              f"{t['lateness_us_p99']:g}]  p99.9 {r['lateness_us_p999']:.1f}  max {r['lateness_us_max']:.1f}, "
              f"overruns {lat['overruns']}")
        print(f"    kernel wake-up before the tail us: p50 {lat['wake_p50_us']:.1f}  p99 {lat['wake_p99_us']:.1f}; "
              f"{lat['late_cycles']} cycles over {lat['late_threshold_us']:g} us late, "
              f"{lat['late_cycles_run_delay']} with other tasks on the CPU; steal {lat['steal_ms']:.0f} ms, "
              f"run delay {lat['run_delay_ms']:.1f} ms, {lat['involuntary_ctxt_switches']} involuntary "
              "context switches during it")
    print(f"  gc: {r['gc']['collections']} generation-0 collections between cycles, max {r['gc']['max_us']:.0f} us")
    if r["fault"]:
        print(f"  fault during the run: {r['fault']}")
    for w in r["realtime_warnings"]:
        print(f"  warning: {w}")
    return 0
