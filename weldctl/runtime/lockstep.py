"""Lockstep simulation: the controller cycle against the plant on a virtual clock, deterministic and fast."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from weldctl.control.cycle import DONE, ENGAGING, HOLD, PHASE_NAMES, RELEASING, WELDING, Controller, CycleInputs
from weldctl.errors import PlanningError
from weldctl.planning.plan import Plan, Planner
from weldctl.runtime.telemetry import TelemetryWriter
from weldctl.scenario import Scenario
from weldctl.schema import to_plain
from weldctl.sim.calibration import simulate_calibration
from weldctl.sim.plant import CellPlant, PlantScenario, true_base_world

# Records carry these keys; `compute_us` is the only wall-clock field (excluded from determinism checks).
WALL_CLOCK_KEYS = ("compute_us",)


@dataclass
class RunResult:
    summary: dict
    records: list[dict]
    header: dict
    plan: Plan
    extra: dict = field(default_factory=dict)


def encoder_quantise(q_rad: np.ndarray, counts_per_rad: np.ndarray) -> np.ndarray:
    """What a drive reports: the position rounded to whole encoder counts."""
    return np.round(q_rad * counts_per_rad) / counts_per_rad


def robot2_start_on_true_base(planner: Planner, scenario: Scenario, q_plan0: np.ndarray) -> np.ndarray:
    """Robot 2 physically grasped its pipe where its TRUE base put it, so its wrist starts at rest.

    The controller then commands the plan from the nominal base, and the calibration error loads the work.
    """
    cell, kin = scenario.cell, planner.kin
    q0 = q_plan0.copy()
    T_true = true_base_world(cell.robots[1], scenario.base_error[1])
    T_tcp1 = kin.T_base_world[0] @ kin.models[0].fk_flange(q0[:6]) @ kin.T_tcp_flange[0]
    T_obj = T_tcp1 @ np.linalg.inv(cell.robots[0].T_tcp_obj)
    T_flange2 = np.linalg.inv(T_true) @ T_obj @ kin.T_flange_obj[1]
    res = kin.models[1].ik(T_flange2, q0[6:12])
    if not res.ok:
        raise PlanningError(f"robot 2 cannot reach its grasp from its true base: {res.reason}")
    q0[6:12] = res.q
    return q0


def run_lockstep(scenario: Scenario, plan: Plan | None = None, planner: Planner | None = None,
                 progress=None) -> RunResult:
    """Plan (unless given), calibrate the sensors, engage, weld the whole seam, release; return telemetry."""
    cell = scenario.cell
    spec = scenario.spec
    planner = planner or Planner(cell)
    t_plan = time.perf_counter()
    if plan is None:
        plan = planner.plan()
    planning_s = time.perf_counter() - t_plan
    period = cell.scheduler.period_s
    gravity = tuple(simulate_calibration(cell, i, spec.seed) for i in range(2))
    ctrl = Controller(cell, planner.kin, plan, gravity)
    state = ctrl.new_state()

    hold_n = int(round(spec.timeline.hold_s / period))
    engage_n = int(round(cell.control.engage_ramp_s / period)) + int(round(cell.control.engage_settle_s / period))
    weld_n = ctrl.n_samples - 1
    release_n = int(round(cell.control.release_ramp_s / period))
    t_weld0 = (hold_n + engage_n) * period
    total_cycles = hold_n + engage_n + weld_n + release_n

    def disturbance(t_s: float) -> np.ndarray:
        return scenario.disturbance_world(t_s - t_weld0)

    q0 = robot2_start_on_true_base(planner, scenario, plan.q[0])
    def disturbance_batch(t_s: np.ndarray) -> np.ndarray:
        return scenario.disturbance_world_batch(t_s - t_weld0)

    plant = CellPlant(cell, planner.kin.models, PlantScenario(spec.seed, scenario.base_error, disturbance,
                                                              spec.sensor_noise, disturbance_batch), q0)
    counts = np.concatenate([np.array(r.drive.counts_per_rad) for r in cell.robots])
    ft = np.zeros((2, 6))
    fresh = np.zeros(2, bool)
    inp = CycleInputs(ft, fresh, encoder_quantise(plant.q_fb_rad, counts))
    schedule = [(HOLD, hold_n), (ENGAGING, engage_n), (WELDING, weld_n), (RELEASING, release_n)]
    rec = Recorder(total_cycles)
    q_prev = state.q_cmd.copy()
    t = 0.0
    cycle = 0
    wall0 = time.perf_counter()
    total = sum(n for _, n in schedule)
    for phase, n in schedule:
        state.phase = phase
        for _ in range(n):
            for i in range(2):
                s = plant.sensor_sample(i)
                fresh[i] = s is not None
                if s is not None:
                    ft[i, :3], ft[i, 3:] = s.force_n, s.torque_nm
            inp.q_fb_rad = encoder_quantise(plant.q_fb_rad, counts)
            c0 = time.perf_counter_ns()
            q_cmd = ctrl.step(state, inp)
            compute_us = (time.perf_counter_ns() - c0) / 1000.0
            rec.add(t, state, ctrl, plant, inp, compute_us)
            # As a CSP drive: the target ramps from the last one over the interpolation period.
            plant.step(t, q_cmd, period, ramp_from=q_prev)
            q_prev[:] = q_cmd
            t = round(t + period, 9)
            cycle += 1
            if progress is not None and cycle % 200 == 0:
                progress(cycle / total)
    wall_s = time.perf_counter() - wall0
    state.phase = DONE
    header = {"format": "weldctl-telemetry", "version": 1, "period_s": period,
              "config": {"cell": to_plain(cell), "scenario": to_plain(spec), "source": "lockstep"}}
    records = rec.records()
    summary = summarise(records, cell.control.mode, period, cell.control.h_int_des[2])
    summary.update({"wall_time_s": wall_s, "realtime_factor": cycle * period / wall_s, "planning_time_s": planning_s,
                    "scenario": spec.name, "seed": spec.seed, "ik_failures": state.ik_failures})
    return RunResult(summary, records, header, plan)


def write_telemetry(path, result: RunResult) -> None:
    """The run as a telemetry file, in the daemon's format (header map, then one map per cycle)."""
    writer = TelemetryWriter.to_file(path, period_s=result.header["period_s"], config=result.header["config"])
    try:
        for record in result.records:
            if not writer.append(record):
                writer.flush()
                writer.append(record)
    finally:
        writer.close()


