"""The daemon's msgpack control socket: framing transcripts, hostile clients, limits, and a decoder fuzz."""

import os
import socket
import stat
import struct
import threading

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from weldctl.errors import WeldctlError
from weldctl.runtime.ipc import IpcClient, IpcServer, MalformedRequest, decode_request, encode_frame


def _handlers():
    def fail(args):
        raise WeldctlError("robot2 not homed")

    def boom(args):
        raise ZeroDivisionError("division by zero")

    return {
        "status": lambda args: "idle",
        "echo": lambda args: args,
        "fail": fail,
        "boom": boom,
        "big": lambda args: "x" * int(args.get("n", 8192)),
    }


@pytest.fixture
def server(tmp_path):
    srv = IpcServer(tmp_path / "run" / "weldctl.sock", _handlers(), max_clients=3, max_message_bytes=1024,
                    max_output_bytes=65536)
    srv.open()
    yield srv
    srv.close()


def pump(srv, n=5, budget_s=0.01):
    for _ in range(n):
        srv.poll(budget_s)


def connect(srv):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(2.0)
    s.connect(os.fspath(srv.path))
    return s


def recv_exact(s, n):
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise EOFError(f"closed after {len(buf)} of {n} bytes")
        buf += chunk
    return buf


def recv_frame(s, srv):
    pump(srv)
    (n,) = struct.unpack(">I", recv_exact(s, 4))
    return msgpack.unpackb(recv_exact(s, n), raw=False)


def assert_closed(s, srv):
    pump(srv)
    s.settimeout(2.0)
    assert s.recv(1) == b""


def request(rid, cmd, **args):
    return encode_frame({"id": rid, "cmd": cmd, "args": args})


def test_byte_transcript_of_one_request_and_reply(server):
    s = connect(server)
    req = bytes.fromhex("00000016 83 a2 6964 01 a3 636d64 a6 737461747573 a4 61726773 80")
    assert req == request(1, "status")
    s.sendall(req)
    pump(server)
    reply = recv_exact(s, 4 + 0x15)
    # {"id": 1, "ok": true, "result": "idle"}
    assert reply == bytes.fromhex("00000015 83 a2 6964 01 a2 6f6b c3 a6 726573756c74 a4 69646c65")
    assert server.counters["requests"] == 1 and server.counters["responses"] == 1


def test_socket_file_mode_and_parent(server):
    st_ = os.stat(server.path)
    assert stat.S_ISSOCK(st_.st_mode)
    assert stat.S_IMODE(st_.st_mode) == 0o660
    assert server.path.parent.is_dir()


def test_client_round_trip_and_errors(server):
    stop = threading.Event()

    def serve():
        while not stop.is_set():
            server.poll(0.001)

    t = threading.Thread(target=serve)
    t.start()
    try:
        with IpcClient(server.path, timeout_s=2.0) as client:
            assert client.call("status") == "idle"
            assert client.call("echo", a=1, b=[1.5, "x"], c={"d": None}) == {"a": 1, "b": [1.5, "x"],
                                                                             "c": {"d": None}}
            with pytest.raises(WeldctlError, match="robot2 not homed"):
                client.call("fail")
            with pytest.raises(WeldctlError, match="internal error in 'boom': ZeroDivisionError"):
                client.call("boom")
            with pytest.raises(WeldctlError, match="unknown command 'nope'"):
                client.call("nope")
            assert client.call("status") == "idle"  # the same connection goes on after errors
    finally:
        stop.set()
        t.join()
    assert server.counters["handler_errors"] == 1
    assert server.counters["internal_errors"] == 1


def test_client_reports_absent_daemon(tmp_path):
    with pytest.raises(WeldctlError, match="is `weldctl daemon` running"):
        IpcClient(tmp_path / "none.sock", timeout_s=0.2).call("status")


def test_client_times_out(tmp_path):
    srv = IpcServer(tmp_path / "w.sock", _handlers())
    srv.open()  # never polled
    try:
        with pytest.raises(WeldctlError, match="no reply .* within 0.2 s"):
            IpcClient(srv.path, timeout_s=0.2).call("status")
    finally:
        srv.close()


