"""`weldctl plan`: plan the weld on the configured cell, print a summary, optionally write plan files and plots."""

import json
import math
import sys

from tqdm import tqdm

from weldctl.config import load_cell
from weldctl.paths import DEFAULT_CELL


def register(subparsers) -> None:
    parser = subparsers.add_parser("plan", help="plan the weld: initial position, object and joint trajectories")
    parser.add_argument("--config", default=str(DEFAULT_CELL), help="cell TOML (default: %(default)s)")
    parser.add_argument("--scenario", metavar="NAME",
                        help="plan a scenario's cell (its [cell] table over the cell file), e.g. lateral45")
    parser.add_argument("--out", metavar="DIR", help="write plan.npz, plan.json and PNG plots here")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    parser.add_argument("--no-optimise", action="store_true", help="keep the nominal initial weld position")
    parser.set_defaults(func=run)


def run(args) -> int:
    from weldctl.planning.plan import Planner

    if args.scenario:
        from weldctl.scenario import load_scenario

        cell = load_scenario(args.scenario, args.config).cell
    else:
        cell = load_cell(args.config)
    planner = Planner(cell)
    bar = tqdm(total=100, desc="planning", unit="%", file=sys.stderr, disable=None,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}")
    weights = {"layout": 85, "joints": 5, "collisions": 10, "passes": 0}
    done: dict[str, float] = {}

    def progress(stage: str, fraction: float):
        done[stage] = fraction
        bar.set_description(f"planning: {stage}")
        bar.n = int(sum(weights[s] * f for s, f in done.items()))
        bar.refresh()

    plan = planner.plan(optimise=not args.no_optimise, progress=progress)
    bar.n = 100
    bar.close()
    if args.out:
        plan.save(args.out)
        from weldctl.planning.plots import write_plan_plots

        plan.summary["plots"] = [str(p) for p in write_plan_plots(plan, planner, args.out)]
    s = plan.summary
    if args.json:
        print(json.dumps(s))
        return 0
    print(f"weld planned in {s['planning_time_s']:.2f} s ({cell.seam.position_mode})")
    x = s["initial_position_m"]
    print(f"  initial weld position  [{x[0]:.3f}, {x[1]:.3f}, {x[2]:.3f}] m"
          + (f"   objective {s['objective']:.3f} (nominal {s['nominal_objective']:.3f})" if s["objective"] else ""))
    if s["indices"]:
        for key in ("datbdmm", "fm", "gje"):
            print(f"  {key:8s} {s['indices'][key]:9.4f} at the optimum, {s['nominal_indices'][key]:9.4f} nominal")
    lo, hi = s["dihedral_deg_range"]
    print(f"  joint: branch at {math.degrees(s['branch_angle_rad']):g} deg, offset {s['branch_offset_m'] * 1000:g} mm; "
          f"dihedral angle {lo:.1f} to {hi:.1f} deg")
    print(f"  weld {s['seam_length_m'] * 1000:.1f} mm at {s['travel_speed_m_s'] * 1000:.2f} mm/s: "
          f"{s['weld_duration_s']:.2f} s, {s['samples']} samples; approach {s['approach_duration_s']:.2f} s")
    print(f"  torch on seam within {s['max_seam_error_m'] * 1000:.2e} mm, "
          f"bisector tilt {s['max_bisector_tilt_deg']:.2e} deg, "
          f"torch turn {s['max_torch_orientation_change_deg']:.2e} deg, grasp drift {s['max_grasp_drift_m']:.1e} m")
    print(f"  min clearance {s['min_clearance_m'] * 1000:.1f} mm between {' and '.join(s['min_clearance_pair'])}")
    for note in s["notes"]:
        print(f"  note: {note}")
    if args.out:
        print(f"  wrote {args.out}/plan.npz, plan.json and {len(s['plots'])} plots")
    return 0
