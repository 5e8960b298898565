"""`weldctl bench plant`: CPU cost of one `CellPlant.step` (5 ms cycle, or `--period-s 0.001`: the sim-cell tick),
seam contact closed (~15 N)."""

from __future__ import annotations

import importlib.util
import json
import os
import platform
import sys
import time

import numpy as np

from weldctl.config import load_cell, rpy_matrix
from weldctl.kinematics import RobotModel
from weldctl.seam import seam_of


def _load_plant_module(path: str | None):
    """weldctl.sim.plant, or a CellPlant module from a file (e.g. `git show HEAD:sim/plant.py > old.py`)."""
    if path is None:
        from weldctl.sim import plant

        return plant
    spec = importlib.util.spec_from_file_location("weldctl.sim._bench_reference_plant", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


def _grasp_q(cell, models, plant_mod, T_obj, squeeze_m: float) -> np.ndarray:
    """Both transfer robots on the workpiece at T_obj, robot 2 pushed squeeze_m along its TCP z (into the seam)."""
    qs = []
    for i in range(2):
        r = cell.robots[i]
        T_tcp = T_obj @ r.T_tcp_obj
        if i == 1:
            T_tcp = T_tcp.copy()
            T_tcp[:3, 3] += squeeze_m * T_tcp[:3, 2]
        T_f = np.linalg.inv(plant_mod.true_base_world(r, (0.0,) * 6)) @ T_tcp @ np.linalg.inv(r.T_tcp_flange)
        res = models[i].ik(T_f, np.array(r.home_rad))
        if not res.ok:
            raise RuntimeError(f"bench: no IK for {r.name}: {res.reason}")
        qs.append(res.q)
    qs.append(np.array(cell.robots[2].home_rad))
    return np.concatenate(qs)


def _squeezed_plant(plant_mod, cell, models, T_obj, force_n: float, settle_steps: int):
    """A plant of plant_mod with robot 2 squeezing the pipes to about force_n, settled; and its command."""
    period = cell.scheduler.period_s
    q0 = _grasp_q(cell, models, plant_mod, T_obj, 0.0)
    # Squeeze: three springs in series along the upper pipe's axis, stiffened by the grasp offsets; one
    # secant correction from a short settle gets within a few percent of force_n.
    k_w, k_n = cell.plant.wrist_stiffness[2], cell.plant.contact_normal_stiffness_n_m
    squeeze = force_n * (2.0 / k_w + 1.0 / k_n)
    for _ in range(2):
        probe = plant_mod.CellPlant(cell, models, plant_mod.PlantScenario(seed=1), q0)
        q_cmd = _grasp_q(cell, models, plant_mod, T_obj, squeeze)
        for _ in range(settle_steps):
            probe.step(probe.t_s, q_cmd, period)
        f = probe.internal_force_n()
        if f > 0.0:
            squeeze *= force_n / f
    plant = plant_mod.CellPlant(cell, models, plant_mod.PlantScenario(seed=1), q0)
    q_cmd = _grasp_q(cell, models, plant_mod, T_obj, squeeze)
    for _ in range(settle_steps):
        plant.step(plant.t_s, q_cmd, period)
    return plant, q_cmd


def bench_plant(steps: int = 2000, force_n: float = 15.0, plant_file: str | None = None,
                settle_steps: int = 200, against_file: str | None = None, period_s: float | None = None,
                pause_s: float = 0.0) -> dict:
    """Time `steps` steps of period_s (default the controller's 5 ms; 0.001: the sim-cell tick), after
    `settle_steps` 5 ms steps, with robot 2 squeezing the pipes to about force_n.

    pause_s > 0 sleeps that long before every step, as the sim-cell loop waits for its next tick: a CPU that
    idled (caches and clocks cold, on a shared machine) makes the same step several times slower.

    With against_file, a second plant (from that file, e.g. the previous sim/plant.py) is stepped in the same
    loop, the two alternating which goes first, so both see the same machine load; its figures are under
    "against".
    """
    cell = load_cell()
    models = [RobotModel(cell.urdf_path(r), r.flange_frame, r.T_tcp_flange, r.joints.pos_min_rad,
                         r.joints.pos_max_rad) for r in cell.robots]
    seam = seam_of(cell.workpiece)
    T_obj = np.eye(4)
    T_obj[:3, :3] = rpy_matrix((0.0, 0.0, cell.seam.weld_yaw_rad)) @ seam.frame(0.0).T
    T_obj[:3, 3] = cell.layout.object_xyz_m
    period = cell.scheduler.period_s if period_s is None else float(period_s)
    files = [plant_file] if against_file is None else [plant_file, against_file]
    rigs = [_squeezed_plant(_load_plant_module(f), cell, models, T_obj, force_n, settle_steps) for f in files]
    us = np.empty((len(rigs), steps))
    cpu0 = time.process_time()
    for k in range(steps):
        for j in (range(len(rigs)) if k % 2 == 0 else reversed(range(len(rigs)))):
            plant, q_cmd = rigs[j]
            if pause_s > 0.0:
                time.sleep(pause_s)
            t0 = time.perf_counter_ns()
            plant.step(plant.t_s, q_cmd, period)
            us[j, k] = (time.perf_counter_ns() - t0) / 1000.0
    cpu_s = time.process_time() - cpu0

    def figures(name, plant, t_us, cpu):
        return {
            "plant": name or "weldctl.sim.plant",
            "steps": steps,
            "period_s": period,
            "pause_s": pause_s,
            "plant_step_s": plant.step_s,
            "contact_force_n": plant.internal_force_n(),
            "contact_ok": plant.contact_ok,
            "step_median_us": float(np.median(t_us)),
            "step_p99_us": float(np.percentile(t_us, 99)),
            "step_mean_us": float(t_us.mean()),
            "realtime_factor": steps * period / (t_us.sum() * 1e-6),
            "realtime_factor_cpu": steps * period / cpu if cpu > 0.0 else float("inf"),
        }

    # With two plants the CPU time is split in proportion to their wall times.
    share = us.sum(axis=1) / us.sum()
    result = figures(plant_file, rigs[0][0], us[0], cpu_s * share[0])
    if against_file is not None:
        result["against"] = figures(against_file, rigs[1][0], us[1], cpu_s * share[1])
    result.update({"cpus": os.cpu_count(), "machine": platform.machine(), "python": platform.python_version(),
                   "loadavg": os.getloadavg()})
    return result


def register(subparsers) -> None:
    parser = subparsers.add_parser("plant", help="CPU cost of the simulated plant per 5 ms step, contact closed")
    parser.add_argument("--steps", type=int, default=2000)
    parser.add_argument("--force-n", type=float, default=15.0, help="seam contact force to squeeze to")
    parser.add_argument("--plant-file", default=None,
                        help="time the CellPlant of this file instead (e.g. an older sim/plant.py)")
    parser.add_argument("--against", default=None, metavar="PLANT_FILE",
                        help="also time the CellPlant of this file, alternating step by step in the same loop")
    parser.add_argument("--period-s", type=float, default=None,
                        help="step length (default: the controller period; 0.001 for the sim-cell tick)")
    parser.add_argument("--pause-s", type=float, default=0.0,
                        help="sleep this long before every step (0.0007: the sim-cell loop's idle between ticks)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.set_defaults(func=run)


def run(args) -> int:
    result = bench_plant(args.steps, args.force_n, args.plant_file, against_file=args.against,
                         period_s=args.period_s, pause_s=args.pause_s)
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"plant: {result['steps']} steps of {result['period_s'] * 1e3:g} ms ({result['plant_step_s'] * 1e3:g} ms "
          f"substeps), contact {result['contact_force_n']:.2f} N, {result['cpus']} CPUs {result['machine']}, "
          f"load {result['loadavg'][0]:.2f}")
    for r in (result, result.get("against")):
        if r is None:
            continue
        print(f"  {r['plant']}: us per step: median {r['step_median_us']:.1f}  p99 {r['step_p99_us']:.1f}  "
              f"mean {r['step_mean_us']:.1f}; realtime factor (plant alone): {r['realtime_factor']:.1f}x wall, "
              f"{r['realtime_factor_cpu']:.1f}x CPU")
    return 0
