"""CiA 402 drive emulator: state machine, SYNC latching, analytic servo response, watchdogs, EMCY, faults."""

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from weldctl.drivers.cia402 import DriveState
from weldctl.sim.drive import CiA402Drive, DriveBus, DriveConfig, servo_step

NID = 1
S = DriveState


class Rig:
    """A drive on a virtual clock; frames exchanged by hand."""

    def __init__(self, **cfg):
        self.d = CiA402Drive(NID, DriveConfig(**cfg))
        self.t = 0.0
        self.sent = []
        self.step(0.0)

    def step(self, dt=0.0):
        self.t += dt
        out = self.d.step(self.t)
        self.sent.extend(out)
        return out

    def frame(self, arb, data):
        self.d.on_frame(arb, bytes(data), self.t)
        return self.step()

    def sdo_write(self, index, sub, fmt, value):
        n = struct.calcsize("<" + fmt)
        cmd = 0x23 | (4 - n) << 2
        out = self.frame(0x600 + NID, bytes([cmd, index & 0xFF, index >> 8, sub])
                         + struct.pack("<" + fmt, value).ljust(4, b"\0"))
        return out[-1]

    def start(self):
        self.frame(0x000, [0x01, NID])

    def cycle(self, cw, target, dt=0.005):
        self.frame(0x200 + NID, struct.pack("<Hi", cw, target))
        out = self.frame(0x080, b"")
        self.step(dt)
        return out

    def emcy_codes(self):
        return [struct.unpack("<H", d[:2])[0] for a, d in self.sent if a == 0x080 + NID]


def enabled_rig(**cfg):
    r = Rig(**cfg)
    r.sdo_write(0x6060, 0, "b", 8)
    r.start()
    for cw in (0x06, 0x07, 0x0F, 0x0F):
        r.cycle(cw, 0)
    assert r.d.state is S.OPERATION_ENABLED
    return r


def test_boot_up_sdo_and_abort_codes():
    r = Rig()
    assert r.sent[0] == (0x701, b"\x00")
    assert r.d.state is S.SWITCH_ON_DISABLED
    assert r.sdo_write(0x6060, 0, "b", 8) == (0x581, bytes.fromhex("6060600000000000"))
    out = r.frame(0x601, bytes.fromhex("4041600000000000"))
    assert out == [(0x581, bytes.fromhex("4b41600060020000"))]  # 0x0260: switch on disabled + remote
    assert r.frame(0x601, bytes.fromhex("4000200000000000")) == [(0x581, bytes.fromhex("8000200000000206"))]
    assert r.frame(0x601, bytes.fromhex("4060600700000000")) == [(0x581, bytes.fromhex("8060600711000906"))]
    assert r.sdo_write(0x6041, 0, "H", 1) == (0x581, bytes.fromhex("8041600002000106"))
    assert r.sdo_write(0x6060, 0, "b", 3) == (0x581, bytes.fromhex("8060600030000906"))
    # A valid PDO's mapping cannot change (CiA 301): abort 0x08000022.
    assert r.sdo_write(0x1600, 1, "I", 0x60400010) == (0x581, bytes.fromhex("8000160122000008"))


def test_full_state_machine_via_sdo_controlword():
    r = Rig()
    path = [
        (0x06, S.READY_TO_SWITCH_ON), (0x07, S.SWITCHED_ON), (0x0F, S.OPERATION_ENABLED),
        (0x07, S.SWITCHED_ON), (0x06, S.READY_TO_SWITCH_ON), (0x00, S.SWITCH_ON_DISABLED),
        (0x06, S.READY_TO_SWITCH_ON), (0x0F, S.OPERATION_ENABLED),  # transitions 3 + 4
        (0x07, S.SWITCHED_ON), (0x0F, S.OPERATION_ENABLED),
        (0x06, S.READY_TO_SWITCH_ON), (0x07, S.SWITCHED_ON), (0x00, S.SWITCH_ON_DISABLED),
        (0x06, S.READY_TO_SWITCH_ON), (0x07, S.SWITCHED_ON), (0x0F, S.OPERATION_ENABLED),
        (0x00, S.SWITCH_ON_DISABLED), (0x06, S.READY_TO_SWITCH_ON), (0x02, S.SWITCH_ON_DISABLED),
    ]
    for cw, expected in path:
        r.sdo_write(0x6040, 0, "H", cw)
        r.step(0.001)
        assert r.d.state is expected, (hex(cw), r.d.state)