@pytest.mark.parametrize(
    "body, error, rid",
    [
        (b"\xc1", "malformed msgpack", None),  # 0xc1 is never used in msgpack
        (b"", "malformed msgpack", None),
        (msgpack.packb([1, "status", {}]), "must be a map", None),
        (msgpack.packb({"id": "1", "cmd": "status", "args": {}}), "id must be an integer", None),
        (msgpack.packb({"id": True, "cmd": "status", "args": {}}), "id must be an integer", None),
        (msgpack.packb({"id": 7, "cmd": 3, "args": {}}), "cmd must be a string", 7),
        (msgpack.packb({"id": 7, "cmd": "status", "args": [1]}), "args must be a map", 7),
        (msgpack.packb({"id": 7, "cmd": "status"}), "args must be a map", 7),
        (msgpack.packb({"id": 7, "cmd": "status", "args": {}, "x": 1}), "unknown request key", 7),
        (msgpack.packb({"id": 7, "cmd": "status", "args": {"a": [[[[[[[[[1]]]]]]]]]}}), "nest deeper", 7),
        (msgpack.packb({"id": 7, "cmd": "status", "args": {}}) + b"\x00", "malformed msgpack", None),
        (msgpack.packb({1: 2}), "malformed msgpack", None),  # strict_map_key: only str keys
        (msgpack.packb({"id": 7, "cmd": "s", "args": {"t": msgpack.ExtType(5, b"abc")}}), "malformed", None),
    ],
)
def test_malformed_requests_get_an_error_reply_and_the_connection_lives(server, body, error, rid):
    s = connect(server)
    s.sendall(struct.pack(">I", len(body)) + body)
    reply = recv_frame(s, server)
    assert reply["ok"] is False and error in reply["error"] and reply["id"] == rid
    s.sendall(request(2, "status"))
    assert recv_frame(s, server) == {"id": 2, "ok": True, "result": "idle"}
    assert server.counters["malformed"] == 1


@pytest.mark.parametrize("prefix", [b"\xff\xff\xff\xff", b"GET / HTTP/1.1\r\nHost: x\r\n\r\n",
                                    struct.pack(">I", 1025) + b"\x80"])
def test_oversized_length_or_garbage_gets_an_error_then_disconnect(server, prefix):
    s = connect(server)
    s.sendall(prefix)
    reply = recv_frame(s, server)
    assert reply["ok"] is False and "above limit 1024" in reply["error"] and reply["id"] is None
    assert_closed(s, server)
    assert server.counters["oversized"] == 1 and server.counters["disconnects"] == 1
    good = connect(server)
    good.sendall(request(3, "status"))
    assert recv_frame(good, server)["result"] == "idle"


def test_half_sent_frame_is_buffered_until_complete(server):
    s = connect(server)
    frame = request(4, "echo", k="v")
    s.sendall(frame[:3])
    pump(server)
    s.sendall(frame[3:9])
    pump(server)
    s.setblocking(False)
    with pytest.raises(BlockingIOError):
        s.recv(1)
    s.setblocking(True)
    s.sendall(frame[9:] + request(5, "status"))  # the tail and a whole second frame in one write
    assert recv_frame(s, server) == {"id": 4, "ok": True, "result": {"k": "v"}}
    assert recv_frame(s, server) == {"id": 5, "ok": True, "result": "idle"}


def test_client_that_shuts_down_its_side_still_gets_its_answer(server):
    s = connect(server)
    s.sendall(request(6, "status"))
    s.shutdown(socket.SHUT_WR)
    assert recv_frame(s, server)["id"] == 6
    assert_closed(s, server)


def test_too_many_clients_are_accepted_told_and_closed(server):
    held = [connect(server) for _ in range(3)]
    pump(server)
    extra = connect(server)
    reply = recv_frame(extra, server)
    assert reply == {"id": None, "ok": False, "error": "too many clients (limit 3)"}
    assert_closed(extra, server)
    assert server.counters["rejected"] == 1 and server.n_clients == 3
    held[0].sendall(request(7, "status"))
    assert recv_frame(held[0], server)["result"] == "idle"
    held[1].close()
    pump(server)
    late = connect(server)  # a freed slot is usable again
    late.sendall(request(8, "status"))
    assert recv_frame(late, server)["result"] == "idle"


def test_client_that_never_reads_is_capped_then_dropped(server):
    s = connect(server)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    frame = request(9, "big", n=900)
    for _ in range(40):
        for _ in range(50):
            s.sendall(frame)
        pump(server, n=3)
        if server.counters["output_overflows"]:
            break
    assert server.counters["output_overflows"] == 1
    assert server.counters["disconnects"] == 1
    good = connect(server)
    good.sendall(request(10, "status"))
    assert recv_frame(good, server)["result"] == "idle"
    assert server.counters["internal_errors"] == 0


