"""Every fault injected mid-weld in lockstep on the virtual clock: detected in time, every robot stopped together.

The weld is planned once (module fixture); each case builds a fresh cell, welds WELD_CYCLES_BEFORE_FAULT
cycles into the seam, injects its fault and runs until the daemon has latched it and the plant is at rest. Each case asserts:
- detection within the stated number of cycles of the injection;
- the stop done within the stated time (the daemon latched `fault` and every plant axis is at rest);
- every robot stopped together: the relative pose of the two transfer TCPs in the plant moved with the one
  the daemon's commands asked for (FK of the joints it SENT, the faulted axes' too: a drive that ignores its
  command shows up as drift), to within 0.1 mm and 0.1 mrad; the torch's pose relative to transfer1's TCP is
  measured the same way (figure `torch_drift_mm`, the torch must not hit the seam while the arc is off);
- the plant's internal force stayed below max_internal_force_n during the stop;
- the arc was off from the detection cycle on, before the motion stopped.
The figures are collected into FIGURES and printed at the end (docs/SAFETY.md quotes them).
"""

import numpy as np
import pinocchio as pin
import pytest

from weldctl.planning.plan import Planner
from weldctl.runtime.daemon import Daemon
from weldctl.scenario import load_scenario
from weldctl.sim.calibration import simulate_calibration
from weldctl.sim.dio import SimDigitalInputs
from weldctl.sim.inproc import PlantForceSensor, PlantServoGroup, lockstep_daemon_cycle
from weldctl.sim.lockstep import robot2_start_on_true_base
from weldctl.sim.plant import CellPlant, PlantScenario, true_base_world

FIGURES: dict[str, dict] = {}
REST_RAD_S = 1e-3  # every plant axis slower than this counts as at rest
WELD_CYCLES_BEFORE_FAULT = 150


class Disturbance:
    """A settable world wrench on the workpiece (an object, so a deep copy of the rig gets its own)."""

    def __init__(self):
        self.w = np.zeros(6)

    def __call__(self, t_s: float) -> np.ndarray:
        return self.w


class Rig:
    """Daemon + plant + in-process drivers + a settable disturbance and a collision input."""

    def __init__(self, scenario, planner, plan):
        cell = scenario.cell
        q0 = robot2_start_on_true_base(planner, scenario, plan.q[0])
        self.dist = Disturbance()
        self.plant = CellPlant(cell, planner.kin.models, PlantScenario(1, scenario.base_error, self.dist, True), q0)
        self.servos = [PlantServoGroup(self.plant, i, r.drive.counts_per_rad) for i, r in enumerate(cell.robots)]
        self.sensors = [PlantForceSensor(self.plant, i) for i in range(2)]
        self.dio = SimDigitalInputs()
        gravity = tuple(simulate_calibration(cell, i, 1) for i in range(2))
        self.kin = planner.kin
        self.T_base_true = [true_base_world(cell.robots[i], scenario.base_error[i]) for i in range(2)]
        self.daemon = Daemon(cell, plan, self.sensors, self.servos, gravity, kin=planner.kin, dio=self.dio)
        self.daemon.open()
        self.q_prev = self.plant.q_fb_rad.copy()
        self.log: list[dict] = []

    def rel_plant(self, i: int = 1) -> np.ndarray:
        """Robot i's actual TCP relative to transfer1's (i = 1: the closed chain; i = 2: the torch)."""
        return np.linalg.inv(self.plant.T_tcp_world(0)) @ self.plant.T_tcp_world(i)

    def rel_cmd(self, i: int = 1) -> np.ndarray:
        """The same relative pose from the joints the daemon sent, on the robots' TRUE bases (as the plant has
        them): it differs from the realised one by servo lag and by a drive that does not follow its command.
        (A drive's own target would hide the latter: a faulted drive's target is where it stands.)"""
        kin, q = self.kin, self.daemon.q_sent
        T = [(self.T_base_true[r] if r < 2 else kin.T_base_world[r]) @ kin.models[r].fk_flange(q[6 * r:6 * r + 6])
             @ kin.T_tcp_flange[r] for r in (0, i)]
        return np.linalg.inv(T[0]) @ T[1]

    def run(self, n=1, until=None, limit=4000):
        for i in range(limit if until else n):
            lockstep_daemon_cycle(self.daemon, self.plant, self.servos, self.q_prev)
            d = self.daemon
            self.log.append({"cycle": d.cycle - 1, "state": d.state, "arc": d.arc_on,
                             "f_int": self.plant.internal_force_n(), "rel": self.rel_plant(),
                             "rel_cmd": self.rel_cmd(), "torch": self.rel_plant(2), "torch_cmd": self.rel_cmd(2),
                             "speed": float(np.abs(self.plant.qd_fb_rad_s).max())})
            if until and until(d):
                return i + 1
        if until:
            raise AssertionError(f"condition never met; state {self.daemon.state}")
        return n


