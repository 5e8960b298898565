"""`weldctl bench io`: the daemon's I/O path alone (2 F/T sensors, 18 axes on 3 buses) against `weldctl sim-cell`.

The simulated cell runs as a SEPARATE process on free loopback ports (a temporary copy of the cell TOML),
and the real drivers talk to it: two `OptoForceSensor` over UDP, three `CanopenServoGroup` over socketcand.
Each cycle, on a fixed-period schedule: read both sensors, read all 18 axes (the TPDOs that answered the last
SYNC), write all 18 axes (holding position), sync. `io_us` is that part: the I/O the daemon's cycle itself
does, non-blocking, every 5 ms (issue 5's "read both sensors and write and read all 18 axes"). Then the bench
waits until every axis reported a TPDO answering this SYNC: `round_trip_us`, from the first sensor read to the
last TPDO, which is mostly the emulated drives' response time (on a real 1 Mbit/s bus it is at least the wire
time: per bus of 6 drives, 6 RPDOs + SYNC + 6 TPDOs are 6 x 115 + 55 + 6 x 115 = 1435 bits = 1.4 ms). A cycle
whose answers did not all arrive within WAIT_MAX_S counts as incomplete.
By default the bench is placed as `weldctl demo` places the daemon: the simulated cell SCHED_OTHER on the first
CPU, the bench SCHED_FIFO (`--fifo-priority`, where permitted) on the last; `--fifo-priority 0` runs both
time-shared and unpinned.
The wait for the answers is a select() on the three bus sockets (`--wait select`, the default: the round
trip is then measured to the wake-up, not rounded up to a polling step) or the older sleep-and-poll
(`--wait sleep`). The sim-cell's own CPU use over the timed cycles comes from /proc/<pid>/stat.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from weldctl.errors import WeldctlError
from weldctl.paths import DEFAULT_CELL
from weldctl.runtime.scheduler import DEMO_FIFO_PRIORITY

WAIT_MAX_S = 0.0035  # give up waiting for a cycle's TPDOs after this (it is then counted incomplete)
POLL_SLEEP_S = 0.0001  # between non-blocking reads: a busy spin would take the CPU the simulated cell needs
READY_TIMEOUT_S = 60.0
# Cycles run untimed first (as `bench cycle` does): in the first ~1.5 s after the drives are enabled half of a
# run's slowest 1 % of cycles fell (buffers and code paths touched for the first time, the simulated cell
# settling into its schedule); the figures are the steady state the daemon runs in for hours.
WARMUP_CYCLES = 300


def start_sim_cell(config: str | Path, workdir: str | Path, extra_args: tuple[str, ...] = (),
                   timeout_s: float = READY_TIMEOUT_S) -> tuple[subprocess.Popen, Path, list[int], int]:
    """Start `weldctl sim-cell` in another process on free ports; return (process, cell TOML, F/T ports, CAN
    port) once it printed `sim-cell ready`. Raises WeldctlError (process killed) if it does not come up."""
    from weldctl.sim.cell import cell_toml_with_ports, free_ports

    workdir = Path(workdir)
    can_port = free_ports(1)[0]
    ft_ports = free_ports(2, kind=2)  # socket.SOCK_DGRAM
    path = cell_toml_with_ports(config, workdir, can_port, ft_ports)
    cmd = [sys.executable, "-m", "weldctl.cli", "sim-cell", "--config", str(path), "--control",
           str(workdir / "sim-cell.sock"), *extra_args]
    from weldctl.runtime.child import child_env

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env())
    fd = proc.stdout.fileno()
    deadline = time.monotonic() + timeout_s
    seen = b""
    # Raw reads on the descriptor: a buffered readline() could hold the ready line where select() cannot see it.
    while proc.poll() is None:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        ready, _, _ = select.select([fd], [], [], min(left, 0.5))
        if not ready:
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        seen += chunk
        if b"\nsim-cell ready\n" in b"\n" + seen:
            return proc, path, ft_ports, can_port
    proc.kill()
    _, err = proc.communicate(timeout=5)
    raise WeldctlError(f"sim-cell did not become ready within {timeout_s:g} s (exit {proc.returncode}): "
                       f"{seen.decode(errors='replace')[-500:]}{err.decode(errors='replace')[-1500:]}")


def stop_sim_cell(proc: subprocess.Popen, timeout_s: float = 10.0) -> int:
    """SIGTERM, wait, return the exit code (killed and -9 after timeout_s)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
    return proc.returncode


