"""End to end over loopback (marked slow): `weldctl sim-cell` and `weldctl daemon` as separate processes, faults mid-weld.

As `weldctl demo` does: a temporary cell file on free ports, the plan saved to a directory, the wrist sensors'
calibration in a file, both processes started with the CLI. While the daemon welds:
1. SIGKILL of the daemon: the emulated drives must leave OPERATION ENABLED on their own (heartbeat consumer /
   SYNC watchdog, 0x6007 = quick stop) within 50 ms of the last SYNC, and the plant's internal force stays
   below `safety.max_internal_force_n`; a daemon started again comes up `disabled` and can enable again.
2. Sensor silence injected through sim-cell's control socket: a category 2 sensor trip, the arc off in the
   detection cycle, a controlled stop that completes, drives left powered, internal force below the limit.
3. A drive fault injected on one welder axis: a category 1 stop, then every drive disabled.
Figures are printed (`pytest -s`) and quoted in docs/SAFETY.md. Run:
`python -m pytest -m slow -s tests/test_e2e_faults.py`.
"""

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from weldctl.commands.daemon import save_gravity
from weldctl.config import load_cell
from weldctl.errors import WeldctlError
from weldctl.paths import DEFAULT_CELL
from weldctl.planning.plan import Planner
from weldctl.runtime.ipc import IpcClient
from weldctl.runtime.scheduler import DEMO_FIFO_PRIORITY  # the same real-time setup as `weldctl demo`
from weldctl.scenario import load_scenario
from weldctl.sim.calibration import simulate_calibration
from weldctl.sim.cell import cell_toml_with_ports, free_ports

pytestmark = pytest.mark.slow

STATE_TIMEOUT_S = 120.0
QUICK_STOP_LIMIT_S = 0.050  # issue 7: drives stop within 50 ms of losing SYNC / heartbeat
WELD_PROGRESS_PCT = 3.0  # inject once this much of the seam is welded


@pytest.fixture(scope="module")
def planned():
    """The plan and the sensor calibration, written once; each test gets fresh ports and processes."""
    work = Path(tempfile.mkdtemp(prefix="weldctl-e2e-"))
    scenario = load_scenario("paper")
    plan = Planner(scenario.cell).plan(optimise=False)
    plan.save(work / "plan")
    save_gravity(work / "gravity.json", [simulate_calibration(scenario.cell, i, scenario.spec.seed) for i in range(2)])
    yield work
    shutil.rmtree(work, ignore_errors=True)


def _spawn(args, log: Path, ready: str, timeout_s: float = 90.0) -> subprocess.Popen:
    """A `weldctl` subprocess with stdout and stderr in `log`; returns once `ready` appears there."""
    start = log.stat().st_size if log.exists() else 0  # a restart appends: look only at the new part
    f = open(log, "ab")
    proc = subprocess.Popen([sys.executable, "-m", "weldctl.cli", *args], stdout=f, stderr=subprocess.STDOUT,
                            start_new_session=True)
    f.close()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if ready in log.read_bytes()[start:].decode(errors="replace"):
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"`weldctl {args[0]}` exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        time.sleep(0.05)
    proc.kill()
    raise RuntimeError(f"`weldctl {args[0]}` not ready after {timeout_s:g} s:\n{log.read_text()[-3000:]}")