def test_quick_stop_ramp_then_disable_option_2():
    r = enabled_rig(quick_stop_decel_counts_s2=1_000_000)
    for k in range(40):  # move at 20000 counts/s
        r.cycle(0x0F, 100 * k)
    v0 = r.d.vel_counts_s
    assert v0 > 15_000
    r.cycle(0x02, 4000)
    assert r.d.state is S.QUICK_STOP_ACTIVE
    t0 = r.t
    while r.d.state is S.QUICK_STOP_ACTIVE and r.t - t0 < 1.0:
        r.step(0.001)
    assert r.d.state is S.SWITCH_ON_DISABLED
    assert abs((r.t - t0) - v0 / 1_000_000) < 0.01  # ramp time = v0 / decel
    assert r.d.vel_counts_s == 0.0


def test_quick_stop_option_6_stays_and_transition_16():
    r = enabled_rig()
    r.sdo_write(0x605A, 0, "h", 6)
    r.cycle(0x02, 0)
    for _ in range(20):
        r.cycle(0x02, 0)
    assert r.d.state is S.QUICK_STOP_ACTIVE
    r.cycle(0x0F, 0)
    r.cycle(0x0F, 0)
    assert r.d.state is S.OPERATION_ENABLED
    r.cycle(0x02, 0)
    r.cycle(0x00, 0)
    r.cycle(0x00, 0)
    assert r.d.state is S.SWITCH_ON_DISABLED  # transition 12 by disable voltage


def test_fault_reaction_fault_and_reset_edge_with_emcy():
    r = enabled_rig()
    r.d.inject_fault(0x2310)
    r.step(0.05)
    assert r.d.state is S.FAULT
    assert r.emcy_codes()[-1] == 0x2310
    emcy = [d for a, d in r.sent if a == 0x081][-1]
    assert emcy == bytes.fromhex("1023") + bytes([0x01]) + bytes(5)
    r.cycle(0x80, 0)
    r.cycle(0x80, 0)
    assert r.d.state is S.SWITCH_ON_DISABLED  # edge 0 -> 0x80
    assert r.emcy_codes()[-1] == 0x0000
    r.d.inject_fault(0x5530, persistent=True)
    r.step(0.05)
    for cw in (0x00, 0x80, 0x00, 0x80):
        r.cycle(cw, 0)
    assert r.d.state is S.FAULT
    r.d.clear_fault_injection()
    r.cycle(0x80, 0)  # held high: no edge
    r.cycle(0x80, 0)
    assert r.d.state is S.FAULT
    r.cycle(0x00, 0)
    r.cycle(0x80, 0)
    r.cycle(0x80, 0)
    assert r.d.state is S.SWITCH_ON_DISABLED


def test_csp_target_latched_only_on_sync():
    r = enabled_rig()
    r.frame(0x201, struct.pack("<Hi", 0x0F, 5000))
    r.step(0.02)
    assert r.d.target_counts == 0.0 and abs(r.d.pos_counts) < 1e-9
    r.frame(0x080, b"")
    assert r.d.target_counts == 5000.0
    # The TPDO answering that SYNC carries the position sampled at the SYNC, before the new target.
    tpdo = [d for a, d in r.sent if a == 0x181][-1]
    assert struct.unpack("<Hi", tpdo)[1] == 0


def _step_target(r, target):
    r.frame(0x201, struct.pack("<Hi", 0x0F, target))
    r.frame(0x080, b"")