def open_drivers(cell_path: str | Path, tcp_tune: bool = False, enable: bool = True):
    """The real drivers of the cell file: (cell, sensors, groups, injected buses), all opened and (enable)
    the groups enabled together (`enable_groups`). Blocks.

    tcp_tune: build each socketcand bus with python-can's tcp_tune (TCP_NODELAY + TCP_QUICKACK) and inject
    it; otherwise CanopenServoGroup opens its own bus as the daemon does."""
    from weldctl.config import load_cell
    from weldctl.drivers.canopen import CanopenServoGroup
    from weldctl.drivers.optoforce import OptoForceSensor

    cell = load_cell(cell_path)
    sensors = [OptoForceSensor(s.address, s.port, s.counts_per_n, s.counts_per_nm, s.rate_hz, s.filter_code)
               for s in (cell.sensor_for(cell.robots[i].name) for i in range(2))]
    bus_of = {b.name: b for b in cell.buses}
    groups, buses = [], []
    for r in cell.robots:
        b = bus_of[r.drive.bus]
        bus = None
        if tcp_tune:
            import can

            bus = can.Bus(interface="socketcand", host=b.host, port=b.port, channel=b.channel, tcp_tune=True)
            buses.append(bus)
        groups.append(CanopenServoGroup(b.channel, b.interface, r.drive.node_ids, r.drive.counts_per_rad,
                                        period_s=cell.scheduler.period_s, bitrate=b.bitrate, host=b.host,
                                        port=b.port, bus=bus))
    try:
        for s in sensors:
            s.open()
        for g in groups:
            g.open()
        if enable:
            enable_groups(groups, cell.scheduler.period_s)
    except BaseException:
        close_drivers(sensors, groups, buses)
        raise
    return cell, sensors, groups, buses


def enable_groups(groups, period_s: float, timeout_s: float = 3.0) -> None:
    """Walk every group to OPERATION ENABLED in one cyclic exchange, as the daemon does (`enable_step` per
    group, then every group's sync() each period). Enabling one group after the other would leave the
    first ones without SYNC and heartbeat meanwhile: their drives' watchdogs (SYNC 40 ms, heartbeat
    30 ms in the simulated cell) would quick-stop them before the timed cycles begin. Blocks; raises
    WeldctlError naming the drives still not enabled after timeout_s."""
    deadline = time.monotonic() + timeout_s
    next_t = time.monotonic()
    while True:
        done = True
        for g in groups:
            g.read()
            done = g.enable_step() and done
        if done:
            return
        for g in groups:
            g.sync()
        if time.monotonic() > deadline:
            raise WeldctlError(f"enable timed out after {timeout_s:g} s: "
                               + "; ".join(d for d in (g.stuck_description() for g in groups) if d))
        next_t += period_s
        time.sleep(max(0.0, next_t - time.monotonic()))


def close_drivers(sensors, groups, buses=()) -> None:
    """Close the groups, shut down the buses injected into them, close the sensors. Idempotent."""
    for g in groups:
        g.close()
    for b in buses:
        b.shutdown()
    for s in sensors:
        s.close()