@pytest.fixture(scope="module", autouse=True)
def print_figures():
    """The measured figures at the end of the module, for docs/SAFETY.md (shown with pytest -s)."""
    yield
    for name, fig in FIGURES.items():
        print(f"\n{name:30s} {fig}", end="")


@pytest.fixture(scope="module")
def planned():
    scenario = load_scenario("paper")
    planner = Planner(scenario.cell)
    return scenario, planner, planner.plan(optimise=False)


@pytest.fixture
def welding(planned):
    """A fresh rig welding mid-seam (a deep copy would break the controller's aliased state arrays)."""
    rig = Rig(*planned)
    d = rig.daemon
    d.command("enable")
    rig.run(until=lambda d: d.state == "enabled")
    d.command("approach")
    rig.run(until=lambda d: d.state == "ready")
    d.command("weld")
    rig.run(until=lambda d: d.state == "welding")
    rig.run(n=WELD_CYCLES_BEFORE_FAULT)
    rig.log.clear()
    return rig


def _pose_delta(A0, A, B0, B):
    """How far the realised relative motion A0 -> A differs from the commanded B0 -> B (m, rad)."""
    E = np.linalg.inv(np.linalg.inv(B0) @ B) @ (np.linalg.inv(A0) @ A)
    return float(np.linalg.norm(E[:3, 3])), float(np.linalg.norm(pin.log3(E[:3, :3])))


def run_fault(rig: Rig, name: str, inject, *, source: str, detect_cycles: int, category: int,
              stop_s: float | None = None, together: bool = True):
    """Inject, run to rest, assert the five properties; record and return the figures."""
    d = rig.daemon
    lim = d.cell.safety
    c0 = d.cycle
    rel0, relc0, torch0, torchc0 = rig.rel_plant(), rig.rel_cmd(), rig.rel_plant(2), rig.rel_cmd(2)
    inject(rig)
    rig.run(until=lambda d: d.fault is not None, limit=detect_cycles + 5)
    detected = d.fault.cycle - c0
    rig.run(until=lambda d: d.state == "fault" and rig.log[-1]["speed"] < REST_RAD_S, limit=2000)
    rest_cycle = rig.log[-1]["cycle"]
    stop_log = [r for r in rig.log if r["cycle"] >= d.fault.cycle]
    drift = [_pose_delta(rel0, r["rel"], relc0, r["rel_cmd"]) for r in stop_log]
    drift_m = max(x for x, _ in drift)
    drift_rad = max(x for _, x in drift)
    torch_m = max(_pose_delta(torch0, r["torch"], torchc0, r["torch_cmd"])[0] for r in stop_log)
    f_max = max(r["f_int"] for r in stop_log)
    stop_time_s = (rest_cycle - d.fault.cycle + 1) * d.period_s
    decel_s = lim.drive_fault_decel_s + 0.05 if category == 1 else lim.stop_decel_s  # + the settle before power off
    stated_s = stop_s if stop_s is not None else decel_s + 0.1
    fig = {"source": d.fault.source, "detect_cycles": detected, "stop_s": round(stop_time_s, 3),
           "drift_mm": round(drift_m * 1e3, 4), "drift_mrad": round(drift_rad * 1e3, 4),
           "torch_drift_mm": round(torch_m * 1e3, 4),
           "f_int_max_n": round(f_max, 2), "category": d.fault.category, "message": d.fault.message}
    FIGURES[name] = fig
    assert d.fault.source.startswith(source), fig
    assert detected <= detect_cycles, fig
    assert d.fault.category == category, fig
    assert stop_time_s <= stated_s, fig
    assert f_max < lim.max_internal_force_n, fig
    # The arc went off in the detection cycle, and stayed off, while the robots still moved.
    assert d.arc_off_cycle == d.fault.cycle
    assert not any(r["arc"] for r in stop_log)
    assert rest_cycle > d.arc_off_cycle
    if together:
        assert drift_m < 1e-4 and drift_rad < 1e-4, fig
    if category == 1:
        assert d.drives_disabled
    else:
        assert not d.drives_disabled
    return fig


