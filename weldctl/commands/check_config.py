"""`weldctl check-config [FILE]`: validate a cell file, print a short summary (exit 0) or the error (exit 2)."""

import math

from weldctl.config import bus_load_fraction, load_cell
from weldctl.paths import DEFAULT_CELL


def register(subparsers) -> None:
    parser = subparsers.add_parser("check-config", help="validate a cell configuration file")
    parser.add_argument("file", nargs="?", default=str(DEFAULT_CELL), help="cell TOML (default: %(default)s)")
    parser.set_defaults(func=run)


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
    return 0