def _proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a process in seconds from /proc/<pid>/stat (Linux); None where unavailable."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            fields = f.read().rsplit(b")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def time_io(cell, sensors, groups, cycles: int, wait: str = "select", gc_budget=None,
            warmup_cycles: int = WARMUP_CYCLES, pdos_first: bool = True) -> dict:
    """Run warmup_cycles untimed, then `cycles` timed I/O cycles, on the cell's period; return figures in µs and
    counts (of the timed cycles).

    wait: "select" waits for the answers in select() on the groups' sockets, "sleep" polls every
    POLL_SLEEP_S (also the fallback when a group has no socket). gc_budget: a GcBudget already warmed up
    (its full collection done) by the caller; without one, one is made and warmed up here, and that full
    collection (tens of ms with numpy and pinocchio loaded) must not fall between enabling the drives and
    the first cycle, or their SYNC watchdog stops them. pdos_first: every bus's RPDOs, then the SYNCs (as the
    daemon); False: one write per bus with its SYNC (as before send_pdos), for a side-by-side comparison."""
    from weldctl.drivers.base import AxisCommand
    from weldctl.runtime.clock import MonotonicClock
    from weldctl.runtime.scheduler import GcBudget, Scheduler

    cmds = []
    for g in groups:
        fb = g.read()
        c = AxisCommand.zeros(len(g.node_ids))
        c.pos_cmd_rad[:] = fb.pos_fb_rad
        cmds.append(c)
    clock = MonotonicClock()
    sched = Scheduler(cell.scheduler.period_s, clock, busy_wait_s=cell.scheduler.busy_wait_s)
    rt_ns = np.zeros(cycles, dtype=np.int64)
    io_ns = np.zeros(cycles, dtype=np.int64)
    incomplete = 0
    no_sample = [0, 0]
    pc = time.perf_counter_ns
    wait_ns = int(WAIT_MAX_S * 1e9)
    fds = [g.fileno() if hasattr(g, "fileno") else -1 for g in groups]
    use_select = wait == "select" and all(fd >= 0 for fd in fds)
    gcb = gc_budget
    if gcb is None:
        gcb = GcBudget()
        gcb.warm_up_done()  # as the daemon does: no automatic full collection inside a cycle
    sched.start()
    overruns0 = missed0 = 0
    try:
        for k in range(-warmup_cycles, cycles):
            if k == 0:
                overruns0, missed0 = sched.overruns, sched.missed_deadlines
                incomplete, no_sample = 0, [0, 0]
            sched.wait_next()
            gcb.step()
            t0 = pc()
            for i, s in enumerate(sensors):
                if s.read() is None:
                    no_sample[i] += 1
            for g, c in zip(groups, cmds, strict=True):
                g.read()
                g.write(c)
            if pdos_first:  # as the daemon: every bus's RPDOs, then the SYNCs back to back
                for g in groups:
                    g.send_pdos()
            for g in groups:
                g.sync()
            t1 = pc()
            fresh = False
            while True:
                fresh = True
                for g in groups:
                    if (g.read().age_cycles != 0).any():
                        fresh = False
                t2 = pc()
                if fresh or t2 - t0 >= wait_ns:
                    break
                if use_select:
                    select.select(fds, (), (), (wait_ns - (t2 - t0)) * 1e-9)
                else:
                    time.sleep(POLL_SLEEP_S)
            if not fresh:
                incomplete += 1
            if k >= 0:
                io_ns[k] = t1 - t0
                rt_ns[k] = t2 - t0
    finally:
        if gc_budget is None:
            gcb.restore()
        clock.close()
    rt_us, io_us = rt_ns / 1e3, io_ns / 1e3
    return {
        "cycles": cycles, "period_s": cell.scheduler.period_s, "wait": "select" if use_select else "sleep",
        "io_us_p50": float(np.percentile(io_us, 50)), "io_us_p99": float(np.percentile(io_us, 99)),
        "io_us_p999": float(np.percentile(io_us, 99.9)), "io_us_max": float(io_us.max()),
        "round_trip_us_p50": float(np.percentile(rt_us, 50)), "round_trip_us_p99": float(np.percentile(rt_us, 99)),
        "round_trip_us_max": float(rt_us.max()),
        "incomplete_cycles": incomplete, "sensor_reads_without_sample": no_sample,
        "warmup_cycles": warmup_cycles, "scheduler_overruns": sched.overruns - overruns0,
        "scheduler_missed_deadlines": sched.missed_deadlines - missed0,
        "drives_enabled": int(sum(int((g.read().state == 4).sum()) for g in groups)),
    }