CASES = {
    # name: (inject, source, detection cycles, category)
    "sensor silence": (lambda r: r.sensors[1].inject("silent"), "sensor ft2", 7, 2),
    "sensor stale sequence": (lambda r: r.sensors[0].inject("duplicate"), "sensor ft1", 7, 2),
    "sensor status bit": (lambda r: r.sensors[0].inject("status"), "sensor ft1", 1, 2),
    "sensor NaN": (lambda r: r.sensors[1].inject("nan"), "sensor ft2", 1, 2),
    "sensor out of range": (lambda r: r.sensors[1].inject("spike", (0.0, 0.0, 2000.0)), "sensor ft2", 1, 2),
    # 140 N on one sensor along the press: half of it is resultant (70 N, above the 60 N external limit), the
    # internal part 70 - 15 = 55 N stays below its 60 N limit. 150 N put the internal part at 60.0 N, on
    # the limit, and which monitor tripped first then depended on the last digit.
    "force spike": (lambda r: r.sensors[0].inject("spike", (0.0, 0.0, 140.0), samples=3), "external force", 1, 2),
    # 0.2 N per sample: the tolerance (10 N) is crossed after ~50 cycles, then it must persist 10 cycles.
    "sensor drift (cross-check)": (lambda r: r.sensors[0].inject("drift", (0.0, 0.0, 0.2)),
                                   "sensor cross-check", 70, 2),
    "disturbance step 80 N": (lambda r: r.dist.w.__setitem__(slice(0, 3), (80.0, 0.0, 0.0)), "external force", 3, 2),
    "collision input": (lambda r: r.dio.set_input(0, True), "collision", 1, 2),
    "overruns 3 in a row": (lambda r: _overruns(r, 3), "overrun", 3, 2),
    "operator stop": (lambda r: r.daemon.command("stop"), "operator", 0, 2),
    # A faulted drive takes no more commands and stops on its own; every other axis follows it along the path.
    "drive fault (transfer1)": (lambda r: r.servos[0].fault_axis(0), "drive transfer1.j1", 1, 1),
    "drive fault (transfer2)": (lambda r: r.servos[1].fault_axis(0), "drive transfer2.j1", 1, 1),
    "drive fault (welder)": (lambda r: r.servos[2].fault_axis(1), "drive welder.j2", 1, 1),
    "drive fault (transfer2, wrist j4)": (lambda r: r.servos[1].fault_axis(3), "drive transfer2.j4", 1, 1),
    "drive fault (transfer1, all six)": (lambda r: setattr(r.servos[0], "injected_fault", True),
                                         "drive transfer1.j1", 1, 1),
    "drive EMCY (transfer1)": (lambda r: r.servos[0].inject_emcy(3, 0x8130), "drive transfer1.j4", 1, 1),
    "frozen TPDO (welder)": (lambda r: setattr(r.servos[2], "frozen", True), "drive welder", 8, 1),
    # the welder's shoulder (joint 2): 150 cycles into the seam it is the joint that moves (0.05 rad in the next
    # 2 s; the base joint 0.0014 rad, which only the old outer loop's drift into its clamp used to move)
    "welder axis blocked (torch)": (lambda r: r.servos[2].blocked_axes.__setitem__(1, True), "torch", 400, 2),
}


def _overruns(rig: Rig, n: int) -> None:
    """The scheduler reports one overrun per cycle for n cycles (the daemon sees the counter grow)."""
    d = rig.daemon
    step = d.step

    def late_step():
        if late_step.left > 0:
            d.overruns += 1
            late_step.left -= 1
        step()

    late_step.left = n
    d.step = late_step


