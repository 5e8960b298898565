"""`weldctl check-config [FILE]`: validate a cell file, print a short summary (exit 0) or the error (exit 2)."""

import json
import math
import sys

import numpy as np

from weldctl.config import bus_load_fraction, load_cell
from weldctl.paths import DEFAULT_CELL


def register(subparsers) -> None:
    parser = subparsers.add_parser("check-config", help="validate a cell configuration file")
    parser.add_argument("file", nargs="?", default=str(DEFAULT_CELL), help="cell TOML (default: %(default)s)")
    parser.add_argument("--json", action="store_true", help="print the summary and the loop margins as JSON")
    parser.set_defaults(func=run)


def loop_report(cell) -> dict:
    """The force loops' margins from the discrete-time model (weldctl/control/loop_model.py): the schedule's
    crossover per extra delay at this period and at 2 and 1 ms, the margins across the stiffness range with
    the scheduled gains, and control.inner's fixed gains (the paper's) at the range's ends for comparison."""
    from weldctl.control.loop_model import AxisGains, margins
    from weldctl.control.schedule import inner_schedule, loop_timing

    sc = cell.control.schedule
    out: dict = {"phase_margin_min_deg": sc.phase_margin_min_deg, "gain_margin_min_db": sc.gain_margin_min_db,
                 "periods": []}
    for period in sorted({cell.scheduler.period_s, 0.002, 0.001}, reverse=True):
        s = inner_schedule(cell, period_s=period)
        rows = []
        for n, (fc, m) in enumerate(s.table[:5]):
            rows.append({"extra_delay_cycles": n, "crossover_hz": fc, **(m.as_dict() if m else {"stable": False})})
        out["periods"].append({"period_s": period, "configured_extra_delay": sc.extra_delay_cycles,
                               "crossover_hz": s.crossover_hz, "per_delay": rows})
    timing = loop_timing(cell)
    inner = cell.control.inner
    fixed = AxisGains(M=inner.M[2], B=inner.B[2], sigma=inner.sigma) if inner.B[2] > 0 else None
    s = inner_schedule(cell)
    rng = []
    for k in np.geomspace(sc.stiffness_min_n_m, sc.stiffness_max_n_m, 5):
        row = {"stiffness_n_m": float(k)}
        if s.crossover_hz > 0:
            row["scheduled"] = margins(k, s.shape.gains(k, s.crossover_hz, timing.period_s), timing).as_dict()
        if fixed is not None:
            row["fixed"] = margins(k, fixed, timing).as_dict()
        rng.append(row)
    out["range"] = rng
    out["nominal"] = None if s.margins is None else s.margins.as_dict()
    return out


def run(args) -> int:
    cell = load_cell(args.file)
    period_s = cell.scheduler.period_s
    print(f"{args.file}: ok, cell {cell.name!r}, period {period_s * 1000:g} ms")
    for r in cell.robots:
        print(f"  {r.role:8s} {r.name:10s} {r.urdf}  base {list(r.base_xyz_m)} m  bus {r.drive.bus} "
              f"nodes {list(r.drive.node_ids)}")
    for b in cell.buses:
        n = sum(len(r.drive.node_ids) for r in cell.robots if r.drive.bus == b.name)
        load = bus_load_fraction(n, period_s, b.bitrate) if b.transport == "canopen" else 0.0
        print(f"  bus {b.name}: {b.transport}/{b.interface} {b.channel}, {n} drives, load {load:.1%}")
    for s in cell.sensors:
        print(f"  sensor {s.name} on {s.robot}: {s.address}:{s.port} at {s.rate_hz:g} Hz")
    w = cell.workpiece
    print(f"  pipes R = {w.lower_radius_m} m, r = {w.upper_radius_m} m, branch at "
          f"{math.degrees(w.branch_angle_rad):g} deg, offset {w.branch_offset_m * 1000:g} mm; "
          f"seam {cell.seam.position_mode}, "
          f"{cell.seam.travel_speed_m_s * 1000:g} mm/s")
    c = cell.control
    print(f"  control {c.mode}: outer sigma {c.outer.sigma} (bound {c.outer.sigma_bound(c.lambda_s):.3g}), "
          f"inner sigma {c.inner.sigma} (bound {c.inner.sigma_bound(c.lambda_s):.3g})")
    rep = loop_report(cell)
    sc = c.schedule
    print(f"  force loops (discrete-time model; required phase margin {sc.phase_margin_min_deg:g} deg, gain margin "
          f"{sc.gain_margin_min_db:g} dB):")
    for per in rep["periods"]:
        cells = ", ".join(f"+{r['extra_delay_cycles']}: {r['crossover_hz']:.2f} Hz" for r in per["per_delay"])
        print(f"    period {per['period_s'] * 1000:g} ms, scheduled crossover per extra delay (cycles): {cells}")
    for row in rep["range"]:
        line = f"    k {row['stiffness_n_m']:9.3g} N/m:"
        if "scheduled" in row:
            m = row["scheduled"]
            line += f" scheduled PM {m['phase_margin_deg']:5.1f} deg GM {m['gain_margin_db']:5.1f} dB;"
        if "fixed" in row:
            m = row["fixed"]
            line += (f" fixed control.inner gains {'stable' if m['stable'] else 'UNSTABLE'}, "
                     f"PM {m['phase_margin_deg']:6.1f} deg, crossover {m['crossover_hz']:.1f} Hz")
        print(line)
    if args.json:
        print(json.dumps({"file": args.file, "loops": rep}, default=float))
    nominal = rep["nominal"]
    if sc.enabled and nominal is None:
        print(f"{args.file}: control.schedule.extra_delay_cycles = {sc.extra_delay_cycles}: no crossover in "
              f"[{sc.crossover_min_hz}, {sc.crossover_max_hz}] Hz keeps phase margin >= {sc.phase_margin_min_deg} "
              f"deg and gain margin >= {sc.gain_margin_min_db} dB at period {period_s * 1000:g} ms",
              file=sys.stderr)
        return 2
    if not sc.enabled and c.mode != "none":
        bad = [r for r in rep["range"] if "fixed" in r and not r["fixed"]["stable"]]
        if bad:
            print(f"{args.file}: control.inner.B = {c.inner.B[2]} with control.schedule.enabled = false is unstable "
                  f"from {bad[0]['stiffness_n_m']:.3g} N/m (control.schedule.stiffness_max_n_m = "
                  f"{sc.stiffness_max_n_m:.3g} N/m): enable the schedule or narrow the range", file=sys.stderr)
            return 2
    return 0