def run_bench(cycles: int, tcp_tune: bool = False, config: str | Path = DEFAULT_CELL, wait: str = "select",
              fifo_priority: int = DEMO_FIFO_PRIORITY, warmup_cycles: int = WARMUP_CYCLES,
              pdos_first: bool = True) -> dict:
    """Start sim-cell, open the drivers, time the cycles, stop everything; the figures plus sim-cell's own.

    fifo_priority > 0: placed as `weldctl demo` places the daemon (module docstring), this process's
    scheduling put back afterwards; refusals are reported in `realtime_warnings`."""
    from weldctl.runtime.ipc import IpcClient
    from weldctl.runtime.scheduler import GcBudget, apply_realtime, realtime_state, restore_realtime

    cpus = sorted(os.sched_getaffinity(0))
    placed = fifo_priority > 0 and len(cpus) >= 2
    cell_args = ("--status-every", "0") + (("--cpu", str(cpus[0])) if placed else ())
    workdir = Path(tempfile.mkdtemp(prefix="weldctl-bench-io-"))
    proc = None
    rt_before = realtime_state()
    warnings: list[str] = []
    try:
        proc, path, _, _ = start_sim_cell(config, workdir, cell_args)
        if fifo_priority > 0:
            warnings = apply_realtime(cpu=cpus[-1] if placed else -1, fifo_priority=fifo_priority)
        cell, sensors, groups, buses = open_drivers(path, tcp_tune=tcp_tune, enable=False)
        try:
            with IpcClient(workdir / "sim-cell.sock") as ctl:
                before = ctl.call("status")
                gcb = GcBudget()
                gcb.warm_up_done()  # the full collection before enabling: see time_io
                try:
                    # Enabled last, right before the timed cycles: nothing then keeps SYNC away long
                    # enough for the drives' watchdogs to stop them.
                    enable_groups(groups, cell.scheduler.period_s)
                    cpu0, wall0 = _proc_cpu_s(proc.pid), time.monotonic()
                    result = time_io(cell, sensors, groups, cycles, wait=wait, gc_budget=gcb,
                                     warmup_cycles=warmup_cycles, pdos_first=pdos_first)
                    cpu1, wall1 = _proc_cpu_s(proc.pid), time.monotonic()
                finally:
                    gcb.restore()
                after = ctl.call("status")
        finally:
            close_drivers(sensors, groups, buses)
        wall = after["t_wall_s"] - before["t_wall_s"]
        result["sim_cell"] = {
            "lag_ms": after["lag_s"] * 1e3,
            "fell_behind_during_bench": after["fell_behind"] - before["fell_behind"],
            "ticks_during_bench": after["ticks"] - before["ticks"],
            "max_chunk_ticks": after["max_chunk_ticks"],
            "cpu_fraction_overall": after["cpu_fraction"],
            "cpu_fraction_bench": (cpu1 - cpu0) / (wall1 - wall0) if cpu0 is not None and cpu1 is not None
            else None,
            "wall_s": wall,
            "drive_states_after": _state_counts(after),
            "tick_work_max_ms": after["tick_work_max_s"] * 1e3, "tick_work_mean_ms": after["tick_work_mean_s"] * 1e3,
            # How far apart the buses' SYNCs reached the emulated drives (over the whole run, warm-up included).
            "sync_spread_us": after["sync_spread_us"],
            "emcy_during_bench": sum(d["emcy"] for b in after["buses"].values() for d in b.values())
            - sum(d["emcy"] for b in before["buses"].values() for d in b.values()),
        }
        result["exit_code"] = stop_sim_cell(proc)
        proc = None
    finally:
        warnings += restore_realtime(rt_before)
        if proc is not None:
            stop_sim_cell(proc)
        shutil.rmtree(workdir, ignore_errors=True)
    result["tcp_tune"] = tcp_tune
    result["placement"] = {"fifo_priority": fifo_priority, "bench_cpu": cpus[-1] if placed else None,
                           "sim_cell_cpu": cpus[0] if placed else None}
    result["realtime_warnings"] = warnings
    result["machine"] = {"host": platform.node(), "cpus": os.cpu_count(), "python": platform.python_version(),
                         "platform": platform.platform(), "loadavg": os.getloadavg()}
    return result


def _percent(fraction: float | None) -> str:
    return "?" if fraction is None else f"{100 * fraction:.0f}%"


def _state_counts(status: dict) -> dict[str, int]:
    out: dict[str, int] = {}
    for bus in status["buses"].values():
        for d in bus.values():
            out[d["state"]] = out.get(d["state"], 0) + 1
    return out