@pytest.mark.parametrize("name", list(CASES))
def test_fault_stops_every_robot_together(welding, name):
    inject, source, detect, category = CASES[name]
    run_fault(welding, name, inject, source=source, detect_cycles=detect, category=category)


def test_a_drive_fault_is_followed_not_outrun(welding):
    """The faulted transfer2 joint 1 holds where it stands; the seam index goes no further than that axis went
    (it moved at -0.2 rad/s: an S-curve over drive_fault_decel_s would have gone ~20 samples on), every robot
    ends on the path at one index, and the torch stayed with the workpiece."""
    rig = welding
    d = rig.daemon
    k_trip = d.cs.k
    fig = run_fault(rig, "drive fault (transfer2) followed", lambda r: r.servos[1].fault_axis(0),
                    source="drive transfer2.j1", detect_cycles=1, category=1)
    assert abs(d.cs.k_frac - k_trip) < 3.0, (d.cs.k_frac, k_trip)
    assert fig["torch_drift_mm"] < 0.1, fig
    # Every axis rests where the path (shifted by the frozen corrections) puts it at the final index.
    k = d.cs.k_frac
    q_want = d.follow.q_off + d.ctrl.q_plan[int(k)] + (k - int(k)) * (d.ctrl.q_plan[int(k) + 1] - d.ctrl.q_plan[int(k)])
    assert np.abs(rig.plant.q_fb_rad - q_want).max() < 2e-5


def test_a_second_fault_keeps_the_first_cause_and_escalates_to_disable(welding):
    rig = welding
    d = rig.daemon
    rig.sensors[0].inject("status")
    rig.run(n=2)
    assert d.fault.source == "sensor ft1" and d.state == "stopping" and d.cs.blind
    rig.servos[2].fault_axis(4)
    rig.run(until=lambda d: d.state == "fault", limit=200)
    assert d.fault.source == "sensor ft1" and d.drives_disabled


def test_a_discontinuous_command_is_rejected_and_never_sent(welding):
    """A hold that jumps (a bug in a command source) is caught before the write; the last command is kept."""
    rig = welding
    d = rig.daemon
    d.command("stop")
    rig.run(until=lambda d: d.state == "fault", limit=200)
    d.command("reset")
    d.command("enable")
    rig.run(until=lambda d: d.state == "enabled")
    rig.run(n=3)
    sent_before = np.concatenate([g.target_rad for g in rig.servos])
    d.q_hold[14] += 0.05  # 0.05 rad in one 5 ms cycle: 10 rad/s, far beyond the welder's joint 3
    rig.run(n=1)
    assert d.fault.source == "command welder.j3" and "velocity" in d.fault.message
    assert "rejected" in d.fault.message
    sent = np.concatenate([g.target_rad for g in rig.servos])
    assert abs(sent[14] - sent_before[14]) < 1e-6
    FIGURES["discontinuous command"] = {"source": d.fault.source, "detect_cycles": 0, "message": d.fault.message}


def test_stop_profile_is_a_jerk_limited_s_curve_on_the_fractional_seam_index(welding):
    rig = welding
    d = rig.daemon
    k_start = d.cs.k
    d.command("stop")
    ks = []
    while d.state == "stopping":
        rig.run(n=1)
        ks.append(d.cs.k_frac)
    k = np.array([float(k_start)] + ks)
    v = np.diff(k)
    # From one sample per cycle to rest, monotone, over stop_decel_s, and half the distance of full speed.
    assert v.max() <= 1.0 + 1e-12 and v.min() >= -1e-12 and v[-1] < 1e-3
    assert np.all(np.diff(v) <= 1e-12)
    n = round(d.cell.safety.stop_decel_s / d.period_s)
    assert len(ks) in (n, n + 1)
    assert k[-1] - k_start == pytest.approx(n / 2.0, abs=0.01)
    assert any(abs(x - round(x)) > 0.1 for x in ks)  # the index really is fractional
    # The internal force was ramped to the safe hold value.
    f_des = float(np.linalg.norm(d.cs.h_int_des[:3]))
    assert f_des == pytest.approx(d.cell.safety.safe_internal_force_n, rel=1e-9)
    assert abs(rig.plant.internal_force_n() - d.cell.safety.safe_internal_force_n) < 2.0