class Recorder:
    """Preallocated telemetry columns filled every cycle; records (maps) are built after the run.

    `add` is on the lockstep loop's path: it copies each vector into its slice of one preallocated row
    (one `np.concatenate(..., out=row)`), and keeps derived columns (h_int_true, torch_err_m) for `records`,
    where they are formed for all cycles at once with the same elementwise arithmetic. The plant caches its
    per-state queries, so the several reads after a step share one evaluation.
    """

    VECTORS = {"q_cmd": 18, "q_fb": 18, "h_meas": 12, "h_int_des": 6, "h_int": 6, "h_ext_des": 6, "h_ext": 6,
               "h_int_true": 6, "obj_err": 6, "robot_err": 12, "obj_pos_actual": 3, "obj_pos_plan": 3,
               "tcp_pos_actual": 9, "tcp_pos_plan": 9}
    SCALARS = ("t", "theta", "torch_err_m", "contact_force_n", "compute_us")
    # Row layout of the per-cycle buffer: the vectors as `add` copies them, then the seam point (3) and the
    # true robot-on-object wrenches (12) from which torch_err_m and h_int_true are derived.
    _ROW = (("q_cmd", 18), ("q_fb", 18), ("h_meas", 12), ("h_int_des", 6), ("h_int", 6), ("h_ext_des", 6),
            ("h_ext", 6), ("obj_err", 6), ("robot_err", 12), ("obj_pos_actual", 3), ("obj_pos_plan", 3),
            ("tcp_pos_actual", 9), ("tcp_pos_plan", 9), ("_seam_point", 3), ("_h_true", 12))

    def __init__(self, n: int):
        self.n = 0
        self._slices = {}
        start = 0
        for key, d in self._ROW:
            self._slices[key] = slice(start, start + d)
            start += d
        self._rows = np.zeros((n, start))
        self._scalars = np.zeros((n, 4))  # t, theta, contact_force_n, compute_us
        self.phase = np.zeros(n, dtype=np.int8)
        self.k = np.zeros(n, dtype=np.int64)

    def add(self, t, s, ctrl: Controller, plant: CellPlant, inp: CycleInputs, compute_us: float) -> None:
        i, out, k = self.n, s.coord.out, s.k
        theta = ctrl.theta[k]
        self.k[i] = k
        self.phase[i] = s.phase
        sc = self._scalars[i]
        sc[0], sc[1], sc[2], sc[3] = t, theta, plant.internal_force_n(), compute_us
        T_tcp = [plant.T_tcp_world(j)[:3, 3] for j in range(3)]
        np.concatenate((s.q_cmd, inp.q_fb_rad, s.h_meas, s.h_int_des, out.h_int_obj, s.h_ext_des, out.h_ext_obj,
                        out.corr_obj, out.corr_r1, out.corr_r2, plant.T_obj_world[:3, 3], ctrl.T_obj_world[k, :3, 3],
                        *T_tcp, ctrl.tcp_plan_world[:, k].reshape(9), plant.seam_point_world(float(theta)),
                        plant.true_wrenches_obj()), out=self._rows[i])
        self.n += 1

    @property
    def cols(self) -> dict[str, np.ndarray]:
        """The telemetry columns of the cycles recorded so far, in VECTORS then SCALARS order."""
        n, rows, sl = self.n, self._rows[:self.n], self._slices
        cols = {}
        for key in self.VECTORS:
            if key == "h_int_true":
                h_true = rows[:, sl["_h_true"]]
                cols[key] = 0.5 * (h_true[:, :6] - h_true[:, 6:])
            else:
                cols[key] = rows[:, sl[key]]
        sc = self._scalars[:n]
        torch = rows[:, sl["tcp_pos_actual"]][:, 6:9] - rows[:, sl["_seam_point"]]
        cols.update({"t": sc[:, 0], "theta": sc[:, 1], "torch_err_m": np.sqrt(np.sum(torch * torch, axis=1)),
                     "contact_force_n": sc[:, 2], "compute_us": sc[:, 3]})
        return cols

    def records(self) -> list[dict]:
        """One plain map per cycle, the telemetry format (same keys as the daemon's records)."""
        n, c = self.n, self.cols
        lists = {k: v.tolist() for k, v in c.items()}
        out = []
        for i in range(n):
            r = {k: lists[k][i] for k in lists}
            r["cycle"] = i
            r["k"] = int(self.k[i])
            r["state"] = PHASE_NAMES[int(self.phase[i])]
            r["robot_err"] = [r["robot_err"][:6], r["robot_err"][6:]]
            r["tcp_pos_actual"] = [r["tcp_pos_actual"][0:3], r["tcp_pos_actual"][3:6], r["tcp_pos_actual"][6:9]]
            r["tcp_pos_plan"] = [r["tcp_pos_plan"][0:3], r["tcp_pos_plan"][3:6], r["tcp_pos_plan"][6:9]]
            out.append(r)
        return out


def summarise(records: list[dict], mode: str, period_s: float, h_int_goal: float) -> dict:
    """Figures over the welding phase (after the engage ramp), from the plant's true internal wrench."""
    weld = [r for r in records if r["state"] == "welding"]
    if not weld:
        return {"control": mode, "duration_s": 0.0, "cycles": len(records)}
    h = np.array([r["h_int_true"] for r in weld])
    err = h[:, 2] - h_int_goal
    torch = np.array([r["torch_err_m"] for r in weld])
    return {
        "control": mode,
        "duration_s": len(weld) * period_s,
        "cycles": len(records),
        "rms_internal_force_error_n": float(np.sqrt(np.mean(err**2))),
        "max_internal_force_error_n": float(np.abs(err).max()),
        "max_internal_force_n": float(np.linalg.norm(h[:, :3], axis=1).max()),
        "rms_torch_error_m": float(np.sqrt(np.mean(torch**2))),
        "max_torch_error_m": float(torch.max()),
    }
