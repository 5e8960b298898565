"""`weldctl calibrate-ft`: identify both wrist sensors' bias, gripper mass and centre through the running daemon."""

import json
import sys

from weldctl.paths import DEFAULT_CELL
from weldctl.runtime.calibrate_client import calibrate


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate-ft", help="move the transfer robots' wrists through well-spread orientations (drives enabled, "
        "workpiece NOT held), fit bias + gripper mass + centre of mass, write the file the daemon loads")
    p.add_argument("--socket", help="daemon socket (default: from the config)")
    p.add_argument("--config", default=str(DEFAULT_CELL))
    p.add_argument("--poses", type=int, default=10, help="orientations per sensor, 8 to 12 (default 10)")
    p.add_argument("--out", default="gravity.json", help="calibration file to write (default gravity.json)")
    p.add_argument("--max-residual-n", type=float, default=None, help="refuse a fit above this RMS force residual")
    p.add_argument("--max-residual-nm", type=float, default=None, help="refuse a fit above this RMS torque residual")
    p.add_argument("--no-load", action="store_true", help="write the file only; do not load it into the daemon")
    p.add_argument("--timeout", type=float, default=300.0, help="give up after this many seconds")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from weldctl.commands.ctl import _socket
    from weldctl.config import load_cell
    from weldctl.runtime.ipc import IpcClient

    cell = load_cell(args.config)

    def progress(p, status):
        if not args.json:
            print(f"\rpose {min(p['pose'] + 1, p['poses'])}/{p['poses']} {p['phase']:8s}", end="", flush=True)

    with IpcClient(_socket(args), timeout_s=5.0) as client:
        report = calibrate(client, cell, args.poses, args.out, args.max_residual_n, args.max_residual_nm,
                           load=not args.no_load, timeout_s=args.timeout, progress=progress)
    if args.json:
        print(json.dumps(report))
        return 0
    print()
    for i, s in enumerate(report["sensors"]):
        c = [f"{1000 * v:.1f}" for v in s["com_s"]]
        print(f"sensor {i + 1}: load {s['mass_kg']:.4f} kg  centre [{' '.join(c)}] mm  "
              f"bias F [{' '.join(f'{v:.3f}' for v in s['F0'])}] N  T [{' '.join(f'{v:.4f}' for v in s['T0'])}] N m")
        print(f"          residual {s['residual_force_n_rms']:.4f} N, {s['residual_torque_nm_rms']:.5f} N m RMS; "
              f"condition {s['condition']:.2f}")
    print(f"wrote {report['file']} ({report['poses']} poses)" + ("; loaded into the daemon" if report["loaded"]
                                                                  else ""), file=sys.stderr)
    return 0
