"""socketcand server against independent peers in this process over real TCP on 127.0.0.1, with the server
in ANOTHER process (`python -m weldctl.sim.socketcand`): python-can's client, canopen's BaseNode402, and
weldctl's own CanopenServoGroup."""

import re
import select
import socket
import struct
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from weldctl.drivers.base import AxisCommand
from weldctl.drivers.canopen import CanopenServoGroup
from weldctl.sim.drive import DriveBus
from weldctl.sim.socketcand import SocketcandServer, format_frame, parse_nodes, parse_send


def test_format_and_parse_match_socketcand():
    frame = format_frame(0x181, bytes([0x37, 0x02, 0, 0, 0x10, 0xFF]), 12.5)
    assert frame == b"< frame 181 12.500000 3702000010FF >"
    assert format_frame(0x080, b"", 3.0) == b"< frame 080 3.000000  >"  # as state_raw.c prints it
    assert format_frame(0x1ABCDEF, b"\x01", 1.0, True) == b"< frame 01ABCDEF 1.000000 01 >"
    sdo = bytes.fromhex("4041600000000000")
    assert parse_send("send 601 8 40 41 60 0 0 0 0 0".split()) == (0x601, sdo, False)
    assert parse_send("send 080 0".split()) == (0x80, b"", False)
    assert parse_send("send 1AAAAAAA 2 1 F1".split()) == (0x1AAAAAAA, b"\x01\xf1", True)
    assert parse_send("send 601 3 1 2".split()) is None
    assert parse_send("send zz 0".split()) is None
    assert parse_send("send 801 0".split()) is None
    assert parse_nodes("1-3,6") == [1, 2, 3, 6]
    # python-can's own parser accepts what we send, including a frame without data.
    from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message as conv
    m = conv(format_frame(0x080, b"", 3.0).decode())
    assert m.arbitration_id == 0x80 and m.dlc == 0 and not m.is_extended_id


@pytest.fixture(scope="module")
def server():
    p = subprocess.Popen([sys.executable, "-m", "weldctl.sim.socketcand", "--port", "0", "--channels",
                          "can0,can1,can2,can3", "--nodes", "1-6", "--sync-timeout-factor", "100"],
                         stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line.startswith("listening 127.0.0.1:"), line
    port = int(line.split()[1].rsplit(":", 1)[1])
    yield port
    p.terminate()
    assert p.wait(timeout=10) == 0


def _decode(sw):
    for name, mask, value in (("FAULT", 0x4F, 0x08), ("SOD", 0x4F, 0x40), ("RTSO", 0x6F, 0x21),
                              ("SO", 0x6F, 0x23), ("OE", 0x6F, 0x27), ("QSA", 0x6F, 0x07)):
        if sw & mask == value:
            return name
    return "?"


def _recv_until(bus, pred, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.05)
        if m is not None and pred(m):
            return m
    raise AssertionError("expected frame did not arrive")


def test_python_can_client_walks_drive_by_raw_frames(server):
    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=server, channel="can1")
    try:
        def sdo(data):
            bus.send(can.Message(arbitration_id=0x603, data=bytes.fromhex(data), is_extended_id=False))
            return bytes(_recv_until(bus, lambda m: m.arbitration_id == 0x583).data)

        assert sdo("2f60600008000000") == bytes.fromhex("6060600000000000")
        assert sdo("4061600000000000")[:5] == bytes.fromhex("4f61600008")
        assert sdo("4000200000000000") == bytes.fromhex("8000200000000206")  # abort: no object
        bus.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 3]), is_extended_id=False))
        states = []

        def cycle(cw, target):
            rpdo = struct.pack("<Hi", cw, target)
            bus.send(can.Message(arbitration_id=0x203, data=rpdo, is_extended_id=False))
            bus.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
            m = _recv_until(bus, lambda m: m.arbitration_id == 0x183)
            sw, pos = struct.unpack("<Hi", m.data)
            states.append(_decode(sw))
            return pos

        for cw in (0x00, 0x06, 0x06, 0x07, 0x07, 0x0F, 0x0F, 0x0F):
            cycle(cw, 0)
        assert states[0] == "SOD" and "RTSO" in states and "SO" in states and states[-1] == "OE"
        pos = 0
        for k in range(60):  # ramp to 3000 counts, then hold
            pos = cycle(0x0F, min(100 * k, 3000))
            time.sleep(0.002)
        assert abs(pos - 3000) < 150
    finally:
        bus.shutdown()


