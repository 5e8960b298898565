"""CSP master on a python-can virtual bus against the in-process drive emulator: byte transcripts, enable,
cycle, quick stop, errors naming the drive, bus-load figures, fuzzed frame ingest."""

import itertools
import threading
import time

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from weldctl.drivers.base import AxisCommand, ServoGroup
from weldctl.drivers.canopen import CanopenServoGroup, bus_load_fraction, check_bus_load, drive_cycle_time_s
from weldctl.drivers.cia402 import DriveState
from weldctl.errors import ConfigError, DriverError
from weldctl.sim.drive import DriveBus, DriveConfig

_chan = itertools.count()
MASTER_IDS = {0x000, 0x080} | set(range(0x201, 0x280)) | set(range(0x601, 0x680))


class VirtualCell:
    """Drives pumped by a test thread on one virtual channel, a recorder, and the master's bus."""

    def __init__(self, nodes, **cfg):
        self.channel = f"weldctl-test-{next(_chan)}"
        self.emu_bus = can.Bus(interface="virtual", channel=self.channel)
        self.rec = can.Bus(interface="virtual", channel=self.channel)
        self.master_bus = can.Bus(interface="virtual", channel=self.channel)
        cfg.setdefault("sync_timeout_factor", 200.0)  # the test thread may be starved: no spurious stops
        self.drives = DriveBus.with_nodes(nodes, DriveConfig(**cfg), bus=self.emu_bus)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._th = threading.Thread(target=self._pump, daemon=True)
        self._th.start()

    def _pump(self):
        while not self._stop.is_set():
            with self._lock:
                self.drives.poll(time.monotonic(), timeout_s=0.0005)

    def recorded(self):
        out = []
        while (m := self.rec.recv(0)) is not None:
            out.append((m.arbitration_id, bytes(m.data)))
        return out

    def close(self):
        self._stop.set()
        self._th.join()
        for b in (self.emu_bus, self.rec, self.master_bus):
            b.shutdown()


@pytest.fixture
def cell2():
    c = VirtualCell([1, 2])
    yield c
    c.close()


def group(cell, nodes, **kw):
    kw.setdefault("heartbeat_consumer_ms", 2000)
    return CanopenServoGroup(cell.channel, "virtual", nodes, [1000.0] * len(nodes), bus=cell.master_bus, **kw)


def boot_requests(n):
    """Every SDO request of the configuration of node n, exact 8 bytes (expedited downloads)."""
    r, t = 0x200 + n, 0x180 + n
    hx = [
        "2f60600008000000", "2fc2600105000000", "2fc26002fd000000", "2306100088130000",
        f"23001401{r & 0xFF:02x}{r >> 8:02x}0080", "2f00140201000000", "2f00160000000000",
        "2300160110004060", "2300160220007a60", "2f00160002000000", f"23001401{r & 0xFF:02x}{r >> 8:02x}0000",
        f"23001801{t & 0xFF:02x}{t >> 8:02x}0080", "2f00180201000000", "2f001a0000000000",
        "23001a0110004160", "23001a0220006460", "2f001a0002000000", f"23001801{t & 0xFF:02x}{t >> 8:02x}0000",
        "2b1710000a000000", "23161001d0077f00", "2b07600003000000", "2b5a600002000000",
    ]
    return [(0x600 + n, bytes.fromhex(h)) for h in hx]


def test_boot_transcript_exact(cell2):
    g = group(cell2, [1, 2])
    g.open()
    sent = [f for f in cell2.recorded() if f[0] in MASTER_IDS]
    expected = [(0x000, bytes([0x82, 1])), (0x000, bytes([0x82, 2]))] + boot_requests(1) + boot_requests(2) \
        + [(0x000, bytes([0x01, 1])), (0x000, bytes([0x01, 2]))]
    assert sent == expected
    assert isinstance(g, ServoGroup)
    g.close()
    g.close()  # idempotent


def test_cycle_transcript_six_drives_and_ramp_following():
    cell = VirtualCell(range(1, 7))
    try:
        g = group(cell, range(1, 7), heartbeat_ms=1000)
        g.open()
        g.enable(timeout_s=3.0)
        assert (g.fb.state == DriveState.OPERATION_ENABLED).all()
        cell.recorded()
        cmd = AxisCommand.zeros(6)
        cmd.pos_cmd_rad[:] = [0.001, -0.002, 0.5, -1.0, 2.0, 0.0]
        cmd.controlword[:] = [0x0F, 0x0F, 0x0F, 0x0F, 0x0F, 0x10F]
        g.write(cmd)
        g.sync()
        time.sleep(0.05)
        sent = [f for f in cell.recorded() if f[0] in MASTER_IDS]
        assert sent == [
            (0x201, bytes.fromhex("0f0001000000")), (0x202, bytes.fromhex("0f00feffffff")),
            (0x203, bytes.fromhex("0f00f4010000")), (0x204, bytes.fromhex("0f0018fcffff")),
            (0x205, bytes.fromhex("0f00d0070000")), (0x206, bytes.fromhex("0f0100000000")),
            (0x080, b""),
        ]
        # 50 cycles of a ramp: feedback follows with the second-order lag plus one cycle.
        v = 0.4  # rad/s
        for k in range(50):
            g.read()
            cmd.pos_cmd_rad[:] = v * 0.005 * k
            cmd.controlword[:] = 0x0F
            g.write(cmd)
            g.sync()
            time.sleep(0.005)
        time.sleep(0.1)
        fb = g.read()
        assert np.all(fb.age_cycles <= 1)
        assert np.allclose(fb.pos_fb_rad, v * 0.005 * 49, atol=0.02)
        g.quick_stop()
        for _ in range(5):
            g.sync()
            time.sleep(0.01)
        time.sleep(0.05)
        fb = g.read()
        assert all(DriveState(s) in (DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED)
                   for s in fb.state)
        g.close()
    finally:
        cell.close()