def test_servo_critically_damped_step_matches_analytic():
    r = enabled_rig(servo_bandwidth_hz=30.0, damping=1.0, following_error_window_counts=0xFFFFFFFF)
    X = 100_000
    _step_target(r, X)
    t0 = r.t
    wn = 2 * math.pi * 30.0
    for dt in (0.0007, 0.0031, 0.005, 0.0002, 0.011, 0.004):
        r.step(dt)
        tau = r.t - t0
        expected = X * (1 - (1 + wn * tau) * math.exp(-wn * tau))
        assert abs(r.d.pos_counts - expected) < 1e-6 * X


def test_servo_underdamped_and_overdamped_match_analytic():
    for zeta in (0.3, 2.0):
        wn = 2 * math.pi * 20.0
        r = enabled_rig(servo_bandwidth_hz=20.0, damping=zeta, following_error_window_counts=0xFFFFFFFF)
        X = 10_000
        _step_target(r, X)
        t0 = r.t
        for _ in range(12):
            r.step(0.0043)
            tau = r.t - t0
            if zeta < 1:
                wd = wn * math.sqrt(1 - zeta**2)
                e = math.exp(-zeta * wn * tau) * (math.cos(wd * tau) + zeta * wn / wd * math.sin(wd * tau))
            else:
                s = wn * math.sqrt(zeta**2 - 1)
                r1, r2 = -zeta * wn + s, -zeta * wn - s
                e = (r2 * math.exp(r1 * tau) - r1 * math.exp(r2 * tau)) / (r2 - r1)
            assert abs(r.d.pos_counts - X * (1 - e)) < 1e-6 * X


def test_servo_step_composes_exactly():
    e, v = servo_step(1.0, 0.0, 0.01, 100.0, 0.7)
    e1, v1 = servo_step(1.0, 0.0, 0.004, 100.0, 0.7)
    e2, v2 = servo_step(e1, v1, 0.006, 100.0, 0.7)
    assert abs(e - e2) < 1e-12 and abs(v - v2) < 1e-9


def test_following_error_fault_with_emcy_8611():
    r = enabled_rig(following_error_window_counts=1000, following_error_timeout_ms=10)
    _step_target(r, 50_000)
    r.step(0.004)
    assert r.d.state is S.OPERATION_ENABLED  # error above window, not yet for 10 ms
    for _ in range(20):
        r.step(0.001)
    assert r.d.state in (S.FAULT, S.FAULT_REACTION_ACTIVE)
    assert 0x8611 in r.emcy_codes()
    assert r.d.statusword & (1 << 13)


def _watchdog_rig(**config):
    r = enabled_rig(**config)
    r.sdo_write(0x1006, 0, "I", 5000)
    r.sdo_write(0x1016, 1, "I", (0x7F << 16) | 30)
    r.sdo_write(0x6007, 0, "h", 3)
    for k in range(20):  # healthy: SYNC every 5 ms, master heartbeat every 10 ms
        if k % 2 == 0:
            r.frame(0x77F, [0x05])
        r.cycle(0x0F, 0)
    assert r.d.state is S.OPERATION_ENABLED
    return r


def test_quick_stop_within_50ms_of_losing_sync_and_heartbeat():
    r = _watchdog_rig()
    t_loss = r.t
    while r.d.state is S.OPERATION_ENABLED and r.t - t_loss < 0.2:
        r.step(0.001)
    assert r.d.state in (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED)
    assert r.t - t_loss <= 0.050
    r.step(0.05)
    assert 0x8130 in r.emcy_codes()  # heartbeat loss
    assert 0x8100 in r.emcy_codes()  # SYNC loss


def test_heartbeat_loss_alone_quick_stops():
    r = _watchdog_rig()
    t_last_beat = r.t - 0.010  # the rig's last heartbeat went two 5 ms cycles ago
    while r.d.state is S.OPERATION_ENABLED and r.t - t_last_beat < 0.2:
        r.cycle(0x0F, 0, dt=0.001)  # SYNC keeps coming, heartbeat does not
    assert r.d.state is S.QUICK_STOP_ACTIVE
    assert 0.030 <= r.t - t_last_beat <= 0.0315  # consumer time 30 ms, checked every 1 ms
    assert r.emcy_codes()[-1] == 0x8130


