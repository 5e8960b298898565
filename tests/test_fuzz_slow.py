"""Long hypothesis fuzzing (marked slow): CAN frames on master and drive, the IPC decoder and server, the config loader.

Together with `tests/test_optoforce.py::test_fuzz_ingest_long` (50 000 RDT datagram lists) these examples add up to
more than the 100 000 inputs issue 7 asks for; docs/SAFETY.md ("Robustness") lists the counts and wall times.
Run: `python -m pytest -m slow -q tests/test_fuzz_slow.py tests/test_optoforce.py::test_fuzz_ingest_long`.
Every test checks an oracle written independently of the code under test (expected counters, expected verdict),
not only "it did not raise".
"""

import os
import re
import shutil
import socket
import struct
import tempfile
from pathlib import Path

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from weldctl.config import load_cell
from weldctl.drivers.canopen import CanopenServoGroup
from weldctl.drivers.cia402 import DriveState, decode_state
from weldctl.errors import ConfigError
from weldctl.paths import CONFIG_DIR, DEFAULT_CELL
from weldctl.runtime.ipc import FRAME_HEADER, IpcServer, MalformedRequest, decode_request, encode_frame
from weldctl.sim.drive import CiA402Drive, DriveConfig

pytestmark = pytest.mark.slow

# Example counts, quoted in docs/SAFETY.md; with the 50 000 of the RDT parser they total 104 000.
N_MASTER = 15_000
N_DRIVE = 12_000
N_DECODER_BYTES = 10_000
N_DECODER_MAPS = 10_000
N_SERVER_STREAMS = 2_000
N_CONFIG = 5_000

# ----------------------------------------------------------------------------------------------- CAN: master
MASTER_NODES = (1, 2, 3)
MASTER_CPR = (1000.0, -2086085.0, 3.5)


def _frame_data():
    return st.one_of(
        st.binary(max_size=12),
        st.binary(min_size=6, max_size=6),  # TPDO1 size: statusword + position
        st.binary(min_size=8, max_size=8),  # EMCY size
        st.binary(min_size=1, max_size=1),  # heartbeat size
        st.none(),
        st.lists(st.integers(-5, 300), max_size=8),  # bytes(list) raises ValueError outside 0..255
    )


_master_ids = st.one_of(
    st.integers(min_value=-3, max_value=0x1FFFFFFF),
    st.sampled_from([0x180 + n for n in MASTER_NODES] + [0x080 + n for n in MASTER_NODES]
                    + [0x700 + n for n in MASTER_NODES] + [0x580 + n for n in MASTER_NODES]
                    + [0x000, 0x080, 0x184, 0x704, 0x7FF]),
    st.sampled_from(["0x181", 1.5, None]),  # not integers at all
)


def _master_oracle(frames):
    """Expected counters and final feedback, from CiA 301 / docs/PROTOCOLS.md framing alone."""
    counters = {"rx_frames": 0, "rx_malformed": 0, "rx_ignored": 0}
    pos = {}
    emcy = {}
    emcy_count = dict.fromkeys(MASTER_NODES, 0)
    nmt = {}
    for arb, data in frames:
        try:
            arb = int(arb)
        except (TypeError, ValueError):
            counters["rx_malformed"] += 1
            continue
        kinds = {0x180: "tpdo", 0x080: "emcy", 0x700: "hb", 0x580: "sdo"}
        kind = next((k for base, k in kinds.items() if arb - base in MASTER_NODES), None)
        if kind is None:
            counters["rx_ignored"] += 1
            continue
        try:
            payload = bytes(data)
        except (TypeError, ValueError):
            counters["rx_malformed"] += 1
            continue
        node = arb & 0x7F
        want = {"tpdo": 6, "emcy": 8, "hb": 1}.get(kind)
        if want is None:
            counters["rx_ignored"] += 1
        elif len(payload) != want:
            counters["rx_malformed"] += 1
        else:
            counters["rx_frames"] += 1
            if kind == "tpdo":
                pos[node] = (int.from_bytes(payload[:2], "little"), int.from_bytes(payload[2:], "little", signed=True))
            elif kind == "emcy":
                emcy[node] = payload[0] | payload[1] << 8
                emcy_count[node] += 1
            else:
                nmt[node] = payload[0]
    return counters, pos, emcy, emcy_count, nmt