def test_enable_names_stuck_drive_and_fault_reset(cell2):
    g = group(cell2, [1, 2])
    g.open()
    with cell2._lock:
        cell2.drives.drives[2].inject_fault(0x2310, persistent=True, now_s=time.monotonic())
    with pytest.raises(DriverError, match=r"drive node 2 \(node2\) stuck in FAULT.*last EMCY 0x2310"):
        g.enable(timeout_s=0.3)
    with pytest.raises(DriverError, match="write refused"):
        g.write(AxisCommand.zeros(2))
    with cell2._lock:
        cell2.drives.drives[2].clear_fault_injection()
    g.fault_reset(timeout_s=1.0)
    g.enable(timeout_s=2.0)
    assert (g.fb.state == DriveState.OPERATION_ENABLED).all()
    g.close()


def test_open_error_names_node_without_drive(cell2):
    g = group(cell2, [1, 3], bootup_timeout_s=0.2)
    with pytest.raises(DriverError, match="drive node 3 sent no boot-up"):
        g.open()
    g.close()


def test_bus_load_figures_and_refusal():
    assert drive_cycle_time_s(1_000_000) == pytest.approx(230e-6)
    assert drive_cycle_time_s(1_000_000) / 0.005 == pytest.approx(0.046)
    assert bus_load_fraction(6, 0.005, 1_000_000) == pytest.approx(1435e-6 / 0.005)
    assert bus_load_fraction(6, 0.005, 1_000_000) == pytest.approx(0.287)
    assert check_bus_load("can0", 6, 0.005, 1_000_000) == pytest.approx(0.287)
    msg = r"bus can7: estimated load 83\.9 % \(18 drives.*above limit 60\.0 %"
    with pytest.raises(ConfigError, match=msg):
        check_bus_load("can7", 18, 0.005, 1_000_000)
    with pytest.raises(ConfigError, match="bus can9"):
        CanopenServoGroup("can9", "virtual", range(1, 19), [1.0] * 18)


@settings(max_examples=300, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(min_value=-3, max_value=0x1FFFFFFF)
                                 | st.sampled_from([0x181, 0x182, 0x081, 0x701, 0x581, 0x080]),
                                 st.binary(max_size=12)), max_size=50))
def test_fuzz_master_ingest_never_raises(frames):
    g = CanopenServoGroup("fuzz", "virtual", [1, 2], [1000.0, 1000.0])
    for arb, data in frames:
        g.ingest(arb, data, 0.0)
    g.ingest(0x181, None, 0.0)
    total = sum(g.counters[k] for k in ("rx_frames", "rx_malformed", "rx_ignored"))
    assert total == len(frames) + 1
    good = [d for a, d in frames if a == 0x181 and len(d) == 6]
    if good:
        assert g.fb.age_cycles[0] == 0
        assert g.fb.pos_fb_rad[0] == pytest.approx(int.from_bytes(good[-1][2:], "little", signed=True) / 1000)


def test_master_heartbeat_every_second_cycle_even_with_early_cycles(cell2):
    """heartbeat_ms = 10 at a 5 ms cycle: the heartbeat rides every second SYNC even when the cycles come a few
    microseconds early (compared with the full 10 ms it would slip to every third: 15 ms gaps)."""
    g = group(cell2, [1, 2], heartbeat_ms=10)
    g.open()
    g.enable(timeout_s=3.0)
    t = {"now": 1000.0}
    g.clock = lambda: t["now"]
    g._last_master_hb_t = t["now"]
    cell2.recorded()
    sent_at = []
    for k in range(1, 41):
        t["now"] = 1000.0 + k * 0.005 - 2e-6  # each cycle 2 us early
        g.sync()
        time.sleep(0.001)
        if any(f[0] == 0x77F for f in cell2.recorded()):
            sent_at.append(k)
    assert np.diff(sent_at).max() == 2 and len(sent_at) >= 19
    g.close()
