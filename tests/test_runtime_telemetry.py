"""Telemetry stream: header and records round trip, bounded buffer with counted drops, a writer that never waits."""

import io
import os
import signal
import time

import msgpack
import pytest

from weldctl.errors import WeldctlError
from weldctl.runtime.telemetry import TelemetryReader, TelemetryWriter, iter_telemetry, read_telemetry

CONFIG = {"cell": "paper", "scheduler": {"period_s": 0.005}}


def record(k):
    return {"cycle": k, "t_s": k * 0.005, "force_n": [0.5 * k, -1.0, 2.0], "state": "welding", "ok": True}


@pytest.fixture
def alarm():
    """Fail instead of hanging if the code under test blocks."""

    def on_alarm(signum, frame):
        raise TimeoutError("the telemetry writer blocked the caller")

    old = signal.signal(signal.SIGALRM, on_alarm)
    signal.setitimer(signal.ITIMER_REAL, 10.0)
    yield
    signal.setitimer(signal.ITIMER_REAL, 0.0)
    signal.signal(signal.SIGALRM, old)


def test_in_memory_round_trip_and_byte_layout():
    w = TelemetryWriter.in_memory(period_s=0.005, config=CONFIG)
    for k in range(3):
        assert w.append(record(k))
    data = w.getvalue()
    # The stream is plain concatenated msgpack: any msgpack reader can load it without this module.
    objs = list(msgpack.Unpacker(io.BytesIO(data), raw=False))
    assert objs[0] == {"format": "weldctl-telemetry", "version": 1, "period_s": 0.005, "config": CONFIG}
    assert objs[1:] == [record(k) for k in range(3)]
    assert data.startswith(bytes.fromhex("84 a6 666f726d6174 b1") + b"weldctl-telemetry")
    header, records = read_telemetry(data)
    assert header["period_s"] == 0.005 and records == [record(k) for k in range(3)]


def test_file_round_trip_and_iterator(tmp_path):
    path = tmp_path / "run.wtl"
    with TelemetryWriter.to_file(path, period_s=0.004, config=CONFIG) as w:
        for k in range(500):
            w.append(record(k))
    header, records = read_telemetry(path)
    assert header["config"] == CONFIG and header["period_s"] == 0.004
    assert records == [record(k) for k in range(500)]
    assert [r["cycle"] for r in iter_telemetry(path)] == list(range(500))


def test_truncated_tail_loses_only_the_last_record(tmp_path):
    w = TelemetryWriter.in_memory(period_s=0.005, config=CONFIG)
    for k in range(10):
        w.append(record(k))
    data = w.getvalue()[:-3]
    reader = TelemetryReader(data)
    assert [r["cycle"] for r in reader] == list(range(9))
    assert reader.trailing_bytes == len(msgpack.packb(record(9))) - 3


def test_not_a_telemetry_stream_is_refused(tmp_path):
    with pytest.raises(WeldctlError, match="not a weldctl telemetry stream"):
        read_telemetry(msgpack.packb({"format": "other"}))
    with pytest.raises(WeldctlError, match="telemetry version 2"):
        read_telemetry(msgpack.packb({"format": "weldctl-telemetry", "version": 2}))


