"""RDT codec byte transcripts, the OptoForce driver against a scripted UDP peer, and parser fuzzing."""

from __future__ import annotations

import random
import select
import socket
import struct
import sys
import threading
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from weldctl.drivers.base import ForceSensor, WrenchSample
from weldctl.drivers.optoforce import (
    CMD_BIAS,
    CMD_FILTER,
    CMD_RATE,
    CMD_START,
    CMD_STOP,
    RESTART_BACKJUMP,
    OptoForceSensor,
    RdtSensor,
    counts_to_wrench,
    decode_record,
    decode_request,
    encode_record,
    encode_request,
    rate_divisor,
    seq_diff,
    wrench_to_counts,
)
from weldctl.errors import ConfigError, DriverError

U32 = 1 << 32


# ---------------------------------------------------------------------------
# Request transcripts
# ---------------------------------------------------------------------------

REQUEST_TRANSCRIPTS = [
    # (command, data, uint32 bytes, optoforce bytes)
    (CMD_STOP, 0, "1234000000000000", "1234000000000000"),
    (CMD_START, 0, "1234000200000000", "1234000200000000"),
    (CMD_START, 10, "123400020000000a", "12340002000a000a"),
    (CMD_START, 1000, "12340002000003e8", "1234000203e803e8"),
    (CMD_BIAS, 0xFF, "12340042000000ff", "1234004200ff00ff"),
    (CMD_BIAS, 0x00, "1234004200000000", "1234004200000000"),
    (CMD_FILTER, 4, "1234008100000004", "1234008100040004"),
    (CMD_FILTER, 6, "1234008100000006", "1234008100060006"),
    (CMD_RATE, 1, "1234008200000001", "1234008200010001"),
    (CMD_RATE, 5, "1234008200000005", "1234008200050005"),
    (CMD_START, 0x1234, "1234000200001234", "1234000212341234"),
]


@pytest.mark.parametrize(("command", "data", "uint32_hex", "optoforce_hex"), REQUEST_TRANSCRIPTS)
def test_request_bytes_both_packings(command, data, uint32_hex, optoforce_hex):
    assert encode_request(command, data) == bytes.fromhex(uint32_hex)
    assert encode_request(command, data, packing="uint32") == bytes.fromhex(uint32_hex)
    assert encode_request(command, data, packing="optoforce") == bytes.fromhex(optoforce_hex)
    # Both packings decode to the same value, as the devices read only the low 16 bits.
    assert decode_request(bytes.fromhex(uint32_hex))[:2] == (command, data)
    assert decode_request(bytes.fromhex(optoforce_hex))[:2] == (command, data)


def test_request_packing_guess_and_rejects():
    assert decode_request(bytes.fromhex("12340002000a000a"))[2] == "optoforce"
    assert decode_request(bytes.fromhex("123400020000000a"))[2] == "uint32"
    assert decode_request(bytes.fromhex("123400020000000a00")) is None  # 9 bytes
    assert decode_request(bytes.fromhex("1234000200000a")) is None  # 7 bytes
    assert decode_request(bytes.fromhex("432100020000000a")) is None  # wrong header
    assert encode_request(CMD_START, 0x12345678) == bytes.fromhex("1234000212345678")
    with pytest.raises(ValueError, match="16 bits"):
        encode_request(CMD_START, 0x10000, packing="optoforce")
    with pytest.raises(ValueError, match="uint32"):
        encode_request(CMD_START, U32)
    with pytest.raises(ValueError, match="packing"):
        encode_request(CMD_START, 1, packing="le")


def test_rate_divisor():
    assert rate_divisor(1000.0) == 1
    assert rate_divisor(200.0) == 5  # 1000 / 5
    assert rate_divisor(100.0) == 10
    assert rate_divisor(1.0) == 1000
    with pytest.raises(ValueError):
        rate_divisor(0.0)
    with pytest.raises(ValueError):
        rate_divisor(5000.0)  # divisor 0


# ---------------------------------------------------------------------------
# Record transcripts
# ---------------------------------------------------------------------------

RECORD_HEX = (
    "00000001"  # rdt_sequence 1
    "00000002"  # ft_sequence 2
    "00000000"  # status OK
    "00002710"  # Fx 10000
    "ffffd8f0"  # Fy -10000
    "7fffffff"  # Fz int32 max
    "000186a0"  # Tx 100000
    "fffe7960"  # Ty -100000
    "80000000"  # Tz int32 min
)