def test_budget_leaves_the_rest_for_the_next_poll(tmp_path):
    ticks = [0]

    def clock_ns():
        ticks[0] += 1000  # every clock read costs 1 us of fake time
        return ticks[0]

    srv = IpcServer(tmp_path / "b.sock", _handlers(), clock_ns=clock_ns)
    srv.open()
    try:
        s = connect(srv)
        srv.poll(1.0)  # accept
        s.sendall(b"".join(request(i, "status") for i in range(20)))
        first = srv.poll(10e-6)
        assert 0 < first < 20
        total = first
        for _ in range(40):
            total += srv.poll(10e-6)
        assert total == 20
        ids = [recv_frame(s, srv)["id"] for _ in range(20)]
        assert ids == list(range(20))  # in order, none lost across budget boundaries
    finally:
        srv.close()


def test_stale_socket_is_replaced_live_or_foreign_path_is_refused(tmp_path):
    path = tmp_path / "s.sock"
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    dead.bind(os.fspath(path))
    dead.close()  # the file stays behind, as after a crash
    srv = IpcServer(path, _handlers())
    srv.open()
    with pytest.raises(WeldctlError, match="served by a running process"):
        IpcServer(path, _handlers()).open()
    srv.close()
    assert not path.exists()
    path.write_text("not a socket")
    with pytest.raises(WeldctlError, match="is not a socket"):
        IpcServer(path, _handlers()).open()
    assert path.read_text() == "not a socket"


def test_unserialisable_result_is_an_internal_error_reply(server):
    server.register("obj", lambda args: object())
    s = connect(server)
    s.sendall(request(11, "obj"))
    reply = recv_frame(s, server)
    assert reply["id"] == 11 and not reply["ok"] and "not serialisable" in reply["error"]
    s.sendall(request(12, "status"))
    assert recv_frame(s, server)["result"] == "idle"


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=8)
    | st.binary(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=4), children, max_size=4),
    max_leaves=20,
)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_decoder_on_arbitrary_bytes(body):
    try:
        rid, cmd, args = decode_request(body)
    except MalformedRequest:
        return
    assert type(rid) is int and isinstance(cmd, str) and isinstance(args, dict)


@settings(max_examples=300, deadline=None)
@given(st.dictionaries(st.sampled_from(["id", "cmd", "args", "x"]), msgpack_values, max_size=4))
def test_fuzz_decoder_on_structured_maps(obj):
    body = msgpack.packb(obj, use_bin_type=True)
    valid = (set(obj) == {"id", "cmd", "args"} and type(obj["id"]) is int and isinstance(obj["cmd"], str)
             and 0 < len(obj["cmd"]) <= 64 and isinstance(obj["args"], dict))
    try:
        rid, cmd, args = decode_request(body)
    except MalformedRequest:
        assert not valid
        return
    assert valid and (rid, cmd, args) == (obj["id"], obj["cmd"], obj["args"])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chunks=st.lists(st.binary(min_size=1, max_size=40), min_size=1, max_size=5))
def test_fuzz_server_never_raises_and_keeps_serving(server, chunks):
    s = connect(server)
    for chunk in chunks:
        try:
            s.sendall(chunk)
        except OSError:
            break  # the server already hung up on this client
        pump(server, n=2)
    s.close()
    pump(server, n=2)
    good = connect(server)
    good.sendall(request(99, "status"))
    assert recv_frame(good, server) == {"id": 99, "ok": True, "result": "idle"}
    good.close()
    pump(server, n=2)
    assert server.counters["internal_errors"] == 0


# ------------------------------------------------------------------------------------------------ fairness
HANDLER_COST_NS = 50_000  # virtual time one request costs: a 300 us budget serves six per poll
FAIR_BUDGET_S = 300e-6


class VirtualClock:
    """The server's clock: advances only when a handler runs (HANDLER_COST_NS each)."""

    def __init__(self):
        self.t_ns = 0

    def __call__(self) -> int:
        return self.t_ns

    def handlers(self):
        def status(args):
            self.t_ns += HANDLER_COST_NS
            return "idle"

        return {"status": status}


