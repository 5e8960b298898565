"""The F/T sensor emulator over real UDP on 127.0.0.1, alone, with the driver, and in another process."""

from __future__ import annotations

import json
import math
import os
import random
import select
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from weldctl.cli import main
from weldctl.drivers.optoforce import (
    CMD_BIAS,
    CMD_FILTER,
    CMD_RATE,
    CMD_START,
    CMD_STOP,
    OptoForceSensor,
    decode_record,
    encode_request,
)
from weldctl.sim.ft_sensor import FtSensorEmulator, constant_source, sine_source

F0 = (1.0, -2.0, 3.0)
T0 = (0.1, -0.2, 0.3)
C0 = (10000, -20000, 30000, 10000, -20000, 30000)


class Client:
    """A raw UDP client commanding the emulator and collecting what it streams back."""

    def __init__(self, emu):
        self.emu = emu
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))

    def send(self, command, data=0, packing="uint32", raw=None):
        self.sock.sendto(raw if raw is not None else encode_request(command, data, packing), self.emu.address)
        # Loopback queues the datagram before sendto returns; wait for readability anyway.
        select.select([self.emu.fileno()], [], [], 2.0)

    def recv_now(self, settle_s=0.02):
        """Every datagram queued now (after a short settle for anything still in flight)."""
        out = []
        while select.select([self.sock], [], [], settle_s)[0]:
            out.append(self.sock.recv(4096))
        return out

    def records(self, settle_s=0.02):
        return [decode_record(d) for d in self.recv_now(settle_s)]

    def close(self):
        self.sock.close()


@pytest.fixture
def emu():
    e = FtSensorEmulator(constant_source(F0, T0), epoch_s=0.0)
    yield e
    e.close()


@pytest.fixture
def client(emu):
    c = Client(emu)
    yield c
    c.close()


def start(client, emu, count=0, packing="uint32", now_s=0.0):
    client.send(CMD_START, count, packing)
    emu.poll(now_s)


def test_emulator_binds_loopback_ephemeral(emu):
    host, port = emu.address
    assert host == "127.0.0.1" and port > 0 and emu.port == port


def test_both_packings_and_rate(emu, client):
    client.send(CMD_RATE, 5, "optoforce")
    emu.poll(0.0)
    assert emu.rate_hz == 200.0 and emu.last_packing == "optoforce"
    start(client, emu, packing="optoforce")  # data 0 packs the same either way
    assert emu.poll(0.1) == 20
    recs = client.records()
    assert [r[0] for r in recs] == list(range(1, 22))
    assert [r[1] for r in recs] == list(range(0, 101, 5))  # ft_seq = 1 kHz tick
    assert all(r[2] == 0 and r[3:] == C0 for r in recs)

    client.send(CMD_RATE, 2, "uint32")
    emu.poll(0.2)
    recs = client.records()
    assert emu.rate_hz == 500.0 and emu.last_packing == "uint32"
    assert np.all(np.diff([r[1] for r in recs]) == 2)
    assert recs[0][0] == 22  # the sequence carries on through a rate change


def test_sample_count_and_stop(emu, client):
    start(client, emu, count=7)
    emu.poll(1.0)
    assert [r[0] for r in client.records()] == [1, 2, 3, 4, 5, 6, 7]
    assert not emu.streaming and emu.poll(2.0) == 0

    start(client, emu, now_s=2.0)  # restarts at 1, forever
    emu.poll(2.010)
    recs = client.records()
    assert recs[0][0] == 1 and len(recs) == 11  # at tick 2000 and 10 more
    client.send(CMD_STOP)
    assert emu.poll(3.0) == 0 and client.recv_now() == []


def test_bias_tares_and_untares(emu, client):
    start(client, emu)
    client.send(CMD_BIAS, 0xFF, "optoforce")
    emu.poll(0.002)
    client.send(CMD_BIAS, 0x00)
    emu.poll(0.003)
    recs = client.records()
    assert [r[3:] for r in recs] == [C0, (0,) * 6, (0,) * 6, C0]


