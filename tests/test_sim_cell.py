"""`weldctl sim-cell` in another process on free loopback ports, driven by the real drivers from this one."""

from __future__ import annotations

import logging
import signal
import socket
import time

import numpy as np
import pytest

from weldctl.bench.io import start_sim_cell
from weldctl.config import load_cell
from weldctl.drivers.base import AxisCommand
from weldctl.drivers.canopen import CanopenServoGroup
from weldctl.drivers.cia402 import DriveState
from weldctl.drivers.optoforce import OptoForceSensor
from weldctl.errors import WeldctlError
from weldctl.paths import DEFAULT_CELL
from weldctl.runtime.ipc import IpcClient
from weldctl.sim.cell import cell_toml_with_ports

G = 9.81


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)
    workdir = tmp_path_factory.mktemp("simcell")
    # --duration: a safety net so a failed test run cannot leave the process behind.
    proc, path, ft_ports, can_port = start_sim_cell(DEFAULT_CELL, workdir, ("--status-every", "0",
                                                                            "--duration", "120"))
    cell = load_cell(path)
    yield {"proc": proc, "cell": cell, "path": path, "ft_ports": ft_ports, "can_port": can_port,
           "control": workdir / "sim-cell.sock"}
    if proc.poll() is None:
        proc.kill()
    proc.communicate(timeout=10)


def _sensors(cell):
    return [OptoForceSensor(s.address, s.port, s.counts_per_n, s.counts_per_nm, s.rate_hz, s.filter_code)
            for s in (cell.sensor_for(cell.robots[i].name) for i in range(2))]


def _drain(sensor, seconds):
    """Every sample read during `seconds`."""
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        s = sensor.read()
        if s is not None:
            out.append(s)
        time.sleep(0.002)
    return out


def test_cell_toml_with_ports_rewrites_only_the_ports(tmp_path):
    path = cell_toml_with_ports(DEFAULT_CELL, tmp_path, 31000, [31001, 31002])
    cell = load_cell(path)
    assert {b.port for b in cell.buses} == {31000}
    assert [s.port for s in cell.sensors] == [31001, 31002]
    ref = load_cell(DEFAULT_CELL)
    assert [r.drive for r in cell.robots] == [r.drive for r in ref.robots]
    assert cell.plant == ref.plant and cell.workpiece == ref.workpiece


def test_sensors_stream_the_plants_wrenches(sim):
    cell = sim["cell"]
    sensors = _sensors(cell)
    try:
        for s in sensors:
            s.open()
        samples = [_drain(s, 0.4) for s in sensors]
        with IpcClient(sim["control"]) as ctl:
            status = ctl.call("status")
        samples += [_drain(s, 0.1) for s in sensors]
    finally:
        for s in sensors:
            s.close()
    for i in range(2):
        got = samples[i] + samples[i + 2]
        assert len(got) > 100, f"sensor {i}: only {len(got)} samples in 0.5 s"
        last = np.array(got[-1].force_n)
        plant = np.array(status["sensors"][i]["force_n"])
        # The emulator low-passes (filter code 3) and quantises what the plant measured: same wrench.
        np.testing.assert_allclose(last, plant, atol=0.3)
        # At rest, apart (no contact yet), each wrist carries gripper + its own pipe, plus the sensor bias.
        pipe_kg = (0.1120, 0.0648)[i]
        weight_n = (cell.plant.gripper_mass_kg + pipe_kg) * G
        bias_n = np.linalg.norm(cell.sensor_for(cell.robots[i].name).bias_n)
        assert abs(np.linalg.norm(last) - weight_n) <= bias_n + 0.3
    assert not np.allclose(samples[0][-1].force_n, samples[1][-1].force_n, atol=0.5)


def _groups(cell):
    bus_of = {b.name: b for b in cell.buses}
    out = []
    for r in cell.robots:
        b = bus_of[r.drive.bus]
        out.append(CanopenServoGroup(b.channel, b.interface, r.drive.node_ids, r.drive.counts_per_rad,
                                     period_s=cell.scheduler.period_s, bitrate=b.bitrate, host=b.host, port=b.port))
    return out


def _expected_q0(cell):
    from weldctl.planning.plan import Planner
    from weldctl.scenario import load_scenario
    from weldctl.sim.lockstep import robot2_start_on_true_base

    scenario = load_scenario("paper", cell.source)
    planner = Planner(scenario.cell)
    plan = planner.plan(optimise=False)
    q_plan = np.asarray(plan.q[0])
    return q_plan, robot2_start_on_true_base(planner, scenario, q_plan)


def _cycle(groups, cmds, n, period_s, ramp=None):
    """n CSP cycles: read, write, sync on the period; ramp(k, cmds) may change the commands."""
    t = time.monotonic()
    for k in range(n):
        for g, c in zip(groups, cmds, strict=True):
            g.read()
            if ramp is not None:
                ramp(k, c, groups.index(g))
            g.write(c)
            g.sync()
        t += period_s
        time.sleep(max(0.0, t - time.monotonic()))


