"""MCAP recordings: msgpack telemetry converted and read back with the `mcap` reader, the writer child's and the
lockstep file's .mcap paths, /tf composing to the robots' forward kinematics, `weldctl export` and `plot`."""

import json
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from weldctl.cli import main
from weldctl.runtime import mcap_log
from weldctl.runtime.telemetry import TelemetryService, TelemetryWriter, read_telemetry
from weldctl.schema import to_plain

CYCLES = 240
STATES = ("enabled", "moving", "ready", "engaging", "welding", "releasing")


def records(n: int, seed: int = 7, extra: bool = False) -> list[dict]:
    """Seeded records with the daemon's keys (and lockstep's truth columns when `extra`)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        r = {"t": i * 0.005, "cycle": 1000 + i, "state": STATES[i * len(STATES) // n], "t_mono": 5e4 + i * 0.005,
             "theta": float(rng.normal()), "k": i // 2, "q_cmd": rng.uniform(-1, 1, 18).tolist(),
             "q_fb": rng.uniform(-1, 1, 18).tolist(), "h_meas": rng.normal(0, 5, 12).tolist(),
             "h_int_des": [0.0, 0.0, 15.0, 0.0, 0.0, 0.0], "h_int": rng.normal(0, 1, 6).tolist(),
             "h_ext_des": rng.normal(0, 1, 6).tolist(), "h_ext": rng.normal(0, 1, 6).tolist(),
             "obj_err": rng.normal(0, 1e-3, 6).tolist(),
             "robot_err": [rng.normal(0, 1e-3, 6).tolist(), rng.normal(0, 1e-3, 6).tolist()],
             "arc": bool(i % 3), "compute_us": float(rng.uniform(50, 300))}
        if extra:
            r["h_int_true"] = rng.normal(0, 1, 6).tolist()
            r["tcp_pos_actual"] = rng.normal(0, 1, (3, 3)).tolist()
            r["torch_err_m"] = float(rng.uniform(0, 1e-3))
        out.append(r)
    return out


@pytest.fixture
def recording(tmp_path, cell):
    header_config = {"cell": to_plain(cell), "source": "daemon"}
    path = tmp_path / "run.msgpack"
    recs = records(CYCLES, extra=True)
    with TelemetryWriter.to_file(path, period_s=0.005, config=header_config) as w:
        for r in recs:
            assert w.append(r)
    return path, recs


def test_conversion_round_trip_counts_per_topic_and_values(recording, tmp_path):
    src, recs = recording
    out = tmp_path / "run.mcap"
    done = mcap_log.convert(src, out)
    assert done == {"records": CYCLES, "messages": 11 * CYCLES, "tf": True}
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        schemas = {summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
                   for c in summary.channels}
        first = {}
        log_times = []
        for _schema, channel, message in reader.iter_messages():
            first.setdefault(channel.topic, json.loads(message.data))
            if channel.topic == "/control/state":
                log_times.append(message.log_time)
    topics = {"/control/state", "/control/internal_wrench", "/control/external_wrench", "/control/correction",
              "/robot/transfer1/joints", "/robot/transfer2/joints", "/robot/welder/joints", "/ft/ft1/wrench",
              "/ft/ft2/wrench", "/record/other", "/tf"}
    assert counts == dict.fromkeys(topics, CYCLES)  # one message per topic per cycle recorded
    assert schemas["/tf"] == "foxglove.FrameTransforms" and schemas["/robot/welder/joints"] == "weldctl.JointState"
    assert log_times == [round(r["t"] * 1e9) for r in recs]
    r0 = recs[0]
    assert first["/robot/welder/joints"]["position"] == r0["q_fb"][12:18]
    assert first["/robot/transfer2/joints"]["command"] == r0["q_cmd"][6:12]
    assert first["/ft/ft2/wrench"]["torque"] == dict(zip("xyz", r0["h_meas"][9:12], strict=True))
    assert first["/control/internal_wrench"]["desired"]["force"]["z"] == 15.0
    assert len(first["/tf"]["transforms"]) == 3 * 9 + 1  # base, 6 joints, flange, tcp per robot; the workpiece
    # Read back: the very records that went in, float for float, and the header.
    header, back = mcap_log.read_mcap(out)
    assert header == read_telemetry(src)[0]
    assert back == recs


def test_tf_composes_to_each_robots_forward_kinematics(cell):
    frames = mcap_log._Frames(cell)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = rng.uniform(-1.5, 1.5, 18)
        tf = {t["child_frame_id"]: t for t in frames.transforms(q, 1, 2)}

        def world(frame, tf=tf):
            T = np.eye(4)
            while frame != "world":
                t = tf[frame]
                x, y, z, w = (t["rotation"][k] for k in "xyzw")
                M = np.eye(4)
                M[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                             [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                             [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
                M[:3, 3] = [t["translation"][k] for k in "xyz"]
                T = M @ T
                frame = t["parent_frame_id"]
            return T

        T_tcp = frames.kin.fk_tcp_world(q)[0]
        for i, r in enumerate(cell.robots):
            assert np.abs(world(f"{r.name}/tcp") - T_tcp[i]).max() < 1e-12
        T_flange1 = frames.kin.fk_flange_world(q)[0, 0]
        assert np.abs(world("workpiece") @ frames.kin.T_flange_obj[0] - T_flange1).max() < 1e-12


def test_to_file_with_an_mcap_path_writes_mcap(tmp_path, cell):
    """What `weldctl sim --record out.mcap` does (lockstep's write_telemetry goes through to_file)."""
    out = tmp_path / "sim.mcap"
    recs = records(50, seed=2)
    with TelemetryWriter.to_file(out, period_s=0.005, config={"cell": to_plain(cell)}) as w:
        for r in recs:
            w.append(r)
    assert mcap_log.is_mcap_file(out)
    assert mcap_log.topic_counts(out)["/tf"] == 50
    assert mcap_log.read_mcap(out)[1] == recs


def test_daemons_writer_child_writes_mcap_for_an_mcap_path(tmp_path, cell):
    """The daemon's `record` path: the TelemetryService child converts the stream; the cycle's side is unchanged."""
    svc = TelemetryService()
    try:
        a = TelemetryWriter.to_service(svc, tmp_path / "rec.mcap", period_s=0.005, config={"cell": to_plain(cell)})
        b = TelemetryWriter.to_service(svc, tmp_path / "rec.msgpack", period_s=0.005, config={})
        recs = records(400, seed=5)
        for r in recs:
            assert a.append(r) and b.append(r)
            a.flush()
            b.flush()
        deadline = time.monotonic() + 60
        while not (a.close_step() & b.close_step()):
            assert time.monotonic() < deadline, "the writer child did not finish the files"
            time.sleep(0.01)
        assert a.error is None and b.error is None
    finally:
        svc.close()
    assert mcap_log.read_mcap(tmp_path / "rec.mcap")[1] == recs
    assert read_telemetry(tmp_path / "rec.msgpack")[1] == recs
    assert set(mcap_log.topic_counts(tmp_path / "rec.mcap").values()) == {400}


def test_writer_child_reports_a_stream_that_is_not_telemetry(tmp_path):
    f = mcap_log.McapStreamFile(tmp_path / "x.mcap")
    with pytest.raises(OSError, match="weldctl telemetry header"):
        f.write(b"\x92\x01\x02")
    f.close()


def test_export_and_plot_commands(recording, tmp_path, capsys):
    src, _ = recording
    out = tmp_path / "cli.mcap"
    assert main(["export", str(src), "--mcap", str(out), "--no-tf"]) == 0
    assert f"{CYCLES} cycles, {10 * CYCLES} messages (no /tf)" in capsys.readouterr().out
    assert "/tf" not in mcap_log.topic_counts(out)
    assert main(["export", str(tmp_path / "missing.msgpack"), "--mcap", str(out)]) == 1
    assert mcap_log.read_any(out) == mcap_log.read_any(src)  # `weldctl plot` reads both formats alike