def test_clients_on_one_channel_see_each_other(server):
    a = can.Bus(interface="socketcand", host="127.0.0.1", port=server, channel="can2")
    b = can.Bus(interface="socketcand", host="127.0.0.1", port=server, channel="can2")
    try:
        time.sleep(0.1)
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        m = _recv_until(b, lambda m: m.arbitration_id == 0x123)
        assert bytes(m.data) == b"\x01\x02"
        b.send(can.Message(arbitration_id=0x1ABCDE0, data=b"", is_extended_id=True))
        m = _recv_until(a, lambda m: m.arbitration_id == 0x1ABCDE0)
        assert m.is_extended_id
        echoed = []
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            m = a.recv(0.05)
            if m is not None:
                echoed.append(m.arbitration_id)
        assert 0x123 not in echoed  # no echo of a client's own frame (CAN_RAW default)
    finally:
        a.shutdown()
        b.shutdown()


def test_garbage_does_not_hurt_server(server):
    with socket.create_connection(("127.0.0.1", server)) as s:
        assert s.recv(64) == b"< hi >"
        s.sendall(b"< open nope >")
        assert s.recv(64).startswith(b"< error")
    with socket.create_connection(("127.0.0.1", server)) as s:
        s.recv(64)
        s.sendall(b"< open can3 >")
        assert s.recv(64) == b"< ok >"
        s.sendall(b"< rawmode >")
        assert s.recv(64) == b"< ok >"
        s.sendall(b"junk< send 601 9 1 >< send >< \xff\xfe >< bogus >< echo >")
        time.sleep(0.2)
        data = s.recv(4096)
        assert b"< error unknown command >" in data and b"< echo >" in data


def test_canopen_basenode402_peer(server):
    import canopen
    from canopen.objectdictionary import datatypes as dt
    from canopen.profiles.p402 import BaseNode402

    od = canopen.ObjectDictionary()

    def var(name, index, sub, t, access="rw"):
        v = canopen.objectdictionary.ODVariable(name, index, sub)
        v.data_type, v.access_type = t, access
        return v

    for comm, mapping in ((0x1400, 0x1600), (0x1800, 0x1A00)):
        rec = canopen.objectdictionary.ODRecord(f"comm {comm:04X}", comm)
        for sub, t, acc in ((0, dt.UNSIGNED8, "ro"), (1, dt.UNSIGNED32, "rw"), (2, dt.UNSIGNED8, "rw")):
            rec.add_member(var(f"c{sub}", comm, sub, t, acc))
        od.add_object(rec)
        rec = canopen.objectdictionary.ODRecord(f"map {mapping:04X}", mapping)
        for sub in range(9):
            rec.add_member(var(f"m{sub}", mapping, sub, dt.UNSIGNED8 if sub == 0 else dt.UNSIGNED32))
        od.add_object(rec)
    for name, index, t, acc in (("Controlword", 0x6040, dt.UNSIGNED16, "rw"), ("Statusword", 0x6041,
                                dt.UNSIGNED16, "ro"), ("Modes of operation", 0x6060, dt.INTEGER8, "rw"),
                                ("Modes display", 0x6061, dt.INTEGER8, "ro"), ("Target position", 0x607A,
                                dt.INTEGER32, "rw"), ("Position actual value", 0x6064, dt.INTEGER32, "ro"),
                                ("Supported drive modes", 0x6502, dt.UNSIGNED32, "ro")):
        od.add_object(var(name, index, 0, t, acc))

    network = canopen.Network()
    node = BaseNode402(5, od)
    network.add_node(node)
    network.connect(interface="socketcand", host="127.0.0.1", port=server, channel="can0")
    try:
        time.sleep(0.1)
        node.nmt.state = "PRE-OPERATIONAL"
        node.sdo[0x6060].raw = 8
        assert node.sdo[0x6061].raw == 8
        node.setup_402_state_machine(read_pdos=True)  # reads the drive's PDO config by SDO
        assert node.tpdo[1].trans_type == 1 and [v.index for v in node.tpdo[1]] == [0x6041, 0x6064]
        assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION"
        node.nmt.state = "OPERATIONAL"
        network.sync.start(0.005)  # a peer test may use canopen's periodic tasks; weldctl's master does not
        node.rpdo[1].start(0.005)
        node.tpdo[1].wait_for_reception(1.0)
        node.state = "OPERATION ENABLED"
        assert node.state == "OPERATION ENABLED"
        node.rpdo[1][0x607A].raw = 2500
        end = time.monotonic() + 2.0
        while time.monotonic() < end and abs(node.tpdo_values[0x6064] - 2500) > 5:
            time.sleep(0.02)
        assert abs(node.tpdo_values[0x6064] - 2500) <= 5
        node.state = "SWITCH ON DISABLED"
        assert node.state == "SWITCH ON DISABLED"
    finally:
        network.sync.stop()
        node.rpdo[1].stop()
        # python-can's cyclic-send threads are signalled, not joined: one mid-send would find the socket
        # closed under it (an "unhandled thread exception" warning). 0.005 s periods: 50 ms is ten of them.
        time.sleep(0.05)
        network.disconnect()


