"""The same weld in lockstep over CANopen (python-can virtual bus) and over EtherCAT (fake pysoem master):
the transport is chosen by configuration alone and the force figures agree."""

import numpy as np
import pytest

from weldctl.planning.plan import Planner
from weldctl.runtime.daemon import Daemon
from weldctl.scenario import load_scenario
from weldctl.sim.calibration import simulate_calibration
from weldctl.sim.lockstep import robot2_start_on_true_base
from weldctl.sim.plant import CellPlant, PlantScenario
from weldctl.sim.transport_lockstep import TransportCell


@pytest.fixture(scope="module")
def planned():
    scenario = load_scenario("paper")
    planner = Planner(scenario.cell)
    return scenario, planner, planner.plan(optimise=False)


def weld(planned, transport, fault_at_sample=None, inject=None):
    scenario, planner, plan = planned
    cell = scenario.cell
    q0 = robot2_start_on_true_base(planner, scenario, plan.q[0])
    plant = CellPlant(cell, planner.kin.models, PlantScenario(1, scenario.base_error, None, True), q0)
    tc = TransportCell(cell, plant, transport)
    tc.open_setup()
    gravity = tuple(simulate_calibration(cell, i, 1) for i in range(2))
    d = Daemon(cell, plan, tc.sensors, tc.groups, gravity, kin=planner.kin)
    d._read()
    d.q_hold[:] = d.q_fb
    d.q_cmd[:] = d.q_fb
    forces, states = [], []

    def run_until(state, limit=20000):
        for _ in range(limit):
            d.step()
            tc.after_daemon_step()
            states.append(d.state)
            if d.state == "welding":
                h = plant.true_wrenches_obj()
                forces.append(0.5 * (h[2] - h[8]))
                if fault_at_sample is not None and d.cs.k == fault_at_sample:
                    inject(tc)
            if fault_at_sample is not None and d.state == "fault":
                raise Stopped()
            if d.state == state:
                return
            assert d.state != "fault", d.fault
        raise AssertionError(f"{transport}: never reached {state}, state {d.state}")

    try:
        d.command("enable")
        run_until("enabled")
        d.command("approach")
        run_until("ready")
        d.command("weld")
        run_until("releasing")
        run_until("ready")
    except Stopped:
        for _ in range(10):  # the drives apply the disable the fault staged
            d.step()
            tc.after_daemon_step()
    finally:
        tc.close()
    return np.array(forces), states, (d, tc, plant)


class Stopped(Exception):
    pass


def test_canopen_and_ethercat_complete_the_same_weld_with_matching_forces(planned):
    f_can, s_can, (d_can, *_) = weld(planned, "canopen")
    f_ecat, s_ecat, (d_ecat, *_) = weld(planned, "ethercat")
    for d in (d_can, d_ecat):
        assert d.fault is None and d.status()["seam_progress_pct"] == pytest.approx(100.0)
    rms = lambda f: float(np.sqrt(np.mean((f - 15.0) ** 2)))
    r_can, r_ecat = rms(f_can), rms(f_ecat)
    assert r_can < 0.2 and r_ecat < 0.2
    assert abs(r_can - r_ecat) <= 0.05 * max(r_can, r_ecat) + 1e-3, (r_can, r_ecat)
    assert abs(f_can.mean() - f_ecat.mean()) <= 0.05 * 15.0


def test_ethercat_working_counter_fault_stops_every_axis_together(planned):
    def inject(tc):
        tc.groups[1]._master.inject_wkc_error(cycles=5)

    _, states, (d, tc, plant) = weld(planned, "ethercat", fault_at_sample=300, inject=inject)
    assert d.fault is not None and d.fault.category == 1 and "transfer2" in d.fault.source
    assert "stopping" in states and states[-1] == "fault"
    # Every robot's drives are disabled together at the end of the category 1 stop, and the plant is at rest.
    assert np.abs(plant.qd_fb_rad_s).max() < 1e-2
    assert all(s != "OPERATION_ENABLED" for r in d.status()["robots"] for s in r["drive_states"])