def test_record_bytes():
    counts = [10000, -10000, 2**31 - 1, 100000, -100000, -(2**31)]
    assert encode_record(1, 2, 0, counts) == bytes.fromhex(RECORD_HEX)
    assert decode_record(bytes.fromhex(RECORD_HEX)) == (1, 2, 0, *counts)
    assert encode_record(U32 + 3, U32 - 1, 0x80000001, [0, 0, 0, 0, 0, -1]) == bytes.fromhex(
        "00000003" "ffffffff" "80000001" + "00000000" * 5 + "ffffffff"
    )
    with pytest.raises(ValueError, match="int32"):
        encode_record(1, 1, 0, [2**31, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="6 counts"):
        encode_record(1, 1, 0, [0] * 5)
    assert decode_record(bytes(35)) is None
    assert decode_record(bytes(37)) is None


def test_record_decodes_to_si_units():
    _, _, _, *counts = decode_record(bytes.fromhex(RECORD_HEX))
    force_n, torque_nm = counts_to_wrench(counts, 10000.0, 100000.0)
    np.testing.assert_allclose(force_n, [1.0, -1.0, 214748.3647], rtol=0, atol=1e-12)
    np.testing.assert_allclose(torque_nm, [1.0, -1.0, -21474.83648], rtol=0, atol=1e-12)
    # Other calibrations scale linearly.
    force_n, torque_nm = counts_to_wrench(counts, 1000.0, 1000.0)
    np.testing.assert_allclose(force_n[:2], [10.0, -10.0])
    np.testing.assert_allclose(torque_nm[:2], [100.0, -100.0])


def test_wrench_to_counts_rounds_and_saturates():
    assert wrench_to_counts((1.23456, -2.0, 0.0), (0.1, -0.000012, 0.0), 10000.0, 100000.0) == [
        12346, -20000, 0, 10000, -1, 0
    ]
    assert wrench_to_counts((1e9, -1e9, float("nan")), (0, 0, 0), 10000.0, 100000.0)[:3] == [
        2**31 - 1,
        -(2**31),
        0,
    ]


def test_seq_diff_wraps():
    assert seq_diff(0, U32 - 1) == 1
    assert seq_diff(5, U32 - 5) == 10
    assert seq_diff(U32 - 1, 0) == -1
    assert seq_diff(7, 7) == 0
    assert seq_diff(2**31 - 1, 0) == 2**31 - 1
    assert seq_diff(2**31, 0) == -(2**31)


# ---------------------------------------------------------------------------
# Driver against a scripted peer over real UDP
# ---------------------------------------------------------------------------


def rec(seq, status=0, counts=(1, 2, 3, 4, 5, 6), ft_seq=None):
    return encode_record(seq, seq if ft_seq is None else ft_seq, status, counts)


class Peer:
    """A raw UDP socket on 127.0.0.1 playing the sensor."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(2.0)
        self.port = self.sock.getsockname()[1]
        self.client = None

    def recv_requests(self, n):
        out = []
        for _ in range(n):
            data, self.client = self.sock.recvfrom(64)
            out.append(data)
        return out

    def send(self, *datagrams):
        for d in datagrams:
            self.sock.sendto(d, self.client)

    def close(self):
        self.sock.close()


def open_driver(peer, **kwargs):
    """Open a driver against the peer: answer its start sequence with record seq 1; return the requests."""
    kwargs.setdefault("start_timeout_s", 1.0)
    driver = OptoForceSensor("127.0.0.1", peer.port, **kwargs)
    errors = []

    def target():
        try:
            driver.open()
        except Exception as exc:  # surfaced by the assert below
            errors.append(exc)

    thread = threading.Thread(target=target)
    thread.start()
    requests = peer.recv_requests(4)
    peer.send(rec(1))
    thread.join(5.0)
    assert not thread.is_alive() and not errors, errors
    return driver, requests


def feed(driver, n_datagrams, timeout_s=5.0):
    """Read until the driver has taken n more datagrams off its socket; returns every sample read."""
    target = driver.counters()["received"] + n_datagrams
    samples = []
    deadline = time.monotonic() + timeout_s
    while driver.counters()["received"] < target and time.monotonic() < deadline:
        select.select([driver.fileno()], [], [], 0.5)
        sample = driver.read()
        if sample is not None:
            samples.append(sample)
    assert driver.counters()["received"] == target
    return samples


@pytest.fixture
def peer():
    p = Peer()
    yield p
    p.close()


@pytest.fixture
def driver(peer):
    d, _ = open_driver(peer)
    first = d.read()
    assert first is not None and first.seq == 1
    yield d
    d.close()


def test_start_sequence_transcript(peer):
    d, requests = open_driver(peer, rate_hz=200.0, filter_code=4, hardware_bias=True)
    assert requests == [
        bytes.fromhex("1234008200000005"),  # rate 1000/5 = 200 Hz
        bytes.fromhex("1234008100000004"),  # filter 15 Hz
        bytes.fromhex("12340042000000ff"),  # bias on
        bytes.fromhex("1234000200000000"),  # start, forever
    ]
    d.close()
    assert peer.recv_requests(1) == [bytes.fromhex("1234000000000000")]  # stop on close
    d.close()  # idempotent: no second stop
    peer.sock.settimeout(0.05)
    with pytest.raises(TimeoutError):
        peer.sock.recvfrom(64)


def test_start_sequence_optoforce_packing(peer):
    d, requests = open_driver(peer, rate_hz=100.0, packing="optoforce")
    assert requests == [
        bytes.fromhex("12340082000a000a"),
        bytes.fromhex("1234008100000000"),
        bytes.fromhex("1234004200000000"),
        bytes.fromhex("1234000200000000"),
    ]
    d.close()


def test_open_fails_naming_address_and_resends(peer):
    d = OptoForceSensor("127.0.0.1", peer.port, start_retries=3, start_timeout_s=0.05)
    with pytest.raises(DriverError, match=f"127.0.0.1:{peer.port}.*3 start attempts"):
        d.open()
    requests = peer.recv_requests(13)  # 3 x (rate, filter, bias, start), then stop
    commands = [decode_request(r)[0] for r in requests]
    assert commands == [CMD_RATE, CMD_FILTER, CMD_BIAS, CMD_START] * 3 + [CMD_STOP]
    assert d.local_address is None


def test_open_bad_host():
    with pytest.raises(DriverError, match="cannot resolve"):
        OptoForceSensor("no-such-host.invalid", 49152, start_timeout_s=0.01).open()


def test_constructor_validation():
    with pytest.raises(ConfigError, match="filter_code"):
        OptoForceSensor("127.0.0.1", filter_code=7)
    with pytest.raises(ConfigError, match="rate_hz"):
        OptoForceSensor("127.0.0.1", rate_hz=0.0)
    with pytest.raises(ConfigError, match="counts_per_n"):
        OptoForceSensor("127.0.0.1", counts_per_n=0.0)
    with pytest.raises(ConfigError, match="port"):
        OptoForceSensor("127.0.0.1", port=0)
    assert RdtSensor is OptoForceSensor
    assert isinstance(OptoForceSensor("127.0.0.1"), ForceSensor)


def test_read_never_blocks_and_returns_newest(peer, driver):
    assert driver._sock.gettimeout() == 0.0  # non-blocking socket
    assert driver.read() is None  # empty socket: immediate None
    peer.send(*(rec(s, counts=(s, 0, 0, 0, 0, -s)) for s in range(2, 7)))
    samples = feed(driver, 5)
    assert samples[-1].seq == 6
    assert driver.read() is None  # nothing new
    newest = samples[-1]
    assert isinstance(newest, WrenchSample)
    np.testing.assert_allclose(newest.force_n, [6e-4, 0, 0])
    np.testing.assert_allclose(newest.torque_nm, [0, 0, -6e-5])
    c = driver.counters()
    assert c["received"] == 6 and c["accepted"] == 6 and c["gaps"] == 0


def test_newest_of_several_queued_in_one_read(peer, driver):
    # Loopback UDP queues a datagram before sendto returns, so one read sees all five.
    peer.send(*(rec(s) for s in range(2, 7)))
    select.select([driver.fileno()], [], [], 2.0)
    sample = driver.read()
    if driver.counters()["received"] == 6:
        assert sample.seq == 6
    else:  # delivery still in flight on a loaded machine: the newest must still win eventually
        rest = feed(driver, 6 - driver.counters()["received"])
        assert (rest[-1] if rest else sample).seq == 6


def test_wrong_length_dropped(peer, driver):
    peer.send(b"", bytes(35), bytes(37), bytes(8), rec(1) + b"\x00", bytes(3000), rec(2))
    samples = feed(driver, 7)
    assert [s.seq for s in samples] == [2]
    c = driver.counters()
    assert c["dropped_length"] == 6 and c["accepted"] == 2


def test_foreign_source_dropped(peer, driver):
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    try:
        other.sendto(rec(100, counts=(9, 9, 9, 9, 9, 9)), driver.local_address)
        assert feed(driver, 1) == []
        peer.send(rec(2))
        assert [s.seq for s in feed(driver, 1)] == [2]
    finally:
        other.close()
    c = driver.counters()
    assert c["foreign_source"] == 1 and c["gaps"] == 0


def test_stale_and_out_of_order_dropped(peer, driver):
    peer.send(rec(5), rec(5), rec(3), rec(4), rec(7), rec(6), rec(8))
    samples = feed(driver, 7)
    assert driver.counters()["stale"] == 4  # 5 again, 3, 4, 6
    assert samples[-1].seq == 8
    assert driver.counters()["gaps"] == 3 + 1  # 1 -> 5 skips 3; 5 -> 7 skips 1
    assert driver.counters()["restarts"] == 0


def test_gap_counting(peer, driver):
    peer.send(rec(4))
    feed(driver, 1)
    peer.send(rec(10))
    feed(driver, 1)
    assert driver.counters()["gaps"] == 2 + 5


def test_sequence_wrap(peer, driver):
    # Climb to just below 2**32 in two forward jumps (each under 2**31, so both are gaps).
    peer.send(rec(2**31), rec(U32 - 2))
    feed(driver, 2)
    gaps = driver.counters()["gaps"]
    assert gaps == (2**31 - 2) + (2**31 - 3)
    peer.send(rec(U32 - 1), rec(0), rec(1), rec(2), rec(U32 - 1))
    samples = feed(driver, 5)
    assert [s.seq for s in samples][-1] == 2
    c = driver.counters()
    assert c["gaps"] == gaps  # 2**32 - 1 -> 0 is a step of one
    assert c["stale"] == 1 and c["restarts"] == 0  # the late 2**32 - 1 after 2 is dropped


def test_restart_far_backwards(peer, driver):
    peer.send(rec(50_000))
    feed(driver, 1)
    peer.send(rec(1, counts=(7, 0, 0, 0, 0, 0)))
    samples = feed(driver, 1)
    assert samples and samples[0].seq == 1
    assert driver.counters()["restarts"] == 1
    peer.send(rec(2))
    assert [s.seq for s in feed(driver, 1)] == [2]


def test_restart_from_one_after_short_stream(peer, driver):
    for start in range(2, 501, 50):  # in chunks: a burst of 500 would overflow the receive buffer
        peer.send(*(rec(s) for s in range(start, min(start + 50, 501))))
        feed(driver, min(start + 50, 501) - start)
    assert -RESTART_BACKJUMP < seq_diff(1, 500)  # not far enough back for the first rule
    peer.send(rec(1), rec(2), rec(3), rec(4))
    samples = feed(driver, 4)
    assert [s.seq for s in samples][-1] == 4
    c = driver.counters()
    assert c["restarts"] == 1 and c["stale"] == 2  # seq 1 and 2 dropped, 3 resynchronises


def test_status_latched(peer, driver):
    peer.send(rec(2, status=0x10))
    assert [s.status for s in feed(driver, 1)] == [0x10]
    peer.send(rec(3, status=0x20))
    assert [s.status for s in feed(driver, 1)] == [0x20]
    peer.send(rec(4, status=0))
    s = feed(driver, 1)[0]
    assert s.status == 0 and s.ok
    assert driver.status_latched == 0x10  # first cause wins
    assert driver.counters()["status_errors"] == 2
    driver.clear_status_latch()
    assert driver.status_latched == 0


def test_timestamps_from_injected_clock(peer):
    ticks = iter(range(100, 200))
    d, _ = open_driver(peer, clock=lambda: float(next(ticks)))
    assert d.read().t_s == 100.0  # the record accepted during open
    peer.send(rec(2))
    assert feed(d, 1)[0].t_s == 101.0
    d.close()


def test_read_after_close_raises(peer, driver):
    driver.close()
    with pytest.raises(DriverError, match="before open"):
        driver.read()


# ---------------------------------------------------------------------------
# Ingest logic (no socket): seeded random properties and fuzzing
# ---------------------------------------------------------------------------


def balance(c):
    return c["accepted"] + c["dropped_length"] + c["foreign_source"] + c["stale"]


def test_duplicates_and_swaps_never_look_like_restarts():
    rng = random.Random(1234)
    d = OptoForceSensor("127.0.0.1")
    seqs = list(range(1, 2001))
    stream = []
    for i in range(0, len(seqs), 2):
        pair = seqs[i : i + 2]
        if rng.random() < 0.3:
            pair.reverse()
        for s in pair:
            stream.extend([s] * rng.choice([1, 1, 2, 4]))
    accepted = []
    for s in stream:
        if d.ingest(rec(s), ("127.0.0.1", 1)):
            accepted.append(s)
    c = d.counters()
    assert c["restarts"] == 0
    assert all(b > a for a, b in zip(accepted, accepted[1:], strict=False))
    assert accepted[-1] == 2000
    assert c["gaps"] == 2000 - len(accepted)
    assert balance(c) == c["received"] == len(stream)


def test_restarted_stream_with_swaps_resynchronises():
    d = OptoForceSensor("127.0.0.1")
    for s in range(1, 301):
        d.ingest(rec(s), ("h", 1))
    for s in (2, 1, 4, 3, 6, 5, 8, 7):
        d.ingest(rec(s), ("h", 1))
    c = d.counters()
    assert c["restarts"] == 1
    assert d.last_seq == 8  # resynchronised, then follows the new stream
    assert not d.ingest(rec(7), ("h", 1)) and d.ingest(rec(9), ("h", 1))


@settings(max_examples=3000, deadline=None)
@given(st.binary(min_size=0, max_size=80))
def test_fuzz_decode_record(data):
    out = decode_record(data)
    assert (out is None) == (len(data) != 36)
    assert decode_request(data) is None or len(data) == 8


def _ingest_all(datagrams):
    d = OptoForceSensor("127.0.0.1")
    d._peer = ("127.0.0.1", 49152)
    for data, foreign in datagrams:
        d.ingest(data, ("127.0.0.1", 5) if foreign else ("127.0.0.1", 49152))
    c = d.counters()
    assert c["received"] == len(datagrams) == balance(c)
    assert c["dropped_length"] == sum(1 for data, foreign in datagrams if not foreign and len(data) != 36)
    assert c["foreign_source"] == sum(1 for _, foreign in datagrams if foreign)
    return d


_datagram = st.one_of(
    st.binary(min_size=0, max_size=80),
    st.binary(min_size=36, max_size=36),
    st.builds(
        lambda s, st_, c: encode_record(s, s, st_, c),
        st.integers(0, U32 - 1),
        st.sampled_from([0, 0, 0, 1, 0xFFFFFFFF]),
        st.lists(st.integers(-(2**31), 2**31 - 1), min_size=6, max_size=6),
    ),
)


@settings(max_examples=2000, deadline=None)
@given(st.lists(st.tuples(_datagram, st.booleans()), max_size=30))
def test_fuzz_ingest_counts_and_never_raises(datagrams):
    d = _ingest_all(datagrams)
    assert d.last_seq is None or 0 <= d.last_seq < U32


@pytest.mark.slow
@settings(max_examples=50_000, deadline=None)
@given(st.lists(st.tuples(_datagram, st.booleans()), max_size=60))
def test_fuzz_ingest_long(datagrams):
    _ingest_all(datagrams)


def test_struct_layout_matches_protocol_doc():
    assert struct.calcsize(">III6i") == 36
    assert struct.calcsize(">HHI") == 8


def test_wrench_to_counts_matches_elementwise_saturation_on_seeded_cases():
    """The inlined quantiser equals rounding then int32 saturation per element (NaN -> 0), for lists,
    tuples and float64 arrays, with values at and beyond the limits."""
    import math
    import random

    from weldctl.drivers.optoforce import wrench_to_counts

    def reference(x):
        if math.isnan(x):
            return 0
        return max(-(2**31), min(2**31 - 1, round(x))) if math.isfinite(x) else (2**31 - 1 if x > 0 else -(2**31))

    rng = random.Random(11)
    specials = [math.nan, math.inf, -math.inf, 2.5e-4, -2.5e-4, 214748.3647, -214748.3648, 1e300, -0.0]
    for _ in range(3000):
        f = [rng.choice(specials) if rng.random() < 0.2 else rng.uniform(-1, 1) * rng.choice([1, 1e3, 1e6])
             for _ in range(3)]
        t = [rng.choice(specials) if rng.random() < 0.2 else rng.uniform(-1, 1) * rng.choice([1, 1e3, 1e6])
             for _ in range(3)]
        want = [reference(v * 1e4) for v in f] + [reference(v * 1e5) for v in t]
        for fa, ta in ((f, t), (tuple(f), tuple(t)), (np.array(f), np.array(t))):
            got = wrench_to_counts(fa, ta, 1e4, 1e5)
            assert got == want and all(type(c) is int for c in got)


# ---------------------------------------------------------------------------
# Compiled record logic (drivers/rdt_kernels.py) against the pure-Python rule it replaced
# ---------------------------------------------------------------------------


class RefRdt:
    """Oracle: OptoForceSensor.ingest as it was before the numba kernels (same logic, dict counters), plus the
    fields of the newest accepted record that read() turns into a WrenchSample."""

    def __init__(self, peer=None):
        self.peer = peer
        self.counters = dict.fromkeys(
            ("received", "accepted", "dropped_length", "foreign_source", "stale", "gaps", "restarts",
             "status_errors", "socket_errors"), 0)
        self.last_seq = None
        self.sample = None  # (seq, ft_seq, status, counts) of the newest accepted record
        self.status_latched = 0
        self.stale_run = 0
        self.stale_run_seq = 0

    def extends_stale_run(self, seq):
        if self.stale_run == 0:
            self.stale_run = 1
            self.stale_run_seq = seq
        elif seq_diff(seq, self.stale_run_seq) >= 1:
            self.stale_run += 1
            self.stale_run_seq = seq
        return self.stale_run >= 3  # RESTART_STALE_RUN

    def ingest(self, data, source):
        counters = self.counters
        counters["received"] += 1
        peer = self.peer
        if peer is not None and source != peer and tuple(source[:2]) != peer:
            counters["foreign_source"] += 1
            return False
        if len(data) != 36:
            counters["dropped_length"] += 1
            return False
        seq, ft_seq, status, *counts = struct.unpack(">III6i", data)
        last = self.last_seq
        if last is not None:
            d = seq_diff(seq, last)
            if d >= 1:
                counters["gaps"] += d - 1
            elif d < -RESTART_BACKJUMP or self.extends_stale_run(seq):
                counters["restarts"] += 1
            else:
                counters["stale"] += 1
                return False
        self.stale_run = 0
        counters["accepted"] += 1
        if status != 0:
            counters["status_errors"] += 1
            if self.status_latched == 0:
                self.status_latched = status
        self.last_seq = seq
        self.sample = (seq, ft_seq, status, tuple(counts))
        return True


_EXTREME_COUNTS = (0, 1, -1, 2**31 - 1, -(2**31))
_PEER_ADDR = ("127.0.0.1", 49152)
_FOREIGN_ADDRS = (("127.0.0.1", 49153), ("127.0.0.2", 49152), ("10.0.0.1", 5))


def random_rdt_stream(rng, n):
    """A seeded stream of (datagram, from_peer) mixing every case of the sequence rule: in order, gaps up to and
    past 2**31, duplicates, swapped pairs, wraps at 2**32, restarts far and near (around RESTART_BACKJUMP),
    nonzero status, extreme counts, wrong lengths, random bytes and datagrams from foreign sources."""

    def record(s):
        status = 0 if rng.random() < 0.85 else rng.choice([1, 0x80000000, U32 - 1, rng.randrange(1, U32)])
        counts = [rng.choice(_EXTREME_COUNTS) if rng.random() < 0.2 else rng.randrange(-(2**31), 2**31)
                  for _ in range(6)]
        ft = s if rng.random() < 0.7 else rng.randrange(U32)
        return encode_record(s, ft, status, counts)

    seq = rng.choice([rng.randrange(U32), U32 - rng.randrange(1, 30), rng.randrange(0, 100)])
    history = [seq]
    out = []
    while len(out) < n:
        r = rng.random()
        if r < 0.40:
            seq = (seq + 1) % U32
        elif r < 0.48:
            seq = (seq + rng.choice([2, 3, rng.randrange(2, 5000), 2**31 - 1, 2**31, 2**31 + 1,
                                     rng.randrange(U32)])) % U32
        elif r < 0.56:  # duplicate of a recent record
            out.append((record(rng.choice(history[-8:])), True))
            continue
        elif r < 0.62:  # swapped pair
            out.append((record((seq + 2) % U32), True))
            out.append((record((seq + 1) % U32), True))
            seq = (seq + 2) % U32
            history.append(seq)
            continue
        elif r < 0.65:  # restart far back or from a small number
            seq = rng.choice([rng.randrange(0, 50), (seq - rng.randrange(1001, 2**31)) % U32])
        elif r < 0.69:  # restart near: within RESTART_BACKJUMP, caught by the stale-run rule
            seq = (seq - rng.choice([1, 2, 999, 1000, 1001, rng.randrange(1, 1000)])) % U32
        elif r < 0.71:  # just below the wrap
            seq = U32 - rng.randrange(1, 5)
        elif r < 0.79:  # wrong length
            length = rng.choice([0, 1, 8, 35, 37, 72, 2000, rng.randrange(0, 100)])
            if length == 36:
                length = 35
            out.append((rng.randbytes(length) if rng.random() < 0.5 else (record(seq) * 60)[:length], True))
            continue
        elif r < 0.87:  # foreign source, with a record that would otherwise be accepted
            out.append((record((seq + rng.randrange(1, 10)) % U32), False))
            continue
        elif r < 0.90:  # 36 random bytes: a record with arbitrary fields
            out.append((rng.randbytes(36), True))
            continue
        else:
            seq = (seq + rng.choice([1, 1, 2])) % U32
        history.append(seq)
        out.append((record(seq), True))
    return out[:n]


def _state_sample(d):
    """(seq, ft_seq, status, counts) of the driver's newest accepted record, read from its kernel state."""
    from weldctl.drivers import rdt_kernels as k

    s = d._state
    return (int(s[k.S_LAST_SEQ]), int(s[k.S_FT_SEQ]), int(s[k.S_STATUS]),
            tuple(int(c) for c in s[k.S_COUNTS:k.S_COUNTS + 6]))


def test_kernel_matches_reference_rule_on_seeded_streams():
    """The compiled rule behind ingest() equals the old pure-Python rule on every datagram of 300 seeded streams:
    same verdict, counters, reference sequence, status latch and newest record."""
    kinds = {"gaps": 0, "stale": 0, "restarts": 0, "foreign_source": 0, "dropped_length": 0, "status_errors": 0}
    for seed in range(300):
        rng = random.Random(seed)
        d = OptoForceSensor("127.0.0.1")
        d._peer = _PEER_ADDR
        ref = RefRdt(_PEER_ADDR)
        for data, from_peer in random_rdt_stream(rng, 200):
            source = _PEER_ADDR if from_peer else rng.choice(_FOREIGN_ADDRS)
            if from_peer and rng.random() < 0.1:
                source = (*_PEER_ADDR, 0, 0)  # an IPv6-shaped 4-tuple whose first two fields match
            data = rng.choice([bytes, bytearray, memoryview])(data)
            assert d.ingest(data, source) == ref.ingest(bytes(data), source), seed
            assert d.counters() == ref.counters, seed
            assert d.last_seq == ref.last_seq and d.status_latched == ref.status_latched, seed
            if ref.sample is not None:
                assert _state_sample(d) == ref.sample, seed
                # the wrench read() will hand out: the same IEEE quotients as counts / scale in numpy
                expected = np.array(ref.sample[3], dtype=float) / np.array([1e4] * 3 + [1e5] * 3)
                assert np.array_equal(d._wrench_next.ravel(), expected), seed
            if rng.random() < 0.01:
                d.clear_status_latch()
                ref.status_latched = 0
        for key in kinds:
            kinds[key] += ref.counters[key]
    assert all(v > 100 for v in kinds.values()), kinds  # every branch of the rule was exercised, many times


def test_kernel_counters_are_plain_ints_and_reset_keeps_them():
    d = OptoForceSensor("127.0.0.1")
    d.ingest(rec(5, status=3), ("h", 1))
    d.ingest(rec(9), ("h", 1))
    c = d.counters()
    assert all(type(v) is int for v in c.values()) and type(d.last_seq) is int and type(d.status_latched) is int
    assert c["accepted"] == 2 and c["gaps"] == 3 and d.status_latched == 3
    d._reset_stream_state()
    assert d.last_seq is None and d.counters() == c and d.status_latched == 3
    assert d.ingest(rec(1), ("h", 1))  # no reference after a reset: anything valid is accepted, no restart
    assert d.counters()["restarts"] == 0


def _wait_queued(seconds=0.05):
    # Loopback UDP normally queues a datagram before sendto returns; on a loaded machine the softirq may run
    # a little later, so give it time before the single read that must see everything.
    time.sleep(seconds)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_one_read_drains_mixed_batch_over_loopback(peer, driver, seed):
    """A batch (valid, duplicate, reordered, short, long, oversized, foreign) queued on the real socket is
    drained by one read(): every datagram counted as the old rule counts it, the newest valid record returned."""
    rng = random.Random(1000 + seed)
    ref = RefRdt(("127.0.0.1", peer.port))
    ref.ingest(rec(1), ("127.0.0.1", peer.port))  # the record open_driver answered with
    assert driver.counters() == ref.counters
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    try:
        for _ in range(3):
            stream = random_rdt_stream(rng, 40)
            stream.insert(rng.randrange(len(stream)), (bytes(3000), True))  # oversized: truncated, still dropped
            stream.insert(rng.randrange(len(stream)), (rec(ref.last_seq + 5 if ref.last_seq else 5), False))
            before = ref.sample
            for data, from_peer in stream:
                if from_peer:
                    peer.send(data)
                    ref.ingest(data, ("127.0.0.1", peer.port))
                else:
                    other.sendto(data, driver.local_address)
                    ref.ingest(data, other.getsockname())
            _wait_queued()
            sample = driver.read()
            assert driver.counters() == ref.counters
            assert driver.last_seq == ref.last_seq and driver.status_latched == ref.status_latched
            if ref.sample is before:  # nothing accepted in this batch (possible, if unlikely)
                assert sample is None
            else:
                seq, ft_seq, status, counts = ref.sample
                assert (sample.seq, sample.ft_seq, sample.status) == (seq, ft_seq, status)
                np.testing.assert_array_equal(sample.force_n, np.array(counts[:3], dtype=float) / 10000.0)
                np.testing.assert_array_equal(sample.torque_nm, np.array(counts[3:], dtype=float) / 100000.0)
                assert not sample.force_n.flags.writeable
            assert driver.read() is None  # drained: nothing new
    finally:
        other.close()


def test_one_read_drains_scripted_batch(peer, driver):
    other = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    other.bind(("127.0.0.1", 0))
    try:
        peer.send(rec(2), rec(3), bytes(35))
        other.sendto(rec(50, counts=(9, 9, 9, 9, 9, 9)), driver.local_address)
        peer.send(rec(3), rec(5, status=0x40), rec(4), rec(6, counts=(60000, 0, 0, 0, 0, -600000)))
        _wait_queued()
        sample = driver.read()
    finally:
        other.close()
    assert sample.seq == 6 and sample.status == 0
    np.testing.assert_array_equal(sample.force_n, [6.0, 0.0, 0.0])
    np.testing.assert_array_equal(sample.torque_nm, [0.0, 0.0, -6.0])
    c = driver.counters()
    assert c == {"received": 9, "accepted": 5, "dropped_length": 1, "foreign_source": 1, "stale": 2, "gaps": 1,
                 "restarts": 0, "status_errors": 1, "socket_errors": 0}
    assert driver.status_latched == 0x40
    assert driver.read() is None


def test_timestamp_once_per_read(peer):
    ticks = iter(range(100, 200))
    d, _ = open_driver(peer, clock=lambda: float(next(ticks)))
    assert d.read().t_s == 100.0
    peer.send(rec(2), rec(3), rec(4))
    _wait_queued()
    assert d.read().t_s == 101.0  # three records accepted in one drain: the clock was read once
    peer.send(rec(4), bytes(3))  # nothing accepted: the clock is not read
    _wait_queued()
    assert d.read() is None
    peer.send(rec(5))
    _wait_queued()
    assert d.read().t_s == 102.0
    d.close()


def test_foreign_port_dropped_over_ipv6_loopback():
    try:
        sensor = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
        sensor.bind(("::1", 0))
    except OSError:
        pytest.skip("no IPv6 loopback")
    sensor.settimeout(2.0)
    d = OptoForceSensor("::1", sensor.getsockname()[1], start_timeout_s=1.0)
    thread = threading.Thread(target=d.open)
    thread.start()
    client = None
    for _ in range(4):
        _, client = sensor.recvfrom(64)
    sensor.sendto(rec(1), client)
    thread.join(5.0)
    other = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    other.bind(("::1", 0))
    try:
        assert d.read().seq == 1
        other.sendto(rec(7), client)
        sensor.sendto(rec(2), client)
        _wait_queued()
        assert d.read().seq == 2
        c = d.counters()
        assert c["foreign_source"] == 1 and c["accepted"] == 2 and c["received"] == 3
    finally:
        other.close()
        d.close()
        sensor.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="IP_RECVERR is Linux's")
def test_socket_error_counted_and_next_read_recovers(peer, driver):
    # With IP_RECVERR (11 in <linux/in.h>) an unconnected UDP socket reports an ICMP port unreachable as
    # ECONNREFUSED on its next receive: the drain counts it and stops, the next read carries on.
    driver._sock.setsockopt(socket.IPPROTO_IP, 11, 1)
    closed = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    closed.bind(("127.0.0.1", 0))
    closed_port = closed.getsockname()[1]
    closed.close()
    driver._sock.sendto(b"x", ("127.0.0.1", closed_port))
    _wait_queued()
    assert driver.read() is None
    assert driver.counters()["socket_errors"] == 1
    peer.send(rec(2))
    _wait_queued()
    assert driver.read().seq == 2
    c = driver.counters()
    assert c["socket_errors"] == 1 and c["received"] == 2