def test_own_master_end_to_end_over_socketcand(server):
    cpr = np.full(6, 2**17 / (2 * np.pi))
    g = CanopenServoGroup("can3", "socketcand", range(1, 7), cpr, host="127.0.0.1", port=server,
                          heartbeat_ms=50, heartbeat_consumer_ms=2000)
    try:
        g.open()
        g.enable(timeout_s=3.0)
        cmd = AxisCommand.zeros(6)
        v = np.array([0.2, -0.1, 0.3, 0.05, -0.25, 0.15])  # rad/s
        for k in range(50):
            g.read()
            cmd.pos_cmd_rad[:] = v * 0.005 * k
            g.write(cmd)
            g.sync()
            time.sleep(0.005)
        for _ in range(30):  # hold the last target and let the loop settle
            g.read()
            g.sync()
            time.sleep(0.005)
        time.sleep(0.05)
        fb = g.read()
        assert np.allclose(fb.pos_fb_rad, v * 0.005 * 49, atol=2e-3)
        assert (fb.state == 4).all() and fb.emcy_count.sum() == 0
        assert g.counters["rx_malformed"] == 0 and g.counters["tx_errors"] == 0
        assert g.fileno() >= 0 and select.select([g.fileno()], [], [], 0.0) is not None
    finally:
        g.close()
    assert g.fileno() == -1


def _raw_client(server, channel):
    s = socket.create_connection(("127.0.0.1", server.port))
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # one sendall, one segment (Nagle would merge them)
    s.setblocking(False)
    got = b""
    for text in (b"", f"< open {channel} >".encode(), b"< rawmode >"):
        if text:
            s.sendall(text)
        end = time.monotonic() + 1.0
        while time.monotonic() < end and not got.endswith(b">"):
            server.poll(time.monotonic(), 0.001)
            try:
                got += s.recv(4096)
            except BlockingIOError:
                pass
        got = b""
    return s


def _exchange(server, sock, chunks, settle_s=0.08):
    out = b""
    for chunk in chunks:
        sock.sendall(chunk)
        end = time.monotonic() + 0.01
        while time.monotonic() < end:
            server.poll(time.monotonic(), 0.001)
    end = time.monotonic() + settle_s  # past the raw-mode hold-off, so held frames flow too
    while time.monotonic() < end:
        server.poll(time.monotonic(), 0.001)
        try:
            out += sock.recv(65536)
        except BlockingIOError:
            pass
    return re.sub(rb"frame ([0-9A-F]+) [0-9]+\.[0-9]+ ", rb"frame \1 T ", out)


def test_elements_in_one_segment_or_one_per_segment_give_the_same_answers():
    """The server walks a read's elements by position: a cycle's worth of well-formed and malformed elements
    in ONE segment gets the same answers and counters as the same elements one per segment."""
    elements = [b"< send 000 2 1 0 >", b"< send 601 8 40 41 60 0 0 0 0 0 >", b"junk", b"< send 601 9 1 >",
                b"< send >", b"< \xff\xfe >", b"< bogus >", b"< echo >", b"< send 201 6 6 0 0 0 0 0 >",
                b"< send 080 0  >", b"< send 1FFFFFFF 1 1 >", b"< send 1c 1 1 >", b"<send 080 0 >",
                b"< send 602 8 40 0 20 0 0 0 0 0 >"]
    answers, counters = [], []
    for chunks in ([b"".join(elements)], elements):
        server = SocketcandServer({"can0": DriveBus.with_nodes((1, 2))}, port=0)
        try:
            sock = _raw_client(server, "can0")
            answers.append(_exchange(server, sock, chunks))
            counters.append(dict(server.counters))
            sock.close()
        finally:
            server.close()
    # Drive answers leave at the step after a read, command replies at once: compare them as multisets.
    assert sorted(re.findall(rb"<[^>]*>", answers[0])) == sorted(re.findall(rb"<[^>]*>", answers[1]))
    assert counters[0] == counters[1]
    assert b"< frame 581 T 4B416000" in answers[0]  # the SDO upload of 0x6041 (2 bytes) was answered
    # Malformed: the four bad elements and the junk between two elements, in one segment or alone.
    assert counters[0]["frames_in"] == 8 and counters[0]["malformed"] == 5