def test_heartbeat_consumer_floor_of_the_simulated_cell():
    """sim-cell's drives wait at least heartbeat_consumer_min_ms (45) although the master configured 30 ms."""
    r = _watchdog_rig(heartbeat_consumer_min_ms=45)
    t_last_beat = r.t - 0.010
    while r.d.state is S.OPERATION_ENABLED and r.t - t_last_beat < 0.2:
        r.cycle(0x0F, 0, dt=0.001)
    assert r.d.state is S.QUICK_STOP_ACTIVE
    assert 0.045 <= r.t - t_last_beat <= 0.0465
    assert r.emcy_codes()[-1] == 0x8130


def test_watchdog_floor_for_demos_on_shared_machines():
    """With both floors at 100 ms a master gone silent is noticed after 100 ms, not after 15 / 30 ms."""
    r = _watchdog_rig(heartbeat_consumer_min_ms=100, sync_timeout_min_ms=100.0)
    t_loss = r.t
    while r.d.state is S.OPERATION_ENABLED and r.t - t_loss < 0.5:
        r.step(0.001)
    assert r.d.state in (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED)
    # The rig's last heartbeat went 10 ms before its last SYNC: the heartbeat floor trips first, at 90 ms.
    assert 0.090 <= r.t - t_loss <= 0.0915
    assert r.emcy_codes()[-1] == 0x8130
    r.step(0.02)
    assert r.emcy_codes()[-1] == 0x8100  # then the SYNC floor, at 100 ms


def test_injections_frozen_tpdo_emcy_and_frame_loss():
    r = enabled_rig()
    r.d.freeze_tpdo("silent")
    assert not [f for f in r.cycle(0x0F, 100) if f[0] == 0x181]
    r.d.freeze_tpdo("stale")
    first = [d for a, d in r.cycle(0x0F, 2000) if a == 0x181]
    later = [d for a, d in r.cycle(0x0F, 3000) if a == 0x181]
    assert first and first == later
    r.d.freeze_tpdo(None)
    r.cycle(0x0F, 3000)
    fresh = [d for a, d in r.cycle(0x0F, 3000) if a == 0x181]
    assert fresh != later
    r.d.inject_emcy(0xFF01, 0x80, b"ab")
    assert r.step()[-1] == (0x081, bytes.fromhex("01ff80") + b"ab\0\0\0")
    assert r.d.state is S.OPERATION_ENABLED
    r.d.set_frame_loss(0.5)
    for _ in range(200):
        r.cycle(0x0F, 3000)
    lost = r.d.counters["rx_lost"] + r.d.counters["tx_lost"]
    assert 100 < lost < 500


def test_nmt_stop_applies_abort_option_and_reset_comm_boots():
    r = enabled_rig()
    r.frame(0x000, [0x02, NID])
    assert r.d.state is S.QUICK_STOP_ACTIVE
    out = r.frame(0x000, [0x82, 0])
    assert (0x701, b"\x00") in out
    r.sdo_write(0x1017, 0, "H", 10)
    beats = [f for _ in range(50) for f in r.step(0.001) if f[0] == 0x701]
    assert len(beats) == 5 and beats[0] == (0x701, bytes([0x7F]))


def test_drive_bus_routes_to_nodes_and_drives_see_each_other():
    bus = DriveBus.with_nodes(range(1, 4))
    bus.step(0.0)
    bus.on_frame(0x000, bytes([0x01, 0]), 0.001)
    bus.on_frame(0x080, b"", 0.001)
    out = bus.step(0.001)
    assert sorted(a for a, _ in out) == [0x181, 0x182, 0x183]
    bus.drives[2].od_write(0x1016, 1, (3 << 16) | 20, 0.001)
    bus.drives[3].od_write(0x1017, 0, 5, 0.001)
    bus.step(0.002)
    assert bus.drives[2]._hb_armed  # node 2 consumed node 3's heartbeat through the bus
    bus.on_frame(0x1234567, b"\x01", 0.003, is_extended=True)
    assert bus.rx_ignored == 1