@settings(max_examples=N_MASTER, deadline=None)
@given(frames=st.lists(st.tuples(_master_ids, _frame_data()), max_size=40))
def test_fuzz_master_ingest_counts_every_frame(frames):
    g = CanopenServoGroup("fuzz", "virtual", MASTER_NODES, MASTER_CPR)
    for arb, data in frames:
        g.ingest(arb, data, 1.0)
    counters, pos, emcy, emcy_count, nmt = _master_oracle(frames)
    assert {k: g.counters[k] for k in counters} == counters
    for i, node in enumerate(MASTER_NODES):
        if node in pos:
            sw, counts = pos[node]
            assert g.fb.statusword[i] == sw and g.fb.state[i] == int(decode_state(sw))
            assert g.fb.fault[i] == bool(sw & 0x08)
            assert g.fb.pos_fb_rad[i] == pytest.approx(counts / MASTER_CPR[i], rel=1e-12, abs=1e-12)
            assert g.fb.age_cycles[i] == 0
        if node in emcy:
            assert g.fb.last_emcy[i] == emcy[node]
        assert g.fb.emcy_count[i] == emcy_count[node]
        if node in nmt:
            assert g.fb.nmt_state[i] == nmt[node]


# ----------------------------------------------------------------------------------------------- CAN: drive
DRIVE_NID = 5


def _drive_frames():
    nid = DRIVE_NID
    plausible = st.sampled_from([0x000, 0x080, 0x200 + nid, 0x300 + nid, 0x600 + nid, 0x700 + 0x7F, 0x700 + nid,
                                 0x180 + nid, 0x580 + nid, 0x601, 0x7E5])
    ids = st.one_of(plausible, st.integers(min_value=-5, max_value=0x1FFFFFFF), st.sampled_from([None, "x", 2.5]))
    sdo = st.builds(lambda cmd, idx, sub, val: bytes([cmd]) + struct.pack("<HB", idx, sub) + val,
                    st.sampled_from([0x2F, 0x2B, 0x27, 0x23, 0x40, 0x22, 0x80, 0x60, 0x00, 0xFF]),
                    st.sampled_from([0x6040, 0x6060, 0x6007, 0x605A, 0x1017, 0x1016, 0x1006, 0x1400, 0x1600,
                                     0x1800, 0x1A00, 0x60C2, 0x6085, 0x1000, 0x1234]),
                    st.integers(0, 5), st.binary(min_size=4, max_size=4))
    nmt = st.builds(lambda cs, node: bytes([cs, node]), st.sampled_from([0x01, 0x02, 0x80, 0x81, 0x82, 0x07]),
                    st.sampled_from([0, nid, 1, 200]))
    rpdo = st.builds(lambda cw, target: struct.pack("<Hi", cw, target),
                     st.sampled_from([0x00, 0x02, 0x06, 0x07, 0x0F, 0x80, 0x1F, 0xFFFF]),
                     st.integers(-(2**31), 2**31 - 1))
    data = st.one_of(st.binary(max_size=12), sdo, nmt, rpdo, st.just(b""), st.none(), st.just("text"))
    return st.lists(st.tuples(ids, data, st.floats(0.0, 0.05)), max_size=40)


def _drive_accepts(frame) -> bool:
    arb, data, _ = frame
    if data is None or isinstance(data, str) or not isinstance(arb, int | float):
        return False
    return 0 <= int(arb) <= 0x7FF and len(bytes(data)) <= 8


def _enabled_drive():
    """A drive taken to OPERATION ENABLED in CSP by hand, the way the master does it."""
    d = CiA402Drive(DRIVE_NID, DriveConfig())
    t = 0.0
    d.step(t)
    d.on_frame(0x600 + DRIVE_NID, bytes([0x2F, 0x60, 0x60, 0x00, 8, 0, 0, 0]), t)
    d.on_frame(0x000, bytes([0x01, DRIVE_NID]), t)
    for cw in (0x06, 0x07, 0x0F, 0x0F):
        d.on_frame(0x200 + DRIVE_NID, struct.pack("<Hi", cw, 0), t)
        d.on_frame(0x080, b"", t)
        t += 0.005
        d.step(t)
    assert d.state is DriveState.OPERATION_ENABLED
    return d, t