def test_poll_without_step_all_steps_only_the_buses_that_got_frames():
    buses = {"can0": DriveBus.with_nodes((1,)), "can1": DriveBus.with_nodes((1,))}
    server = SocketcandServer(buses, port=0)
    try:
        sock = _raw_client(server, "can0")
        t0 = time.monotonic()
        server.poll(t0, 0.0)  # both stepped
        assert buses["can0"].drives[1]._t == buses["can1"].drives[1]._t == t0
        sock.sendall(b"< send 000 2 1 0 >")
        select.select([sock], [], [], 0.05)
        time.sleep(0.01)
        server.poll(t0 + 0.5, 0.01, step_all=False)
        assert buses["can0"].drives[1]._t == t0 + 0.5 and buses["can0"].drives[1].nmt_state == 0x05
        assert buses["can1"].drives[1]._t == t0  # no frames: not stepped, its timers wait for the host's tick
        server.poll(t0 + 0.6, 0.0)
        assert buses["can1"].drives[1]._t == t0 + 0.6
        sock.close()
    finally:
        server.close()


@pytest.mark.parametrize("stamps", [False, True])
def test_rx_timestamps_latch_a_sync_when_it_arrived_not_when_it_was_read(stamps):
    """With kernel receive stamps a SYNC read 30 ms after it arrived is handled at its arrival time."""
    buses = {"can0": DriveBus.with_nodes((1,))}
    server = SocketcandServer(buses, port=0, rx_timestamps=stamps)
    try:
        sock = _raw_client(server, "can0")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # else Nagle holds the SYNC for the ACK
        sock.sendall(b"< send 000 2 1 0 >")  # NMT start: SYNCs count from here
        _exchange(server, sock, [], settle_s=0.02)
        drive = buses["can0"].drives[1]
        assert drive.nmt_state == 0x05
        t_sent = time.monotonic()
        sock.sendall(b"< send 080 0  >")
        time.sleep(0.03)
        t_read = time.monotonic()
        server.poll(t_read, 0.0)
        assert drive.counters["syncs"] == 1
        if stamps:
            assert t_sent - 0.005 < drive.last_sync_t_s < t_read - 0.02
        else:
            assert drive.last_sync_t_s == t_read
        sock.close()
    finally:
        server.close()


@pytest.mark.parametrize("previous_sync_ago_s", [None, 0.012])
def test_a_backlog_of_cycles_in_one_read_is_handled_at_the_instants_a_wire_would_have_had(previous_sync_ago_s):
    """TCP merges the cycles that queued up while the server stalled into one segment with one stamp. Each
    cycle's frames are handled at its SYNC's instant, rebuilt from the drives' SYNC period (0x1006): the last
    SYNC at the read's time, each earlier one a period before, never before the previous SYNC."""
    buses = {"can0": DriveBus.with_nodes((1,))}
    server = SocketcandServer(buses, port=0, rx_timestamps=False)
    seen = []
    on_frame = buses["can0"].on_frame
    buses["can0"].on_frame = lambda arb, data, now_s, is_ext=False: (seen.append((arb, now_s)),
                                                                     on_frame(arb, data, now_s, is_ext))
    try:
        sock = _raw_client(server, "can0")
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.sendall(b"< send 601 8 23 6 10 0 88 13 0 0 >< send 000 2 1 0 >")  # 0x1006 = 5000 us, NMT start
        _exchange(server, sock, [], settle_s=0.02)
        drive = buses["can0"].drives[1]
        assert drive.nmt_state == 0x05 and buses["can0"].sync_period_s() == 0.005
        t_read = time.monotonic() + 1.0
        if previous_sync_ago_s is not None:
            sock.sendall(b"< send 080 0  >")
            time.sleep(0.02)
            server.poll(t_read - previous_sync_ago_s, 0.0)
        seen.clear()
        cycle = b"< send 201 6 F 0 10 0 0 0 >< send 080 0  >"
        sock.sendall(cycle * 4)
        time.sleep(0.02)
        server.poll(t_read, 0.0)
        syncs = [t - t_read for arb, t in seen if arb == 0x080]
        rpdos = [t - t_read for arb, t in seen if arb == 0x201]
        if previous_sync_ago_s is None:
            expected = [-0.015, -0.010, -0.005, 0.0]
        else:  # 12 ms since the previous SYNC: four SYNCs spread over it, 3 ms apart, where that is later
            expected = [-0.009, -0.006, -0.003, 0.0]
        assert syncs == pytest.approx(expected, abs=1e-9) and rpdos == pytest.approx(expected, abs=1e-9)
        assert server.counters["syncs_retimed"] == 3 and drive.counters["syncs"] == 4 + (previous_sync_ago_s
                                                                                          is not None)
        sock.close()
    finally:
        server.close()
