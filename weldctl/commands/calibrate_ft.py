"""`weldctl calibrate-ft`: identify both wrist sensors' bias, gripper mass and centre through the running daemon."""

import json
import sys
import time

from weldctl.paths import DEFAULT_CELL

POLL_S = 0.2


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


def calibrate(client, cell, n_poses: int, out_path, max_residual_n=None, max_residual_nm=None, load: bool = True,
              timeout_s: float = 300.0, progress=None) -> dict:
    """The whole run over an open IpcClient: poses chosen here (offline), executed by the daemon's cycle, fitted
    here, written to out_path and (load) loaded into the daemon. Returns the report; raises WeldctlError
    (GravityCalibrationError for a fit refused) with the reason."""
    import numpy as np

    from weldctl.cell_kinematics import CellKinematics
    from weldctl.errors import WeldctlError
    from weldctl.runtime import calibrate as cal

    status = client.call("status")
    if status["state"] != "enabled":
        raise WeldctlError(f"calibrate-ft: the daemon is {status['state']}; it must be enabled (drives on, "
                           "holding) with the workpiece not held")
    q_now = np.concatenate([r["q_cmd_rad"] for r in status["robots"]])
    kin = CellKinematics(cell)
    poses = cal.wrist_poses(kin, q_now, n_poses)
    client.call("calibrate", poses=poses.tolist())
    deadline = time.monotonic() + timeout_s
    while True:
        time.sleep(POLL_S)
        status = client.call("status")
        if progress is not None and status.get("calibration"):
            progress(status["calibration"], status)
        if status["state"] != "calibrating":
            break
        if time.monotonic() > deadline:
            client.call("stop")
            raise WeldctlError(f"calibrate-ft: not done after {timeout_s:g} s; stopped")
    if status["state"] != "enabled":
        fault = status.get("fault") or {}
        raise WeldctlError(f"calibrate-ft: the run ended in state {status['state']}: {fault.get('message', '')}")
    result = client.call("calibration")
    limits = {}
    if max_residual_n is not None:
        limits["max_residual_n"] = max_residual_n
    if max_residual_nm is not None:
        limits["max_residual_nm"] = max_residual_nm
    models = cal.fit(result, **limits)
    cal.save_calibration(out_path, models, extra={"poses": result["poses"]})
    if load:
        # The daemon uses the models from its next cycle and saves them where it loads them at start.
        client.call("gravity", sensors=[cal.model_to_plain(m) for m in models], save=True)
    return {"file": str(out_path), "loaded": load, "poses": result["poses"],
            "sensors": [cal.model_to_plain(m) for m in models]}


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