def _try_frame(s, buf: bytearray):
    """One reply frame if a whole one has arrived (non-blocking), else None."""
    s.setblocking(False)
    try:
        while True:
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    except BlockingIOError:
        pass
    finally:
        s.setblocking(True)
    if len(buf) >= 4:
        (n,) = struct.unpack_from(">I", buf)
        if len(buf) >= 4 + n:
            body = bytes(buf[4:4 + n])
            del buf[:4 + n]
            return msgpack.unpackb(body, raw=False)
    return None


def quiet_client_under_flood(tmp_path, server_cls=IpcServer, n_clients=100, n_flood=3000) -> dict:
    """n_clients connected; one pipelines n_flood status requests; a quiet one then asks once, and later all
    the idle ones ask once. Polls (cycles) until each is answered, on the virtual clock."""
    clock = VirtualClock()
    srv = server_cls(tmp_path / "fair.sock", clock.handlers(), max_clients=n_clients + 4, clock_ns=clock)
    srv.open()
    socks = []
    try:
        for _ in range(n_clients):
            socks.append(connect(srv))
            srv.poll(FAIR_BUDGET_S)
        for _ in range(3):
            srv.poll(FAIR_BUDGET_S)
        assert srv.n_clients == n_clients
        flooder, quiet, idle = socks[0], socks[1], socks[2:]
        flooder.sendall(b"".join(request(i, "status") for i in range(n_flood)))
        for _ in range(5):
            srv.poll(FAIR_BUDGET_S)
        quiet.sendall(request(1, "status"))
        buf, polls_quiet = bytearray(), 0
        while polls_quiet < 2000:
            srv.poll(FAIR_BUDGET_S)
            polls_quiet += 1
            reply = _try_frame(quiet, buf)
            if reply is not None:
                assert reply == {"id": 1, "ok": True, "result": "idle"}
                break
        for i, s in enumerate(idle):
            s.sendall(request(100 + i, "status"))
        bufs = [bytearray() for _ in idle]
        pending, polls_all = set(range(len(idle))), 0
        while pending and polls_all < 5000:
            srv.poll(FAIR_BUDGET_S)
            polls_all += 1
            for i in list(pending):
                reply = _try_frame(idle[i], bufs[i])
                if reply is not None:
                    assert reply["id"] == 100 + i and reply["ok"]
                    pending.discard(i)
        flood_buf, flood_ids = bytearray(), []
        for _ in range(5000):
            while (reply := _try_frame(flooder, flood_buf)) is not None:
                flood_ids.append(reply["id"])
            if len(flood_ids) == n_flood:
                break
            srv.poll(FAIR_BUDGET_S)
        return {"polls_quiet": polls_quiet, "polls_all_idle": polls_all, "idle_unanswered": len(pending),
                "flood_in_order": flood_ids == list(range(n_flood)), "requests": srv.counters["requests"],
                "internal_errors": srv.counters["internal_errors"]}
    finally:
        for s in socks:
            s.close()
        srv.close()


def test_a_quiet_client_is_answered_within_two_polls_while_another_floods(tmp_path):
    """Round-robin across clients: the flood's backlog of thousands costs a quiet client one frame's wait, and
    the 98 others asking at once are all answered in the polls their own requests need (two turns per frame
    each: theirs and the flooder's), long before the flood is through; the flood is still answered, in order."""
    out = quiet_client_under_flood(tmp_path)
    per_poll = round(FAIR_BUDGET_S * 1e9 / HANDLER_COST_NS)
    assert out["polls_quiet"] <= 2, out
    assert out["idle_unanswered"] == 0 and out["polls_all_idle"] <= -(-2 * 98 // per_poll) + 2, out
    assert out["flood_in_order"] and out["requests"] == 3000 + 1 + 98 and out["internal_errors"] == 0, out


def test_one_client_gets_at_most_max_frames_per_poll(tmp_path):
    srv = IpcServer(tmp_path / "cap.sock", _handlers(), max_frames_per_poll=5)
    srv.open()
    try:
        s = connect(srv)
        srv.poll(1.0)
        s.sendall(b"".join(request(i, "status") for i in range(23)))
        served = [srv.poll(1.0) for _ in range(6)]
        assert served == [5, 5, 5, 5, 3, 0]  # the unparsed rest carried over, nothing lost
        assert [recv_frame(s, srv)["id"] for _ in range(23)] == list(range(23))
    finally:
        srv.close()