@settings(max_examples=400, deadline=None)
@given(frames=st.lists(st.tuples(st.integers(min_value=-5, max_value=0x1FFFFFFF) | st.sampled_from(
    [0x000, 0x080, 0x201, 0x601, 0x701, 0x77F, 0x301]), st.binary(max_size=12)), max_size=40),
    operational=st.booleans())
def test_fuzz_drive_frames_never_raise(frames, operational):
    r = enabled_rig() if operational else Rig()
    for arb, data in frames:
        r.d.on_frame(arb, data, r.t)
        r.step(0.0005)
    r.d.on_frame(0x601, None, r.t)
    r.d.on_frame("x", b"", r.t)
    counted = sum(r.d.counters[k] for k in ("rx_frames", "rx_ignored", "rx_malformed"))
    assert counted >= len(frames)


class _FullDeliveryBus:
    """Reference for DriveBus: every frame through every drive's on_frame, in order (no routing table)."""

    def __init__(self, drives):
        self.drives = {d.node_id: d for d in drives}

    def on_frame(self, arb, data, now):
        for d in self.drives.values():
            d.on_frame(arb, data, now)

    def step(self, now):
        out = []
        for d in self.drives.values():
            frames = d.step(now)
            for arb, data in frames:
                for other in self.drives.values():
                    if other is not d:
                        other.on_frame(arb, data, now)
            out.extend(frames)
        return out


def _bus_snapshot(bus):
    return [(n, d.state, d.nmt_state, d.statusword, d.pos_counts, d.vel_counts_s, d.target_counts,
             dict(d.counters), list(d.emcy_log)) for n, d in bus.drives.items()]


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(min_value=0, max_value=2**31 - 1), bandwidth=st.sampled_from([0.0, 30.0]))
def test_drive_bus_routing_matches_full_delivery(seed, bandwidth):
    """Routed delivery (each frame only to the drives that listen to its id) gives the same frames, states,
    positions and counters as handing every frame to every drive, over seeded random traffic that walks
    the state machine, remaps a COB-ID, injects faults and frame loss and stalls the host; each batch of
    frames is followed by step() at its time, as every host of DriveBus does."""
    import random

    rng = random.Random(seed)
    cfg = dict(servo_bandwidth_hz=bandwidth, following_error_window_counts=20000, seed=seed % 1000)
    routed = DriveBus([CiA402Drive(n, DriveConfig(**cfg)) for n in (1, 2, 3)])
    full = _FullDeliveryBus([CiA402Drive(n, DriveConfig(**cfg)) for n in (1, 2, 3)])

    def sdo(nid, index, sub, fmt, value):
        n = struct.calcsize("<" + fmt)
        return 0x600 + nid, bytes([0x23 | (4 - n) << 2, index & 0xFF, index >> 8, sub]) \
            + struct.pack("<" + fmt, value).ljust(4, b"\0")

    t = 0.0
    setup = []
    for nid in (1, 2, 3):
        setup += [sdo(nid, 0x6060, 0, "b", 8), sdo(nid, 0x1006, 0, "I", 5000), sdo(nid, 0x1017, 0, "H", 10),
                  sdo(nid, 0x1016, 1, "I", (0x7F << 16) | 30)]
    setup += [sdo(2, 0x1016, 1, "I", (3 << 16) | 40), (0x000, bytes([0x01, 0]))]
    batches = [setup]
    for k in range(150):
        cw = rng.choice([0x06, 0x07, 0x0F, 0x0F, 0x0F, 0x0F, 0x02, 0x00, 0x80])
        batch = [(0x200 + n, struct.pack("<Hi", cw, rng.randint(-3000, 3000))) for n in (1, 2, 3)]
        batch.append((0x080, b""))
        if k % 2 == 0:
            batch.append((0x77F, b"\x05"))
        r = rng.random()
        if r < 0.05:
            batch.append((0x183, b"\x01\x02"))  # another node's TPDO id from outside
        elif r < 0.08:
            batch.append((0x202, b"\x01"))  # a short RPDO
        elif r < 0.10:
            batch.append((0x000, bytes([rng.choice([0x01, 0x02, 0x80, 0x82]), rng.choice([0, 1, 2, 3])])))
        elif r < 0.12:  # move RPDO1 of node 3 to another COB-ID (invalid first, as CiA 301 requires)
            batch += [sdo(3, 0x1400, 1, "I", 0x80000203), sdo(3, 0x1400, 1, "I", 0x80000333 & 0x7FF)]
        rng.shuffle(batch) if rng.random() < 0.1 else None
        batches.append(batch)
    for k, batch in enumerate(batches):
        t += 0.005 if k % 37 else 0.2  # now and then a stall beyond every watchdog
        if k == 60:
            for b in (routed, full):
                b.drives[2].set_frame_loss(0.3)
                b.drives[1].inject_fault(0x2310, False, t)
        if k == 90:
            for b in (routed, full):
                b.drives[2].set_frame_loss(0.0)
        for arb, data in batch:
            routed.on_frame(arb, data, t)
            full.on_frame(arb, data, t)
        assert routed.step(t) == full.step(t)
        for j in (1, 2, 3):
            assert routed.step(t + 0.001 * j) == full.step(t + 0.001 * j)
        for n in (1, 2, 3):
            for b in (routed, full):
                d = b.drives[n]
                d.pos_counts += 7.0 * (n - 2)  # the host writes positions between steps (sim-cell's plant)
    assert _bus_snapshot(routed) == _bus_snapshot(full)