@settings(max_examples=N_DRIVE, deadline=None)
@given(frames=_drive_frames(), operational=st.booleans())
def test_fuzz_drive_frames_never_raise_and_stay_coherent(frames, operational):
    if operational:
        d, t = _enabled_drive()
    else:
        d, t = CiA402Drive(DRIVE_NID, DriveConfig()), 0.0
        d.step(t)
    before = {k: d.counters[k] for k in ("rx_frames", "rx_ignored", "rx_malformed", "rx_lost")}
    for arb, data, dt in frames:
        d.on_frame(arb, data, t)
        t += dt
        for out_arb, out_data in d.step(t):
            # Everything the drive sends is a well-formed standard frame from its own node id.
            assert 0 <= out_arb <= 0x7FF and out_arb & 0x7F == DRIVE_NID and len(out_data) <= 8
        assert isinstance(d.state, DriveState)
    after = {k: d.counters[k] for k in ("rx_frames", "rx_ignored", "rx_malformed", "rx_lost")}
    # A frame of the wrong types is malformed, one outside 11 bits / 8 bytes ignored, every other one received
    # (and then perhaps also counted malformed or ignored by its protocol handler).
    assert after["rx_frames"] - before["rx_frames"] == sum(map(_drive_accepts, frames))
    assert sum(after.values()) - sum(before.values()) >= len(frames)
    if d.state is not DriveState.UNKNOWN:
        assert decode_state(d.statusword) is d.state


# ----------------------------------------------------------------------------------------------- IPC decoder
def _valid_frame_bodies():
    return st.builds(lambda rid, cmd, args: msgpack.packb({"id": rid, "cmd": cmd, "args": args}, use_bin_type=True),
                     st.integers(-(2**63), 2**64 - 1), st.text(min_size=1, max_size=8),
                     st.dictionaries(st.text(max_size=4), st.integers(-(2**63), 2**63 - 1) | st.text(max_size=4),
                                     max_size=3))


def _mutated(body_and_edits):
    body, edits = body_and_edits
    b = bytearray(body)
    for pos, byte, op in edits:
        if not b:
            b.append(byte)
            continue
        i = pos % len(b)
        if op == 0:
            b[i] = byte
        elif op == 1:
            b.insert(i, byte)
        else:
            del b[i]
    return bytes(b)


_mutations = st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255), st.integers(0, 2)), max_size=4)


@settings(max_examples=N_DECODER_BYTES, deadline=None)
@given(body=st.one_of(st.binary(max_size=96), st.tuples(_valid_frame_bodies(), _mutations).map(_mutated)),
       max_items=st.integers(0, 16), max_depth=st.integers(0, 6))
def test_fuzz_decoder_bytes_yield_a_request_or_malformed(body, max_items, max_depth):
    try:
        rid, cmd, args = decode_request(body, max_items=max_items, max_depth=max_depth)
    except MalformedRequest as exc:
        assert exc.request_id is None or type(exc.request_id) is int
        return
    assert type(rid) is int and -(2**63) <= rid < 2**64
    assert isinstance(cmd, str) and 0 < len(cmd) <= 64
    assert isinstance(args, dict) and all(isinstance(k, str) for k in args)
    assert msgpack.unpackb(body, raw=False) == {"id": rid, "cmd": cmd, "args": args}


_leaf = (st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=6)
         | st.binary(max_size=6) | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=4)))
_key = st.text(max_size=4) | st.binary(max_size=3) | st.integers(-3, 3)
_tree = st.recursive(_leaf, lambda c: st.lists(c, max_size=6) | st.dictionaries(_key, c, max_size=6),
                     max_leaves=16)
_top_value = st.one_of(_tree, st.integers(-(2**63), 2**64 - 1), st.text(min_size=1, max_size=70),
                       st.dictionaries(_key, _tree, max_size=6))


def _shape_ok(obj, max_items):
    """msgpack limits the oracle expects: every container within max_items, map keys str or bytes, no ext."""
    if isinstance(obj, msgpack.ExtType):
        return False
    if isinstance(obj, list):
        return len(obj) <= max_items and all(_shape_ok(v, max_items) for v in obj)
    if isinstance(obj, dict):
        return (len(obj) <= max_items and all(isinstance(k, str | bytes) for k in obj)
                and all(_shape_ok(v, max_items) for v in obj.values()))
    return True


def _depth(obj):
    """Container nesting depth: a scalar 0, an empty or flat container 1."""
    if isinstance(obj, dict):
        return 1 + max((_depth(v) for v in obj.values()), default=0)
    if isinstance(obj, list):
        return 1 + max((_depth(v) for v in obj), default=0)
    return 0


@settings(max_examples=N_DECODER_MAPS, deadline=None)
@given(obj=st.one_of(_tree, st.dictionaries(st.sampled_from(["id", "cmd", "args", "x"]), _top_value, max_size=4)),
       max_items=st.integers(1, 8), max_depth=st.integers(0, 5))
