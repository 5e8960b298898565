"""`weldctl sim-cell`: the simulated cell (plant, F/T sensors on UDP, drives behind socketcand) as one process."""

from __future__ import annotations

import signal
import sys

from weldctl.paths import DEFAULT_CELL


def register(subparsers) -> None:
    parser = subparsers.add_parser(
        "sim-cell", help="serve the simulated cell on 127.0.0.1 (F/T sensors over UDP, drives over socketcand)")
    parser.add_argument("--config", default=str(DEFAULT_CELL), help="cell TOML (default: %(default)s)")
    parser.add_argument("--scenario", default="paper", help="scenario name or TOML file (default: paper)")
    parser.add_argument("--plan", metavar="DIR", help="start from this plan's weld start (default: plan now, "
                        "without layout optimisation)")
    parser.add_argument("--control", metavar="PATH", help="control socket (default: $RUNTIME_DIRECTORY, "
                        "$XDG_RUNTIME_DIR or /tmp)")
    parser.add_argument("--status-every", type=float, default=5.0, metavar="S",
                        help="print a status line every S seconds (0: never; default 5)")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: run until "
                        "SIGTERM/SIGINT)")
    parser.add_argument("--disturbance-at", type=float, metavar="S",
                        help="start the scenario's disturbance timeline S seconds after the cell is up "
                             "(default: no disturbance)")
    parser.add_argument("--inject", action="append", default=[], metavar="KIND[:TARGET]@T_S",
                        help="inject a fault T_S seconds after the cell is up, e.g. silence:ft2@3 or fault:welder@5 "
                             "(repeatable; kinds as `weldctl sim-inject`)")
    parser.add_argument("--fifo-priority", type=int, default=0, metavar="N",
                        help="SCHED_FIFO priority 1-99 for the simulated cell's loop (0 = none): emulated hardware "
                             "should not stall for tens of ms (the drives' watchdogs take that for a lost master)")
    parser.add_argument("--cpu", type=int, default=-1, metavar="N",
                        help="pin the simulated cell to CPU N (-1 = no pinning); `weldctl demo` keeps it off the "
                             "daemon's CPU")
    parser.add_argument("--watchdog-floor-ms", type=float, default=0.0, metavar="MS",
                        help="the emulated drives' SYNC and heartbeat watchdogs wait at least MS (default: 40 ms "
                             "SYNC, 45 ms heartbeat; real drives 15-30 ms); for demos on shared machines whose "
                             "stalls would otherwise quick-stop the cell")
    parser.add_argument("--released", action="store_true",
                        help="start with both grippers open, the pipes in their fixture (F/T calibration); the "
                             "control commands `grasp` and `release` switch later")
    parser.set_defaults(func=run)


def parse_inject(spec: str) -> tuple[float, str, str]:
    """`KIND[:TARGET]@T_S` -> (t_s, kind, target); the target defaults to ft1 for sensor kinds."""
    what, sep, t = spec.rpartition("@")
    if not sep or not what:
        raise ValueError(f"--inject {spec!r} must be KIND[:TARGET]@T_S")
    kind, _, target = what.partition(":")
    t_s = float(t)
    if not t_s >= 0.0:
        raise ValueError(f"--inject {spec!r}: time {t} must be >= 0 s")
    return t_s, kind, target or "ft1"


def run(args) -> int:
    from weldctl.runtime.scheduler import apply_realtime
    from weldctl.runtime.sdnotify import Notifier, watchdog_interval_s
    from weldctl.scenario import load_scenario
    from weldctl.sim.cell import build_sim_cell

    stop: list[int] = []

    def on_signal(signum, frame):
        stop.append(signum)

    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    notifier = Notifier()
    try:
        schedule = sorted(parse_inject(x) for x in args.inject)
    except ValueError as exc:
        print(f"sim-cell: {exc}", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario, args.config)
        if not 0.0 <= args.watchdog_floor_ms <= 10_000.0:
            print(f"sim-cell: --watchdog-floor-ms = {args.watchdog_floor_ms} must be in [0, 10000]", file=sys.stderr)
            return 2
        cell = build_sim_cell(scenario, args.plan, control_path=args.control,
                              disturbance_at_s=args.disturbance_at, watchdog_floor_ms=args.watchdog_floor_ms)
        if getattr(args, "released", False):
            cell.plant.set_grasped(False)
        if not 0 <= args.fifo_priority <= 99:
            print(f"sim-cell: --fifo-priority = {args.fifo_priority} must be in [0, 99]", file=sys.stderr)
            return 2
        for w in apply_realtime(timer_slack_ns=1, fifo_priority=args.fifo_priority, cpu=args.cpu):
            print(f"sim-cell: warning: {w}", file=sys.stderr)
        try:
            cell.open()
            ports = ",".join(str(p) for p in cell.sensor_ports)
            print(f"sim-cell listening: socketcand 127.0.0.1:{cell.server.port} channels "
                  f"{','.join(cell.buses)}, F/T UDP {ports}, control {cell.control_path}", flush=True)
            print("sim-cell ready", flush=True)  # the line tests and `weldctl demo` wait for
            notifier.ready(f"serving socketcand :{cell.server.port}, F/T :{ports}")
            wd = watchdog_interval_s()
            every = [(min(0.5, wd / 2) if wd else 0.5, notifier.watchdog)]
            if args.status_every and args.status_every > 0:
                every.append((args.status_every, lambda: print(cell.status_line(), flush=True)))
            if schedule:
                every.append((0.005, _injector(cell, schedule)))
            cell.serve(lambda: bool(stop), args.duration, every)
            notifier.stopping()
            print(cell.status_line(), flush=True)
        finally:
            cell.close()
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
        notifier.close()
    return 0


def _injector(cell, schedule: list[tuple[float, str, str]]):
    """A periodic callback of the serve loop that fires each scheduled injection once, on the cell's clock."""
    pending = list(schedule)

    def fire() -> None:
        from weldctl.errors import WeldctlError

        now = cell.clock() - cell.t0_s
        while pending and pending[0][0] <= now:
            t_s, kind, target = pending.pop(0)
            try:
                result = cell._h_inject({"kind": kind, "target": target})
                print(f"sim-cell: injected {kind} on {target} at {now:.3f} s: {result}", flush=True)
            except WeldctlError as exc:
                print(f"sim-cell: inject {kind} on {target} failed: {exc}", file=sys.stderr, flush=True)

    return fire