def register(subparsers) -> None:
    parser = subparsers.add_parser("io", help="I/O path round trip (2 sensors, 18 axes) against sim-cell")
    parser.add_argument("--cycles", type=int, default=2000, help="cycles to time (default 2000)")
    parser.add_argument("--warmup-cycles", type=int, default=WARMUP_CYCLES,
                        help="untimed cycles first (default %(default)s)")
    parser.add_argument("--config", default=str(DEFAULT_CELL), help="cell TOML to copy (default: %(default)s)")
    parser.add_argument("--tcp-tune", action="store_true",
                        help="socketcand buses with TCP_NODELAY/TCP_QUICKACK on the client side")
    parser.add_argument("--wait", choices=("select", "sleep"), default="select",
                        help="wait for the TPDOs in select() on the bus sockets, or sleep-and-poll (default select)")
    parser.add_argument("--fifo-priority", type=int, default=DEMO_FIFO_PRIORITY, metavar="N",
                        help="SCHED_FIFO priority of the timed loop, pinned to the last CPU with sim-cell on the "
                             "first, as the demo runs the daemon (default %(default)s; 0: both time-shared, unpinned)")
    parser.add_argument("--one-write-per-bus", action="store_true",
                        help="send each bus's RPDOs and SYNC in one write (the order before send_pdos), to compare")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args) -> int:
    # python-can's socketcand client warns on every frame split across two TCP reads (normal on a stream).
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    if args.cycles < 1:
        raise WeldctlError(f"--cycles = {args.cycles} must be at least 1")
    if args.fifo_priority < 0:
        raise WeldctlError(f"--fifo-priority = {args.fifo_priority} must be 0 (none) or a SCHED_FIFO priority")
    if args.warmup_cycles < 0:
        raise WeldctlError(f"--warmup-cycles = {args.warmup_cycles} must not be negative")
    r = run_bench(args.cycles, tcp_tune=args.tcp_tune, config=args.config, wait=args.wait,
                  fifo_priority=args.fifo_priority, warmup_cycles=args.warmup_cycles,
                  pdos_first=not args.one_write_per_bus)
    if args.json:
        print(json.dumps(r))
        return 0
    sc = r["sim_cell"]
    print(f"bench io: {r['cycles']} cycles of {r['period_s'] * 1e3:g} ms (after {r['warmup_cycles']} untimed), "
          f"2 F/T sensors + 18 axes on 3 socketcand "
          f"buses (tcp_tune {r['tcp_tune']}, wait {r['wait']}), {r['machine']['cpus']} CPUs, "
          f"load {r['machine']['loadavg'][0]:.2f}")
    pl = r["placement"]
    print(f"  placement: bench SCHED_FIFO {pl['fifo_priority']} on CPU {pl['bench_cpu']}, sim-cell on CPU "
          f"{pl['sim_cell_cpu']}" if pl["fifo_priority"] else "  placement: time-shared, unpinned")
    for w in r["realtime_warnings"]:
        print(f"  warning: {w}")
    print(f"  cycle I/O us (read 2 sensors, read 18 axes, write 18, sync): p50 {r['io_us_p50']:.0f}  "
          f"p99 {r['io_us_p99']:.0f}  p99.9 {r['io_us_p999']:.0f}  max {r['io_us_max']:.0f}   "
          f"(issue 5 asks p99 <= 500)")
    print(f"  round trip us (the same, then until all 18 TPDOs answered the SYNC): p50 "
          f"{r['round_trip_us_p50']:.0f}  p99 {r['round_trip_us_p99']:.0f}  max {r['round_trip_us_max']:.0f}")
    print(f"  incomplete cycles {r['incomplete_cycles']}, sensor reads without a new sample "
          f"{r['sensor_reads_without_sample']}, scheduler overruns {r['scheduler_overruns']}")
    print(f"  sim-cell: lag {sc['lag_ms']:.2f} ms, fell behind {sc['fell_behind_during_bench']} times in "
          f"{sc['ticks_during_bench']} ticks, CPU {100 * sc['cpu_fraction_overall']:.0f}% of one core overall, "
          f"{_percent(sc['cpu_fraction_bench'])} during the cycles, exit {r['exit_code']}")
    print(f"  sim-cell tick work: mean {sc['tick_work_mean_ms']:.2f} ms, max {sc['tick_work_max_ms']:.2f} ms")
    ss = sc["sync_spread_us"]
    if ss.get("n"):
        print(f"  SYNC spread over the buses at the drives, us: p50 {ss['p50']:.1f}  p99 {ss['p99']:.1f}  "
              f"max {ss['max']:.0f}  (mean offset per bus {', '.join(f'{o:.1f}' for o in ss['offset_mean_per_bus'])})")
    print(f"  drives enabled at the end of the timed cycles {r['drives_enabled']}/18; after the run: "
          f"{sc['drive_states_after']}, EMCY frames during it {sc['emcy_during_bench']}")
    return 0