def _stop(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


class Cell:
    """sim-cell and the daemon, started on fresh loopback ports in a short temporary directory."""

    def __init__(self, planned: Path):
        self.planned = planned
        self.dir = Path(tempfile.mkdtemp(prefix="weldctl-e2e-run-"))
        can_port, = free_ports(1)
        self.cell_path = cell_toml_with_ports(DEFAULT_CELL, self.dir, can_port, free_ports(2, socket.SOCK_DGRAM))
        self.cell = load_cell(self.cell_path)
        self.sock = self.dir / "weldctl.sock"
        self.control = self.dir / "sim-cell.sock"
        self.sim = self.daemon = None
        self.sim = _spawn(["sim-cell", "--config", str(self.cell_path), "--scenario", "paper", "--plan",
                           str(planned / "plan"), "--control", str(self.control), "--status-every", "0",
                           "--fifo-priority", str(DEMO_FIFO_PRIORITY - 10)],
                          self.dir / "sim-cell.log", "sim-cell ready")
        self.start_daemon()

    def start_daemon(self) -> None:
        self.daemon = _spawn(["daemon", "--config", str(self.cell_path), "--plan", str(self.planned / "plan"),
                              "--socket", str(self.sock), "--gravity", str(self.planned / "gravity.json"),
                              "--fifo-priority", str(DEMO_FIFO_PRIORITY)],
                             self.dir / "daemon.log", "weldctl daemon ready")
        self.client = IpcClient(self.sock, timeout_s=10.0)

    def wait_for(self, states: set, timeout_s: float = STATE_TIMEOUT_S, allow_fault: bool = False) -> dict:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout_s:
            st = self.client.call("status")
            if st["state"] in states:
                return st
            if st["state"] == "fault" and not allow_fault:
                raise AssertionError(f"daemon fault while waiting for {states}: {st['fault']}\n{self.logs()}")
            time.sleep(0.02)
        raise AssertionError(f"still {st['state']} after {timeout_s:g} s waiting for {states}\n{self.logs()}")

    def weld(self) -> dict:
        """enable, approach, weld; returns the status once WELD_PROGRESS_PCT of the seam is done."""
        c = self.client
        c.call("enable")
        self.wait_for({"enabled"})
        c.call("approach")
        self.wait_for({"ready"})
        c.call("weld")
        self.wait_for({"welding"})
        t0 = time.monotonic()
        while time.monotonic() - t0 < STATE_TIMEOUT_S:
            st = c.call("status")
            if st["state"] != "welding":
                raise AssertionError(f"weld ended early in {st['state']}: {st['fault']}\n{self.logs()}")
            if st["seam_progress_pct"] >= WELD_PROGRESS_PCT:
                return st
            time.sleep(0.05)
        raise AssertionError(f"weld made no progress\n{self.logs()}")

    def logs(self) -> str:
        out = []
        for name in ("daemon.log", "sim-cell.log"):
            p = self.dir / name
            if p.exists():
                out.append(f"--- {name}\n{p.read_text(errors='replace')[-2000:]}")
        return "\n".join(out)

    def close(self) -> None:
        self.client.close()
        _stop(self.daemon)
        _stop(self.sim)
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture
def cell(planned):
    c = Cell(planned)
    yield c
    c.close()


class SimPoller(threading.Thread):
    """Polls sim-cell's `status` as fast as it answers; keeps (local monotonic time, digest) samples."""

    def __init__(self, control: Path, interval_s: float = 0.0):
        super().__init__(daemon=True)
        self.control, self.interval_s = control, interval_s
        self.samples: list[dict] = []
        self.stop_flag = threading.Event()
        self.error: BaseException | None = None

    def run(self):
        try:
            with IpcClient(self.control, timeout_s=10.0) as c:
                while not self.stop_flag.is_set():
                    st = c.call("status")
                    drives = [d for bus in st["buses"].values() for d in bus.values()]
                    self.samples.append({
                        "t": time.monotonic(), "t_sim": st["t_wall_s"], "f_int": st["internal_force_n"],
                        "contact": st["contact_ok"], "enabled": st["drives_enabled"],
                        "syncs": sum(d["counters"]["syncs"] for d in drives),
                        "states": [d["state"] for d in drives], "emcy": sum(d["emcy"] for d in drives),
                        "q": np.array(st["q_fb_rad"]),
                    })
                    if self.interval_s:
                        time.sleep(self.interval_s)
        except BaseException as exc:  # noqa: BLE001 - surfaced by stop()
            self.error = exc

    def stop(self) -> list[dict]:
        self.stop_flag.set()
        self.join(timeout=20)
        assert self.error is None, f"sim-cell status poller: {self.error!r}"
        return self.samples


def _force_during(samples, t0: float, t1: float = float("inf")) -> float:
    return max(s["f_int"] for s in samples if t0 <= s["t"] <= t1)


# ------------------------------------------------------------------------------------------------ SIGKILL
def test_daemon_sigkill_mid_weld_drives_quick_stop_and_a_restart_comes_up_disabled(cell):
    cell.weld()
    poller = SimPoller(cell.control)
    poller.start()
    time.sleep(0.3)
    t_kill = time.monotonic()
    os.kill(cell.daemon.pid, signal.SIGKILL)
    cell.daemon.wait(timeout=10)
    time.sleep(1.0)
    samples = poller.stop()
    limit_n = cell.cell.safety.max_internal_force_n

    before = [s for s in samples if s["t"] < t_kill]
    assert before and all(s["enabled"] == 18 for s in before), "drives were not all enabled while welding"
    final_syncs = samples[-1]["syncs"]
    k = next(i for i, s in enumerate(samples) if s["syncs"] == final_syncs)  # first sample after the last SYNC
    j = next(i for i, s in enumerate(samples) if s["enabled"] == 0)  # first sample with every drive stopped
    assert 0 < k <= j, (k, j)
    # The last SYNC arrived in (t_sim[k-1], t_sim[k]]; every drive had left OPERATION ENABLED by t_sim[j] and
    # not yet at t_sim[j-1] (sim-cell's own clock, the one its watchdogs run on).
    lo = samples[j - 1]["t_sim"] - samples[k]["t_sim"]
    hi = samples[j]["t_sim"] - samples[k - 1]["t_sim"]
    first_off = next(i for i, s in enumerate(samples) if s["enabled"] < 18)
    kill_to_stop = samples[j]["t"] - t_kill
    f_max = _force_during(samples, t_kill)
    f_weld = max(s["f_int"] for s in before)
    q_end = [s["q"] for s in samples if s["t"] > samples[j]["t"] + 0.3]
    drift = float(np.abs(q_end[-1] - q_end[0]).max()) if len(q_end) > 1 else float("nan")
    poll_dt = float(np.median(np.diff([s["t_sim"] for s in samples])))
    print(f"\nsigkill: last SYNC -> all drives out of OPERATION ENABLED: between {lo * 1e3:.1f} and "
          f"{hi * 1e3:.1f} ms (first drive off {1e3 * (samples[first_off]['t_sim'] - samples[k]['t_sim']):.1f} "
          f"ms); kill -> stopped {kill_to_stop * 1e3:.1f} ms (local clock); status poll every {poll_dt * 1e3:.2f} "
          f"ms; EMCY +{samples[-1]['emcy'] - before[-1]['emcy']}; internal force max {f_max:.2f} N after the "
          f"kill ({f_weld:.2f} N before; limit {limit_n:g} N); contact kept {all(s['contact'] for s in samples)}; "
          f"axis motion in the last 0.7 s {drift:.2e} rad; states at the end {sorted(set(samples[-1]['states']))}")
    assert lo <= QUICK_STOP_LIMIT_S, f"drives still enabled {lo * 1e3:.1f} ms after the last SYNC"
    # The upper bound proves the 50 ms only when the polls around both events were tight; a sample gap
    # wider than 5 ms (a stalled poller) leaves only the lower bound above.
    assert hi <= QUICK_STOP_LIMIT_S or hi - lo > 0.005, f"drives stopped {hi * 1e3:.1f} ms after the last SYNC"
    assert all(s["enabled"] == 0 for s in samples[j:]), "a drive came back without a master"
    assert "OPERATION_ENABLED" not in samples[-1]["states"]
    assert f_max < limit_n
    assert all(s["contact"] for s in samples), "the closed chain let go of the workpiece"
    assert drift < 1e-3, "axes still moving after the quick stop"

    # (2) restart after the crash: the stale socket is replaced and the daemon comes up disabled.
    cell.client.close()
    cell.start_daemon()
    st = cell.client.call("status")
    print(f"restart: state {st['state']}, fault {st['fault']}, drive states "
          f"{sorted({s for r in st['robots'] for s in r['drive_states']})}")
    assert st["state"] == "disabled" and st["fault"] is None and not st["arc"]
    assert all(s != "OPERATION_ENABLED" for r in st["robots"] for s in r["drive_states"])
    cell.client.call("enable")
    st = cell.wait_for({"enabled"}, timeout_s=30)
    assert all(s == "OPERATION_ENABLED" for r in st["robots"] for s in r["drive_states"])


# ------------------------------------------------------------------------------------------------ injected faults
def _inject_and_follow(cell, kind: str, target: str) -> tuple[dict, dict, list[dict], float]:
    """Inject through sim-cell's control socket mid-weld; follow the daemon to `fault` with sim-cell polled."""
    st0 = cell.weld()
    poller = SimPoller(cell.control, interval_s=0.002)
    poller.start()
    time.sleep(0.2)
    with IpcClient(cell.control, timeout_s=10.0) as sim:
        before = cell.client.call("status")
        t_inject = time.monotonic()
        result = sim.call("inject", kind=kind, target=target)
    st = cell.wait_for({"fault"}, timeout_s=30, allow_fault=True)
    time.sleep(0.5)  # the drives' and plant's state after the stop
    samples = poller.stop()
    st_end = cell.client.call("status")
    print(f"\ninject {kind} on {target} at cycle {before['cycle']} (weld {st0['seam_progress_pct']:.1f} %): "
          f"{result}\n  fault {st['fault']}\n  stop {st['stop']}")
    return before, st_end, samples, t_inject


def _assert_stopped_in_time(cell, before, st, samples, t_inject, category):
    sch, lim = cell.cell.scheduler, cell.cell.safety
    fault, stop = st["fault"], st["stop"]
    decel_s = lim.stop_decel_s if category == 2 else lim.drive_fault_decel_s + 0.05
    stop_s = (stop["done_cycle"] - stop["started_cycle"]) * sch.period_s
    f_max = _force_during(samples, t_inject)
    print(f"  detected {fault['cycle'] - before['cycle']} cycles after the inject request was sent; stop "
          f"{stop_s:.3f} s (stated {decel_s + 0.1:.3f} s); internal force max {f_max:.2f} N during the stop "
          f"(limit {lim.max_internal_force_n:g} N); overruns {st['overruns']}")
    assert fault["category"] == category and stop["category"] == category
    assert stop["arc_off_cycle"] == fault["cycle"] and not st["arc"]
    assert stop["started_cycle"] == fault["cycle"] and stop["done_cycle"] > stop["started_cycle"]
    assert stop_s <= decel_s + 0.1
    assert f_max < lim.max_internal_force_n
    assert all(s["contact"] for s in samples), "the closed chain let go of the workpiece"


def test_sensor_silence_mid_weld_trips_a_category_2_stop(cell):
    before, st, samples, t_inject = _inject_and_follow(cell, "silence", "ft2")
    fault = st["fault"]
    assert fault["source"] == "sensor ft2", fault
    # The request's loopback trip and sim-cell's next tick come on top of sensor_timeout_cycles.
    assert fault["cycle"] - before["cycle"] <= cell.cell.safety.sensor_timeout_cycles + 40
    _assert_stopped_in_time(cell, before, st, samples, t_inject, category=2)
    # Category 2 keeps the drives powered, holding the last command.
    assert not st["stop"]["drives_disabled"]
    after = [s for s in samples if s["t"] > t_inject]
    assert after[-1]["enabled"] == 18


def test_drive_fault_mid_weld_trips_a_category_1_stop_and_disables_every_drive(cell):
    node = cell.cell.welder.drive.node_ids[1]
    before, st, samples, t_inject = _inject_and_follow(cell, "fault", f"welder:{node}")
    fault = st["fault"]
    assert fault["source"].startswith("drive welder"), fault
    assert fault["cycle"] - before["cycle"] <= 40
    _assert_stopped_in_time(cell, before, st, samples, t_inject, category=1)
    assert st["stop"]["drives_disabled"]
    end = samples[-1]
    print(f"  drive states at the end {sorted(set(end['states']))}")
    assert end["enabled"] == 0 and "FAULT" in end["states"]
    try:
        cell.client.call("weld")
        raise AssertionError("weld accepted in state fault")
    except WeldctlError as exc:
        assert "refused in state fault" in str(exc)