def test_fuzz_decoder_limits_on_structured_messages(obj, max_items, max_depth):
    body = msgpack.packb(obj, use_bin_type=True)
    valid = (isinstance(obj, dict) and _shape_ok(obj, max_items) and set(obj) == {"id", "cmd", "args"}
             and type(obj["id"]) is int and isinstance(obj["cmd"], str) and 0 < len(obj["cmd"]) <= 64
             and isinstance(obj["args"], dict) and all(isinstance(k, str) for k in obj["args"])
             and _depth(obj["args"]) <= max_depth)
    try:
        rid, cmd, args = decode_request(body, max_items=max_items, max_depth=max_depth)
    except MalformedRequest:
        assert not valid, f"valid request refused: {obj!r} (items {max_items}, depth {max_depth})"
        return
    assert valid, f"invalid request accepted: {obj!r} (items {max_items}, depth {max_depth})"
    assert (rid, cmd, args) == (obj["id"], obj["cmd"], obj["args"])


# ----------------------------------------------------------------------------------------------- IPC server
SERVER_MAX_MESSAGE = 512


class _ServerRig:
    """One real IpcServer on a Unix socket, reused across examples (a fixture per example would be too slow)."""

    def __init__(self):
        self.dir = tempfile.mkdtemp(prefix="weldctl-fuzz-")
        self.srv = IpcServer(Path(self.dir) / "f.sock", {"status": lambda a: "idle", "echo": lambda a: a},
                             max_clients=4, max_message_bytes=SERVER_MAX_MESSAGE, max_output_bytes=1 << 16)
        self.srv.open()

    def pump(self, n=3):
        for _ in range(n):
            self.srv.poll(0.01)

    def connect(self):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(2.0)
        s.connect(os.fspath(self.srv.path))
        return s

    def close(self):
        self.srv.close()
        shutil.rmtree(self.dir, ignore_errors=True)


@pytest.fixture(scope="module")
def rig():
    r = _ServerRig()
    yield r
    r.close()


def _stream_oracle(stream: bytes) -> dict:
    """What the server must count for this byte stream: frames split by their 4-byte length, the first length
    above the limit ends the connection, an incomplete tail is never decoded."""
    out = {"requests": 0, "malformed": 0, "oversized": 0}
    i = 0
    while len(stream) - i >= FRAME_HEADER.size:
        (n,) = FRAME_HEADER.unpack_from(stream, i)
        if n > SERVER_MAX_MESSAGE:
            out["oversized"] += 1
            break
        if len(stream) - i - FRAME_HEADER.size < n:
            break
        try:
            decode_request(stream[i + FRAME_HEADER.size:i + FRAME_HEADER.size + n])
            out["requests"] += 1
        except MalformedRequest:
            out["malformed"] += 1
        i += FRAME_HEADER.size + n
    return out


_piece = st.one_of(
    st.binary(min_size=1, max_size=24),
    st.builds(lambda rid: encode_frame({"id": rid, "cmd": "status", "args": {}}), st.integers(0, 2**32)),
    st.builds(lambda body: FRAME_HEADER.pack(len(body)) + body, st.binary(max_size=32)),  # framed garbage
    st.builds(FRAME_HEADER.pack, st.integers(SERVER_MAX_MESSAGE + 1, 2**32 - 1)),  # oversized length
    st.builds(lambda f, cut: f[:cut], st.just(encode_frame({"id": 1, "cmd": "echo", "args": {"k": "v" * 20}})),
              st.integers(1, 30)),  # half-sent frame
)