def test_drive_bus_routes_by_current_cob_ids():
    bus = DriveBus.with_nodes((1, 2))
    bus.step(0.0)
    d = bus.drives[1]
    assert d.listens_to(0x201) and not d.listens_to(0x202) and not d.listens_to(0x181)
    assert d.od_write(0x1400, 1, 0x80000201) == 0 and not d.listens_to(0x201)
    assert d.od_write(0x1400, 1, 0x301) == 0 and d.listens_to(0x301)
    d.od_write(0x6060, 0, 8)
    bus.on_frame(0x000, bytes([0x01, 1]), 0.001)
    bus.on_frame(0x301, struct.pack("<Hi", 0x06, 0), 0.001)
    bus.on_frame(0x080, b"", 0.001)
    bus.step(0.001)
    assert d.od_read(0x6040) == 0x06  # the RPDO on its new COB-ID reached the drive through the table
    ignored = bus.drives[2].counters["rx_ignored"]
    bus.on_frame(0x301, struct.pack("<Hi", 0x06, 0), 0.002)
    assert bus.drives[2].counters["rx_ignored"] == ignored + 1  # counted by the drive that does not listen


def test_backlog_note_keeps_sync_watchdog_quiet_after_a_host_stall():
    """A host loop that stalled hands the queued [RPDO, SYNC] over at one late time: noting the batch's SYNC
    first (note_arrivals) keeps the SYNC watchdog quiet; without it the RPDO ahead of it trips the watchdog."""
    outcomes = []
    for note in (True, False):
        r = enabled_rig()  # SYNC watchdog at 3 x 5 ms after the rig's cycles
        r.d.od_write(0x1006, 0, 5000)
        r.cycle(0x0F, 0)
        t = r.t + 0.050  # 50 ms without a poll: beyond the 15 ms SYNC timeout
        bus = DriveBus([r.d])
        if note:
            bus.note_arrivals([0x201, 0x080], t)
        bus.on_frame(0x201, struct.pack("<Hi", 0x0F, 0), t)
        bus.on_frame(0x080, b"", t)
        bus.step(t)
        outcomes.append((r.d.state, 0x8100 in [c for _, c in r.d.emcy_log]))
    assert outcomes[0] == (S.OPERATION_ENABLED, False)
    assert outcomes[1][1] and outcomes[1][0] is not S.OPERATION_ENABLED