def test_drives_enable_report_the_start_and_follow_a_csp_move(sim):
    cell = sim["cell"]
    q_plan, q0 = _expected_q0(cell)
    assert not np.allclose(q0[6:12], q_plan[6:12])  # the paper's calibration error moves robot 2's start
    groups = _groups(cell)
    period = cell.scheduler.period_s
    try:
        for g in groups:
            g.open()
        for g in groups:
            g.enable()
        cmds = []
        for g in groups:
            fb = g.read()
            assert (fb.state == DriveState.OPERATION_ENABLED).all()
            c = AxisCommand.zeros(6)
            c.pos_cmd_rad[:] = fb.pos_fb_rad
            cmds.append(c)
        _cycle(groups, cmds, 10, period)
        q_fb = np.concatenate([g.read().pos_fb_rad for g in groups])
        cpr = np.concatenate([np.array(r.drive.counts_per_rad) for r in cell.robots])
        # Within encoder resolution of the plan's start (robot 2 on its true base, as in lockstep).
        np.testing.assert_allclose(q_fb, q0, atol=1.5 / cpr.min(), rtol=0)
        np.testing.assert_allclose(q_fb[:6], q_plan[:6], atol=1.5 / cpr.min(), rtol=0)
        np.testing.assert_allclose(q_fb[12:], q_plan[12:], atol=1.5 / cpr.min(), rtol=0)

        # The welder's wrist joint 6 moves 0.02 rad in 0.2 s over CSP, then holds.
        start = cmds[2].pos_cmd_rad.copy()

        def ramp(k, c, gi):
            if gi == 2:
                c.pos_cmd_rad[5] = start[5] + 0.02 * min(1.0, (k + 1) / 40)

        _cycle(groups, cmds, 100, period, ramp)
        q_end = np.concatenate([g.read().pos_fb_rad for g in groups])
        assert abs(q_end[17] - (start[5] + 0.02)) < 1e-3
        np.testing.assert_allclose(q_end[:17], q_fb[:17], atol=2e-4, rtol=0)

        # A drive fault injected through the control socket shows in that drive's statusword.
        with IpcClient(sim["control"]) as ctl:
            ctl.call("inject", kind="fault", target="can2:6", code=0x2310)
            with pytest.raises(WeldctlError, match="unknown kind"):
                ctl.call("inject", kind="melt", target="can2")
        _cycle(groups, cmds, 5, period)
        fb = groups[2].read()
        assert fb.state[5] == DriveState.FAULT and fb.last_emcy[5] == 0x2310
        assert (fb.state[:5] == DriveState.OPERATION_ENABLED).all()
    finally:
        for g in groups:
            g.close()


def test_control_socket_status_and_sensor_silence(sim):
    cell = sim["cell"]
    with IpcClient(sim["control"]) as ctl:
        status = ctl.call("status")
        for key in ("t_plant_s", "lag_s", "internal_force_n", "contact_ok", "buses", "sensors", "fell_behind"):
            assert key in status
        assert sorted(status["buses"]) == sorted(b.channel for b in cell.buses)
        assert all(len(b) == 6 for b in status["buses"].values())
        end = time.monotonic() + 10.0  # the plant advances in real time (the module's cell may be new)
        while status["t_plant_s"] <= 0.5 and time.monotonic() < end:
            time.sleep(0.05)
            status = ctl.call("status")
        assert status["t_plant_s"] > 0.5
        sensors = _sensors(cell)
        try:
            for s in sensors:
                s.open()
            assert len(_drain(sensors[0], 0.2)) > 20
            ctl.call("inject", kind="silence", target=cell.sensors[0].name)
            _drain(sensors[0], 0.05)  # what was already in flight
            silent = _drain(sensors[0], 0.3)
            other = _drain(sensors[1], 0.1)
            ctl.call("inject", kind="sensor_clear", target=cell.sensors[0].name)
            back = _drain(sensors[0], 0.2)
        finally:
            for s in sensors:
                s.close()
        assert silent == [] and len(other) > 10 and len(back) > 20
        counters = ctl.call("status")["sensors"][0]["counters"]
        assert counters["records_silenced"] > 100


def test_sigterm_exits_zero_and_releases_the_ports(sim):
    proc = sim["proc"]
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err[-2000:]
    assert b"sim-cell t=" in out  # the closing status line
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT is fine, a listener is not
        s.bind(("127.0.0.1", sim["can_port"]))
        s.listen(1)
    for port in sim["ft_ports"]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", port))
    assert not sim["control"].exists()


def test_bench_enables_every_group_in_one_exchange():
    """bench io's enable_groups keeps syncing every group each period until ALL are enabled (one group
    enabled after the other would leave the first ones without SYNC); a group that never gets there is
    named in the error."""
    from weldctl.bench.io import enable_groups

    class FakeGroup:
        def __init__(self, name, cycles_to_enable):
            self.name, self.left, self.syncs, self.reads = name, cycles_to_enable, 0, 0

        def read(self):
            self.reads += 1

        def enable_step(self):
            self.left -= 1
            return self.left < 0

        def sync(self):
            self.syncs += 1

        def stuck_description(self):
            return f"{self.name} stuck" if self.left >= 0 else ""

    groups = [FakeGroup("a", 1), FakeGroup("b", 5), FakeGroup("c", 3)]
    enable_groups(groups, 0.0005)
    assert [g.syncs for g in groups] == [5, 5, 5]  # a and c kept their SYNC while b was still walking
    slow = [FakeGroup("a", 0), FakeGroup("never", 10**9)]
    with pytest.raises(WeldctlError, match="never stuck"):
        enable_groups(slow, 0.001, timeout_s=0.02)
    assert "a stuck" not in "; ".join(g.stuck_description() for g in slow)


def test_bench_reads_process_cpu_time():
    import os

    from weldctl.bench.io import _proc_cpu_s

    t0 = _proc_cpu_s(os.getpid())
    x = 0
    for i in range(300_000):
        x += i * i
    t1 = _proc_cpu_s(os.getpid())
    assert t0 is not None and t1 is not None and t1 >= t0 >= 0.0
    assert _proc_cpu_s(2**30) is None  # no such process