@settings(max_examples=N_SERVER_STREAMS, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(pieces=st.lists(_piece, min_size=1, max_size=6))
def test_fuzz_server_byte_streams_are_counted_and_it_keeps_serving(rig, pieces):
    srv = rig.srv
    before = dict(srv.counters)
    s = rig.connect()
    for piece in pieces:
        try:
            s.sendall(piece)
        except OSError:
            break  # the server hung up after an oversized length: the oracle stops there too
        rig.pump(1)
    rig.pump(2)
    s.close()
    rig.pump(2)
    want = _stream_oracle(b"".join(pieces))
    got = {k: srv.counters[k] - before[k] for k in want}
    assert got == want
    assert srv.counters["internal_errors"] == 0 and srv.n_clients == 0
    good = rig.connect()
    good.sendall(encode_frame({"id": 7, "cmd": "status", "args": {}}))
    rig.pump(2)
    (n,) = FRAME_HEADER.unpack(good.recv(4, socket.MSG_WAITALL))
    assert msgpack.unpackb(good.recv(n, socket.MSG_WAITALL)) == {"id": 7, "ok": True, "result": "idle"}
    good.close()
    rig.pump(2)


# ----------------------------------------------------------------------------------------------- config loader
CELL_LINES = DEFAULT_CELL.read_text().splitlines()
_VALUE_LINES = [i for i, line in enumerate(CELL_LINES) if re.match(r"\s*[A-Za-z_][\w]*\s*=", line)]
_TOML_VALUES = st.one_of(
    st.sampled_from(["0", "-1", "1e400", "nan", "-inf", "inf", "0x10", "1_000", "true", "false", '""', '"can9"',
                     "[]", "[1, 2]", "[1, 2, 3, 4, 5, 6]", '["a"]', "{}", "{ x = 1 }", "1979-05-27T07:32:00Z",
                     "[[1], [2]]", "'''raw'''", '"\\u00e9"', "0.0", "1e-300", "99999999999999999999", "-0.0",
                     "[nan, 1, 2, 3, 4, 5]", "[1.0, 2.0, 3.0, 4.0, 5.0, 1e9]"]),
    st.integers(-(2**64), 2**64).map(str),
    st.floats(allow_nan=False).map(repr),
    st.text(alphabet=st.characters(codec="utf-8"), max_size=12),
)
_TOML_JUNK = st.sampled_from(["[", "]", "[[", "=", '"', "'", "#", "\n", "\t", ",", "{", "}", ".", "\\", "\x00",
                              "[scheduler]", "[[robots]]", "[robots.drive]", "[safety]", "name = \"x\"",
                              "source = \"x\"", "base_dir = \"/\"", "\ufeff", "é"])
# (operation, line index, payload): operations on whole lines keep most of the file parseable, so most
# examples reach the schema checks rather than stopping at the TOML parser.
_config_edit = st.tuples(
    st.sampled_from(["value", "value", "value", "delete", "duplicate", "rename", "junk", "truncate", "swap"]),
    st.integers(0, 10_000), st.one_of(_TOML_VALUES, _TOML_JUNK))


def _apply(edits) -> str:
    lines = list(CELL_LINES)
    for op, pos, payload in edits:
        if not lines:
            lines.append(payload)
            continue
        if op == "value":
            i = _VALUE_LINES[pos % len(_VALUE_LINES)] if len(lines) == len(CELL_LINES) else pos % len(lines)
            key, sep, _ = lines[i].partition("=")
            lines[i] = f"{key}= {payload}" if sep else payload
        elif op == "delete":
            del lines[pos % len(lines)]
        elif op == "duplicate":
            i = pos % len(lines)
            lines.insert(i, lines[i])
        elif op == "rename":
            i = pos % len(lines)
            key, sep, rest = lines[i].partition("=")
            lines[i] = f"{key.strip()}_x ={rest}" if sep else lines[i] + "_x"
        elif op == "junk":
            i = pos % len(lines)
            cut = pos % (len(lines[i]) + 1)
            lines[i] = lines[i][:cut] + payload + lines[i][cut:]
        elif op == "truncate":
            lines = lines[:pos % len(lines)]
        else:
            i, j = pos % len(lines), (pos // 7) % len(lines)
            lines[i], lines[j] = lines[j], lines[i]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def config_dir():
    d = Path(tempfile.mkdtemp(prefix="weldctl-cfgfuzz-"))
    (d / "robots").symlink_to(CONFIG_DIR / "robots", target_is_directory=True)
    yield d
    shutil.rmtree(d, ignore_errors=True)


# Every ConfigError starts with the file, then says where: "not valid TOML: ... (at line L, column C)", or the
# dotted key (any TOML key, quoted ones included) followed by what is wrong with it ("= 0.5 must be ...",
# "is missing", "is not a known key", "has 5 values, ...", "must be a table").
_ERROR = re.compile(r"^(?P<file>[^:]+): (not valid TOML: .+|(?P<key>[^\s=][^\n]*?) "
                    r"(= |has |is |must |names |roles |robots |robot ).*)$", re.S)


@settings(max_examples=N_CONFIG, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(edits=st.lists(_config_edit, min_size=1, max_size=4), raw=st.booleans(), raw_bytes=st.binary(max_size=3))
def test_fuzz_config_loader_fails_only_with_a_located_config_error(config_dir, edits, raw, raw_bytes):
    text = _apply(edits)
    path = config_dir / "cell.toml"
    data = text.encode()
    if raw:  # a few stray bytes (perhaps not UTF-8) somewhere in the file
        cut = len(raw_bytes) * 997 % (len(data) + 1)
        data = data[:cut] + raw_bytes + data[cut:]
    path.write_bytes(data)
    try:
        cell = load_cell(path)
    except ConfigError as exc:
        m = _ERROR.match(str(exc))
        assert m and m.group("file") == str(path), f"unlocated config error: {exc}"
        return
    assert cell.source == str(path) and len(cell.robots) >= 1