def test_full_buffer_drops_and_counts_then_recovers(alarm):
    r, wfd = os.pipe()
    try:
        w = TelemetryWriter.to_fd(wfd, period_s=0.005, config=CONFIG, buffer_bytes=1024)
        header_bytes = w.bytes_written
        assert w.flush() == 0  # the header already went into the pipe
        os.set_blocking(r, False)
        size = len(msgpack.packb(record(0)))
        fits = (1024 // size)
        accepted = [w.append(record(k)) for k in range(fits + 5)]  # no flush: the buffer fills
        assert accepted == [True] * fits + [False] * 5
        assert w.dropped == 5 and w.records == fits
        assert w.flush() == fits * size
        assert w.append(record(100))  # room again
        w.flush()
        data = os.read(r, 1 << 16)
        assert len(data) == header_bytes + (fits + 1) * size
        header, records = read_telemetry(data)
        assert [x["cycle"] for x in records] == list(range(fits)) + [100]
        w.close()
    finally:
        os.close(r)


def test_writer_never_blocks_on_a_reader_that_stalls(alarm):
    r, wfd = os.pipe()
    try:
        w = TelemetryWriter.to_fd(wfd, period_s=0.005, config=CONFIG, buffer_bytes=32 << 10)
        n = 20_000  # ~1.7 MB: far more than the pipe (64 KiB) plus the buffer can hold
        for k in range(n):
            w.append(record(k))
            w.flush()
        assert w.dropped > 0 and w.records + w.dropped == n
        assert w.buffered_bytes > 0  # still holding what the pipe would not take
        # Drain the pipe completely, then flush the rest: every accepted record arrives, in order, whole.
        os.set_blocking(r, False)
        chunks = []
        while True:
            try:
                chunks.append(os.read(r, 1 << 16))
            except BlockingIOError:
                if not w.buffered_bytes:
                    break
                w.flush()
        header, records = read_telemetry(b"".join(chunks))
        cycles = [x["cycle"] for x in records]
        assert len(cycles) == w.records
        assert cycles == sorted(cycles) and cycles[0] == 0
        assert all(x == record(x["cycle"]) for x in records)
        w.close(timeout_s=0.1)
    finally:
        os.close(r)


def test_bad_record_is_counted_not_raised():
    w = TelemetryWriter.in_memory(period_s=0.005, config=CONFIG)
    assert not w.append({"x": object()})
    assert w.pack_errors == 1 and w.dropped == 1
    assert w.append(record(1))
    assert read_telemetry(w.getvalue())[1] == [record(1)]


def test_reader_gone_is_counted_not_raised(alarm):
    r, wfd = os.pipe()
    w = TelemetryWriter.to_fd(wfd, period_s=0.005, config=CONFIG)
    os.close(r)
    w.append(record(0))
    assert w.flush() == 0
    assert w.write_errors == 1
    w.close()


def test_writer_process_round_trip(tmp_path, alarm):
    path = tmp_path / "sub" / "t.wtl"
    path.parent.mkdir()
    w = TelemetryWriter.to_process(path, period_s=0.005, config=CONFIG)
    for k in range(3000):
        w.append(record(k))
        if k % 10 == 0:
            w.flush()
    w.close()
    header, records = read_telemetry(path)
    assert header["config"] == CONFIG
    assert len(records) + w.dropped == 3000
    assert [x["cycle"] for x in records][:10] == list(range(10))
    assert w.dropped == 0  # 4 MiB of buffer holds this whole run even if the child lagged


def test_writer_process_reports_an_unwritable_path(tmp_path):
    with pytest.raises(WeldctlError, match="did not start: cannot open"):
        TelemetryWriter.to_process(tmp_path / "missing" / "t.wtl", period_s=0.005, config=CONFIG)


def test_close_step_finishes_the_file_without_waiting(tmp_path, alarm):
    """The daemon's stop: each close_step() returns at once; the file is complete once one returns True."""
    path = tmp_path / "t.wtl"
    w = TelemetryWriter.to_process(path, period_s=0.005, config=CONFIG, wait_ready=False)
    for k in range(2000):
        w.append(record(k))
        w.flush()
    steps = 1
    while not w.close_step():  # a blocking close would be done in the first call
        steps += 1
        time.sleep(0.005)
    assert not w.append(record(9999))  # refused once closing began
    assert steps > 1  # the child had to start, drain and exit after the first call returned
    assert w.error is None
    header, records = read_telemetry(path)
    assert [x["cycle"] for x in records] == list(range(2000))


def test_unready_writer_reports_an_unwritable_path_later(tmp_path, alarm):
    w = TelemetryWriter.to_process(tmp_path / "missing" / "t.wtl", period_s=0.005, config=CONFIG, wait_ready=False)
    w.append(record(0))
    while not w.close_step():
        time.sleep(0.005)
    assert "missing" in w.error and "cannot open" in w.error


def _close_all(writers, limit_s=30.0):
    end = time.monotonic() + limit_s
    done = [False] * len(writers)
    while not all(done) and time.monotonic() < end:
        done = [d or w.close_step() for d, w in zip(done, writers, strict=True)]
        time.sleep(0.002)
    return done


def test_service_writes_overlapping_files_through_one_child(tmp_path, alarm):
    """One service child, two files: the first still closing while the second records."""
    from weldctl.runtime.telemetry import TelemetryService

    svc = TelemetryService()
    try:
        pid = svc.child.pid
        a = TelemetryWriter.to_service(svc, tmp_path / "a.wtl", period_s=0.005, config=CONFIG)
        for k in range(1500):
            a.append(record(k))
            a.flush()
        assert not a.close_step()  # its CLOSE is only queued: the service has not answered yet
        b = TelemetryWriter.to_service(svc, tmp_path / "b.wtl", period_s=0.005, config={"other": 1})
        for k in range(700):
            b.append(record(10_000 + k))
            b.flush()
            a.close_step()
        assert _close_all([a, b]) == [True, True]
        assert a.error is None and b.error is None and svc.child.pid == pid  # no new process
        ha, ra = read_telemetry(tmp_path / "a.wtl")
        hb, rb = read_telemetry(tmp_path / "b.wtl")
        assert ha["config"] == CONFIG and hb["config"] == {"other": 1}
        assert [r["cycle"] for r in ra] == list(range(1500))
        assert [r["cycle"] for r in rb] == list(range(10_000, 10_700))
    finally:
        svc.close()
    assert svc.child.returncode == 0


def test_service_reports_an_unwritable_path_and_keeps_serving(tmp_path, alarm):
    from weldctl.runtime.telemetry import TelemetryService

    svc = TelemetryService()
    try:
        bad = TelemetryWriter.to_service(svc, tmp_path / "missing" / "t.wtl", period_s=0.005, config=CONFIG)
        bad.append(record(0))
        assert _close_all([bad]) == [True]
        assert "missing" in bad.error and "cannot open" in bad.error
        good = TelemetryWriter.to_service(svc, tmp_path / "t.wtl", period_s=0.005, config=CONFIG)
        good.append(record(1))
        assert _close_all([good]) == [True] and good.error is None
        assert [r["cycle"] for r in read_telemetry(tmp_path / "t.wtl")[1]] == [1]
    finally:
        svc.close()


def test_a_dead_service_is_an_error_not_a_hang(tmp_path, alarm):
    from weldctl.runtime.telemetry import TelemetryService

    svc = TelemetryService()
    w = TelemetryWriter.to_service(svc, tmp_path / "t.wtl", period_s=0.005, config=CONFIG)
    os.kill(svc.child.pid, signal.SIGKILL)
    end = time.monotonic() + 10
    while svc.error is None and time.monotonic() < end:
        w.append(record(0))
        w.flush()
        time.sleep(0.005)
    assert svc.error is not None and "telemetry service" in svc.error
    assert _close_all([w]) == [True] and w.error is not None
    svc.close()