def test_filter_first_order_step(client):
    step = lambda t: ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)) if t < 0.0105 else ((1.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    emu = FtSensorEmulator(step, epoch_s=0.0)
    client.emu = emu
    try:
        client.send(CMD_FILTER, 3)  # 50 Hz corner
        start(client, emu)
        emu.poll(0.060)
        fx = np.array([r[3] for r in client.records()], dtype=float) / 10000.0
        k = np.arange(61)
        a = 1.0 - math.exp(-2.0 * math.pi * 50.0 * 0.001)
        expected = np.where(k <= 10, 0.0, 1.0 - (1.0 - a) ** (k - 10))
        np.testing.assert_allclose(fx, expected, atol=0.5e-4 + 1e-12)
        client.send(CMD_FILTER, 0)
        emu.poll(0.061)
        assert client.records()[-1][3] == 10000  # unfiltered again
    finally:
        emu.close()


def test_second_start_redirects_stream(emu, client):
    start(client, emu)
    emu.poll(0.004)
    assert len(client.records()) == 5
    other = Client(emu)
    try:
        other.send(CMD_START)
        emu.poll(0.008)
        emu.poll(0.012)
        assert client.recv_now() == []
        recs = other.records()
        assert [r[0] for r in recs] == [1, 2, 3, 4, 5]
        assert [r[1] for r in recs] == [8, 9, 10, 11, 12]
        assert emu.destination == other.sock.getsockname()
    finally:
        other.close()


def test_bad_requests_counted_and_ignored(emu, client):
    for raw in (
        bytes.fromhex("432100820000000a"),  # wrong header
        bytes.fromhex("12340082000000"),  # 7 bytes
        encode_request(0x0041, 0),  # not a command the emulator knows
        encode_request(CMD_RATE, 0),
        encode_request(CMD_FILTER, 9),
        encode_request(CMD_BIAS, 0x12),
    ):
        client.send(None, raw=raw)
    emu.poll(0.0)
    c = emu.counters()
    assert c["bad_requests"] == 6 and c["requests"] == 0
    assert emu.rate_hz == 1000.0 and emu.filter_code == 0 and not emu.bias_on and not emu.streaming


def test_fault_silence_keeps_counting(emu, client):
    start(client, emu)
    emu.poll(0.004)
    emu.inject("silence")
    emu.poll(0.009)
    assert [r[0] for r in client.records()] == [1, 2, 3, 4, 5]
    emu.clear("silence")
    emu.poll(0.010)
    assert [r[0] for r in client.records()] == [11]
    assert emu.counters()["records_silenced"] == 5


def test_fault_status(emu, client):
    emu.inject("status", value=0x55)
    start(client, emu)
    emu.poll(0.002)
    assert [r[2] for r in client.records()] == [0x55] * 3
    emu.clear()
    emu.poll(0.003)
    assert [r[2] for r in client.records()] == [0]


def test_fault_garbage(emu, client):
    emu.inject("garbage")
    start(client, emu)
    emu.poll(0.009)
    data = client.recv_now()
    records = [d for d in data if len(d) == 36]
    assert [decode_record(d)[0] for d in records] == list(range(1, 11))
    assert len(data) - len(records) == 10 == emu.counters()["garbage_sent"]


def test_fault_duplicate_and_out_of_order(emu, client):
    emu.inject("duplicate", copies=2)
    start(client, emu)
    emu.poll(0.002)
    assert [r[0] for r in client.records()] == [1, 1, 2, 2, 3, 3]
    emu.clear()
    emu.inject("out_of_order")
    emu.poll(0.007)
    assert [r[0] for r in client.records()] == [5, 4, 7, 6]
    emu.clear()  # the held record is flushed
    assert [r[0] for r in client.records()] == [8]


def test_fault_rate_drop(emu, client):
    emu.inject("rate_drop", factor=2)
    start(client, emu)
    emu.poll(0.010)
    recs = client.records()
    assert [r[0] for r in recs] == [1, 2, 3, 4, 5, 6]
    assert [r[1] for r in recs] == [0, 2, 4, 6, 8, 10]
    with pytest.raises(ValueError, match="unknown fault"):
        emu.inject("smoke")
    with pytest.raises(ValueError, match="factor"):
        emu.inject("rate_drop", factor=0.5)


# ---------------------------------------------------------------------------
# Driver against the emulator, in-process (emulator loop in a thread)
# ---------------------------------------------------------------------------


@pytest.fixture
def served():
    e = FtSensorEmulator(constant_source(F0, T0))
    thread = threading.Thread(target=e.serve_forever, daemon=True)
    thread.start()
    yield e
    e.request_stop()
    thread.join(2.0)
    e.close()


def read_until(driver, predicate, timeout_s=5.0):
    samples = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        select.select([driver.fileno()], [], [], 0.05)
        s = driver.read()
        if s is not None:
            samples.append(s)
        if predicate(driver.counters(), samples):
            return samples
    raise AssertionError(f"condition not met; counters {driver.counters()}")


def test_driver_sees_injected_faults(served):
    d = OptoForceSensor("127.0.0.1", served.port, rate_hz=500.0, start_timeout_s=1.0)
    d.open()
    try:
        s = read_until(d, lambda c, s: len(s) >= 3)[-1]
        np.testing.assert_allclose(s.force_n, F0)
        np.testing.assert_allclose(s.torque_nm, T0)
        served.inject("garbage", every=2)
        read_until(d, lambda c, s: c["dropped_length"] >= 5)
        served.clear()
        served.inject("duplicate")
        read_until(d, lambda c, s: c["stale"] >= 5)
        served.clear()
        served.inject("silence")
        time.sleep(0.05)
        served.clear()
        read_until(d, lambda c, s: c["gaps"] >= 5)
        served.inject("status", value=0x8)
        read_until(d, lambda c, s: d.status_latched == 0x8)
        c = d.counters()
        assert c["restarts"] == 0 and c["foreign_source"] == 0
        assert c["received"] == c["accepted"] + c["dropped_length"] + c["stale"]
    finally:
        d.close()


# ---------------------------------------------------------------------------
# End to end: emulator in another process
# ---------------------------------------------------------------------------

SINE = {"amplitude_n": 20.0, "amplitude_nm": 1.5, "freq_hz": 2.0, "offset_force_n": (0.0, 5.0, -50.0)}


@pytest.fixture
def ft_sim_process():
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    cmd = [
        sys.executable, "-m", "weldctl.cli", "ft-sim", "--port", "0", "--profile", "sine",
        "--amplitude-n", str(SINE["amplitude_n"]), "--amplitude-nm", str(SINE["amplitude_nm"]),
        "--freq-hz", str(SINE["freq_hz"]), "--force-n", "0", "5", "-50",
    ]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30.0)
        assert ready, "ft-sim did not start"
        line = proc.stdout.readline()
        assert line.startswith("ft-sim listening on 127.0.0.1:"), line
        yield proc, int(line.rsplit(":", 1)[1])
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def test_end_to_end_other_process(ft_sim_process):
    proc, port = ft_sim_process
    expected = sine_source(**SINE)
    d = OptoForceSensor("127.0.0.1", port, start_timeout_s=1.0)
    d.open()
    try:
        samples = read_until(d, lambda c, s: len(s) >= 100)
        local = d.local_address
    finally:
        d.close()
    seqs = [s.seq for s in samples]
    assert all(b > a for a, b in zip(seqs, seqs[1:], strict=False))
    for s in samples:
        f_ref, t_ref = expected(s.ft_seq / 1000.0)  # ft_seq is the emulator's 1 kHz tick
        np.testing.assert_allclose(s.force_n, f_ref, rtol=0, atol=0.5 / 10000.0 + 1e-9)
        np.testing.assert_allclose(s.torque_nm, t_ref, rtol=0, atol=0.5 / 100000.0 + 1e-9)
        assert s.status == 0
    c = d.counters()
    assert c["dropped_length"] == 0 and c["foreign_source"] == 0 and c["restarts"] == 0
    assert d.status_latched == 0

    # Stop on close ends the stream: listen on the driver's old port, discard anything in flight,
    # then nothing more may arrive.
    listener = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    listener.bind(local)
    try:
        end = time.monotonic() + 0.2
        while time.monotonic() < end:
            if select.select([listener], [], [], 0.05)[0]:
                listener.recv(64)
        assert select.select([listener], [], [], 0.3)[0] == []
    finally:
        listener.close()

    proc.send_signal(signal.SIGTERM)
    assert proc.wait(10.0) == 0
    counters = json.loads(proc.stderr.read().strip().splitlines()[-1])
    assert counters["records_sent"] >= len(samples) and counters["bad_requests"] == 0


def test_cli_sensor_read_json(ft_sim_process, capsys):
    _, port = ft_sim_process
    argv = ["sensor", "read", "--addr", f"127.0.0.1:{port}", "--count", "5", "--json", "--rate-hz", "200"]
    assert main(argv) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 5
    objs = [json.loads(line) for line in lines]
    assert all(set(o) == {"seq", "ft_seq", "status", "force_n", "torque_nm"} for o in objs)
    assert all(len(o["force_n"]) == 3 and len(o["torque_nm"]) == 3 for o in objs)
    assert np.all(np.diff([o["ft_seq"] for o in objs]) % 5 == 0)  # 200 Hz = every 5th tick
    ref = sine_source(**SINE)(objs[0]["ft_seq"] / 1000.0)
    np.testing.assert_allclose(objs[0]["force_n"], ref[0], atol=1e-4)


def test_cli_sensor_read_errors(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        assert main(["sensor", "read", "--addr", f"127.0.0.1:{port}", "--timeout-s", "0.1"]) == 1
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and "no data" in err and "Traceback" not in err
    assert main(["sensor", "read", "--addr", "127.0.0.1:notaport"]) == 1
    assert "bad sensor address" in capsys.readouterr().err
    assert main(["sensor", "read", "--addr", "127.0.0.1:70000"]) == 1
    assert "outside 1..65535" in capsys.readouterr().err


def test_random_datagrams_to_emulator_are_counted():
    rng = random.Random(7)
    with FtSensorEmulator(epoch_s=0.0) as e:
        c = Client(e)
        try:
            sent = 0
            for _ in range(20):
                for _ in range(10):
                    n = rng.choice([0, 1, 7, 8, 8, 8, 9, 36, 100])
                    data = bytes(rng.getrandbits(8) for _ in range(n))
                    if n == 8 and rng.random() < 0.5:
                        data = b"\x12\x34" + data[2:]  # valid header, random command and data
                    c.send(None, raw=data)
                    sent += 1
                e.poll(0.001 * sent)
            counters = e.counters()
            assert counters["requests"] + counters["bad_requests"] == sent
            c.send(CMD_STOP)
            e.poll(1.0)
            assert not e.streaming
        finally:
            c.close()


def test_records_match_the_array_quantiser_with_and_without_filter():
    """Unfiltered, untared records (the emulator's tuple path) carry exactly the counts of the array path
    (wrench_to_counts of a float64 array), saturation included; switching the filter on mid-stream starts
    the low-pass from the last raw sample, as the array state did."""
    from weldctl.drivers.optoforce import FILTER_CORNER_HZ, wrench_to_counts

    rng = random.Random(7)
    values = {}

    def source(t_s):
        k = round(t_s * 1000)
        if k not in values:
            scale = rng.choice([1.0, 1e3, 1e6])  # 1e6 N saturates the int32 counts
            values[k] = (tuple(rng.uniform(-1, 1) * scale for _ in range(3)),
                         tuple(rng.uniform(-1, 1) * scale for _ in range(3)))
        return values[k]

    e = FtSensorEmulator(source, epoch_s=0.0)
    c = Client(e)
    try:
        c.send(CMD_START)
        e.poll(0.0)
        for k in range(1, 40):
            e.poll(k / 1000)
        c.send(CMD_FILTER, 3)
        for k in range(40, 60):
            e.poll(k / 1000)
        recs = c.records()
    finally:
        c.close()
        e.close()
    assert len(recs) == 60
    prev = None
    alpha = 1.0 - math.exp(-2.0 * math.pi * FILTER_CORNER_HZ[3] * 1e-3)
    for rec in recs:
        tick = rec[1]
        raw = np.array([*values[tick][0], *values[tick][1]], dtype=float)
        y = raw if tick < 40 else prev + alpha * (raw - prev)
        assert list(rec[3:]) == wrench_to_counts(y[:3], y[3:], e.counts_per_n, e.counts_per_nm), tick
        prev = y