def _cell_setpoints(stall, seed):
    """The sim-cell's CSP interpolation setpoint of one axis at every 1 ms tick over 16 cycles of random
    targets, the frames of cycles stall[0]..stall[1]-1 handed over only after the stall, each at its own
    SYNC instant (as SocketcandServer times a backlog), and the stalled ticks then caught up in 5-tick chunks
    (as SimCell does). Returns {tick time: setpoint}."""
    import random
    import types

    import numpy as np

    from weldctl.sim.cell import SimCell, _Axis

    rng = random.Random(seed)
    r = enabled_rig()
    ax = _Axis(0, r.d, 1.0, "can0", r.d.pos_counts)
    cell = types.SimpleNamespace(axes=[ax], _q_cmd=np.zeros(1))
    period, tick = 0.005, 0.001
    t0 = r.t + period
    sync_t = [t0 + i * period + rng.uniform(0.0, 0.0004) for i in range(16)]  # SYNC jitter below a tick
    targets = [rng.randint(-4000, 4000) for _ in sync_t]
    ticks = [t0 + k * tick for k in range(1, 16 * 5 + 1)]
    stall_end = sync_t[stall[1] - 1] + 0.0015 if stall else -1.0
    out, given, chunk = {}, 0, []

    def hand_over(until):
        nonlocal given
        while given < len(sync_t) and sync_t[given] <= until:
            r.t = sync_t[given]
            r.frame(0x201, struct.pack("<Hi", 0x0F, targets[given]))
            r.frame(0x080, b"")
            given += 1

    for t in ticks:
        if stall and stall_end > t >= sync_t[stall[0]]:
            chunk.append(t)  # the host is stalled: frames wait in the socket, ticks are owed
            continue
        if chunk:
            hand_over(t)
            for k in range(4, len(chunk), 5):  # the owed ticks, in chunks of 5: the chunk's end is evaluated
                out[chunk[k]] = SimCell._commands(cell, chunk[k])[0]
            chunk = []
        hand_over(t)
        out[t] = SimCell._commands(cell, t)[0]
    return out


def test_a_backlog_of_sync_latches_is_caught_up_as_the_drive_interpolated_them():
    """After a stall of the host, the drives' CSP latches are replayed at their own instants: every setpoint
    the catch-up evaluates equals the one an on-time host had at that instant (taking only the newest latch
    reached it four cycles' motion within one interpolation period)."""
    for seed in range(20):
        for stall in ((3, 7), (5, 6), (2, 12)):
            on_time = _cell_setpoints(None, seed)
            late = _cell_setpoints(stall, seed)
            assert late.keys() < on_time.keys()  # the stalled ticks between chunk ends were never evaluated
            worst = max(abs(late[t] - on_time[t]) for t in late)
            assert worst < 1e-6, (seed, stall, worst)


def _stalled_host_faults(extrapolation_max_s):
    """A drive whose plant is the host's (servo 0 Hz), last fed moving at 10 000 counts/s, then handed a
    backlog's frames at their own instants over 100 ms with no feedback in between (the host stood still)."""
    r = enabled_rig(servo_bandwidth_hz=0.0, following_error_window_counts=300,
                    extrapolation_max_s=extrapolation_max_s)
    d = r.d
    d.pos_counts, d.vel_counts_s, d.demand_counts = 0.0, 10_000.0, 0.0
    d.extrapolation_left_s = extrapolation_max_s  # the host's feedback re-arms it
    for _ in range(20):  # a SYNC every 5 ms, as SocketcandServer times a backlog
        r.t += 0.005
        r.frame(0x080, b"")
    return S(d.state), d.pos_counts, r.emcy_codes()


def test_a_drive_fed_by_a_host_extrapolates_only_briefly_past_its_feedback():
    """Capped (as sim-cell runs its drives) the drive holds 2 ms past the host's last feedback and its following
    error stays what the plant's is; uncapped it runs ahead at the last velocity (1000 counts in 100 ms against
    a 300-count window) and faults with EMCY 0x8611 (once seen in a demo after a 100 ms stall of sim-cell)."""
    state, pos, emcy = _stalled_host_faults(0.002)
    assert state is S.OPERATION_ENABLED and pos == pytest.approx(20.0) and 0x8611 not in emcy
    state, pos, emcy = _stalled_host_faults(math.inf)
    assert state is not S.OPERATION_ENABLED and 0x8611 in emcy
