"""Every file weldctl reads fails clearly when damaged: plan directories (plan.npz, approach.npz, plan.json),
telemetry files, F/T calibration files, cell and scenario TOML. Truncated, empty, of the wrong kind, from
another version, or with bytes changed: one line naming the file and what is wrong (WeldctlError, exit 1 or 2
from the command line), never a traceback.

A seeded fuzz over truncations and byte flips of a valid file of each kind (a fast one here, a larger one in
the slow suite), then the command-line tools on damaged files, each as a user runs them.
"""

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from weldctl.commands.plot import FIGURES, check_fields
from weldctl.config import load_cell
from weldctl.errors import WeldctlError
from weldctl.paths import DEFAULT_CELL
from weldctl.planning.plan import Plan
from weldctl.runtime.calibrate import load_calibration, models_from_plain, save_calibration
from weldctl.runtime.telemetry import TelemetryWriter, read_telemetry
from weldctl.scenario import SCENARIO_DIR, load_scenario

N_SAMPLES = 12


def synthetic_plan() -> Plan:
    """A small plan with the shapes and kinds `weldctl plan` writes (3 robots, 18 axes)."""
    n = N_SAMPLES
    eye = np.eye(4)
    return Plan(t=np.linspace(0.0, 1.0, n), theta=np.linspace(0.0, 6.0, n), q=np.zeros((n, 18)),
                T_workpiece_world=np.tile(eye, (n, 1, 1)), T_base_world=np.tile(eye, (3, 1, 1)),
                T_tcp_flange=np.tile(eye, (3, 1, 1)), T_flange_world=np.tile(eye, (n, 3, 1, 1)),
                pipe_radii=np.array([0.05, 0.08]), urdf=np.array(["a.urdf", "b.urdf", "c.urdf"]),
                flange_frame=np.array(["tool0"] * 3), approach_q=np.zeros((5, 18)), summary={"samples": n})


def telemetry_records(n: int = 30) -> list[dict]:
    return [{"t": 0.005 * k, "cycle": k, "state": "welding", "obj_pos_plan": [0.0, 0.0, 1.0],
             "obj_pos_actual": [0.0, 0.0, 1.0 + 1e-5 * k], "h_int_des": [0, 0, 15.0, 0, 0, 0],
             "h_int": [0, 0, 15.0 + 0.01 * k, 0, 0, 0], "tcp_pos_actual": [[0.0, 0.0, 0.0]] * 3,
             "tcp_pos_plan": [[0.0, 0.0, 0.0]] * 3, "torch_err_m": 1e-4} for k in range(n)]


def calibration_plain() -> dict:
    model = {"F0": [0.1, -0.2, 0.3], "T0": [0.01, 0.0, -0.01], "G_w": [0.0, 0.0, -7.848], "com_s": [0, 0, 0.08],
             "mass_kg": 0.8}
    return {"sensors": [model, dict(model)]}


def read_plot_records(path):
    """What `weldctl plot` reads: the stream, then each figure's fields checked."""
    header, records = read_telemetry(path)
    for fields in FIGURES.values():
        check_fields(records, fields, str(path))


@pytest.fixture(scope="module")
def valid(tmp_path_factory):
    """One valid file of each kind and the function that reads it: name -> (path, reader, path to name)."""
    d = tmp_path_factory.mktemp("valid")
    synthetic_plan().save(d / "plan")
    w = TelemetryWriter.to_file(d / "telemetry.msgpack", period_s=0.005, config={"cell": {"name": "x"}})
    for r in telemetry_records():
        w.append(r)
    w.close()
    save_calibration(d / "gravity.json", models_from_plain(calibration_plain(), "test"))
    shutil.copy(DEFAULT_CELL, d / "cell.toml")
    shutil.copytree(Path(DEFAULT_CELL).parent / "robots", d / "robots")
    shutil.copy(SCENARIO_DIR / "paper.toml", d / "scenario.toml")
    return {
        "plan.npz": (d / "plan" / "plan.npz", lambda p: Plan.load(p.parent)),
        "approach.npz": (d / "plan" / "approach.npz", lambda p: Plan.load(p.parent)),
        "plan.json": (d / "plan" / "plan.json", lambda p: Plan.load(p.parent)),
        "telemetry": (d / "telemetry.msgpack", read_plot_records),
        "calibration": (d / "gravity.json", load_calibration),
        "cell": (d / "cell.toml", load_cell),
        "scenario": (d / "scenario.toml", lambda p: load_scenario(str(p), d / "cell.toml")),
    }


def mutations(data: bytes, rng: np.random.Generator, count: int):
    """(label, bytes): the empty file, truncations at random lengths, and 1-8 random byte flips."""
    yield "empty", b""
    for _ in range(count):
        if rng.random() < 0.4:
            n = int(rng.integers(0, len(data)))
            yield f"truncated to {n}", data[:n]
        else:
            b = bytearray(data)
            spots = rng.integers(0, len(b), size=int(rng.integers(1, 9)))
            for i in spots:
                b[i] = int(rng.integers(0, 256))
            yield f"bytes changed at {sorted(spots.tolist())}", bytes(b)


def fuzz(valid, kind: str, count: int, seed: int) -> dict:
    """Every mutation of one kind of file: loads, or a one-line WeldctlError naming the file. Counts."""
    path, reader, = valid[kind]
    original = path.read_bytes()
    reader(path)  # the unharmed file loads
    rng = np.random.default_rng(seed)
    tally = {"loaded": 0, "refused": 0}
    try:
        for label, data in mutations(original, rng, count):
            path.write_bytes(data)
            try:
                reader(path)
            except WeldctlError as exc:
                msg = str(exc)
                assert "\n" not in msg and (str(path) in msg or str(path.parent) in msg), (kind, label, msg)
                tally["refused"] += 1
            except Exception as exc:  # noqa: BLE001  (the defect this test is for)
                pytest.fail(f"{kind} {label}: {type(exc).__name__}: {exc}")
            else:
                tally["loaded"] += 1
    finally:
        path.write_bytes(original)
    return tally


KINDS = ("plan.npz", "approach.npz", "plan.json", "telemetry", "calibration", "cell", "scenario")


@pytest.mark.parametrize("kind", KINDS)
def test_damaged_files_fail_in_one_line_naming_the_file(valid, kind):
    count = 30 if kind in ("cell", "scenario") else 80
    tally = fuzz(valid, kind, count, seed=16)
    assert tally["refused"] >= 1  # the empty file at least


@pytest.mark.slow
@pytest.mark.parametrize("kind", KINDS)
def test_damaged_files_fuzz_slow(valid, kind):
    for seed in range(4):
        fuzz(valid, kind, 400, seed=1000 + seed)


def test_wrong_kind_and_other_version_are_named(valid, tmp_path):
    plan_dir = valid["plan.json"][0].parent
    bad = tmp_path / "plan"
    shutil.copytree(plan_dir, bad)
    summary = json.loads((bad / "plan.json").read_text())
    (bad / "plan.json").write_text(json.dumps({**summary, "version": 99}))
    with pytest.raises(WeldctlError, match=r"plan.json: plan version 99, this weldctl reads version 1"):
        Plan.load(bad)
    (bad / "plan.json").write_text(json.dumps({**summary, "format": "weldctl-ft-calibration"}))
    with pytest.raises(WeldctlError, match=r"plan.json: format 'weldctl-ft-calibration', not a weldctl plan"):
        Plan.load(bad)
    shutil.copy(valid["telemetry"][0], bad / "plan.npz")  # a telemetry file where the archive should be
    with pytest.raises(WeldctlError, match=r"plan.npz: damaged or not a plan archive"):
        Plan.load(bad)
    np.savez(bad / "plan.npz", t=np.zeros(3))  # an archive, not a plan's
    with pytest.raises(WeldctlError, match=r"plan.npz: not a complete plan: no array 'theta'"):
        Plan.load(bad)
    with pytest.raises(WeldctlError, match=r"not a plan directory"):
        Plan.load(tmp_path / "nowhere")
    cal = tmp_path / "gravity.json"
    cal.write_text(json.dumps({**calibration_plain(), "format": "weldctl-ft-calibration", "version": 2}))
    with pytest.raises(WeldctlError, match=r"gravity.json: calibration version 2, this weldctl reads version 1"):
        load_calibration(cal)
    cal.write_text(valid["plan.json"][0].read_text())  # a plan summary where the calibration should be
    with pytest.raises(WeldctlError, match=r"gravity.json: format 'weldctl-plan', not a sensor calibration"):
        load_calibration(cal)
    cal.write_text(json.dumps([1, 2]))
    with pytest.raises(WeldctlError, match=r"gravity.json: not a sensor calibration"):
        load_calibration(cal)
    tel = tmp_path / "t.msgpack"
    tel.write_bytes(valid["telemetry"][0].read_bytes()[:40])
    with pytest.raises(WeldctlError, match=r"t.msgpack: truncated inside its header \(40 bytes\)"):
        read_telemetry(tel)
    tel.write_bytes(b"")
    with pytest.raises(WeldctlError, match=r"t.msgpack: empty"):
        read_telemetry(tel)
    with pytest.raises(WeldctlError, match=re.escape(f"{tmp_path}: cannot read the configuration file")):
        load_cell(tmp_path)  # a directory


def _cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "weldctl.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def _one_line_naming(res, name: str) -> None:
    err = res.stderr.strip()
    assert res.returncode in (1, 2), (res.returncode, err)
    assert "Traceback" not in err and len(err.splitlines()) == 1 and name in err, err


def test_command_line_tools_on_damaged_files(valid, tmp_path):
    plan_dir = tmp_path / "plan"
    shutil.copytree(valid["plan.npz"][0].parent, plan_dir)
    data = (plan_dir / "plan.npz").read_bytes()
    (plan_dir / "plan.npz").write_bytes(data[: len(data) // 2])  # the case: a truncated plan.npz
    _one_line_naming(_cli("daemon", "--plan", plan_dir, "--max-cycles", "1"), "plan.npz")
    tel = tmp_path / "t.msgpack"
    tel.write_bytes(valid["telemetry"][0].read_bytes()[:100])
    _one_line_naming(_cli("plot", tel, "--out", tmp_path / "p"), "t.msgpack")
    cell = tmp_path / "cell.toml"
    cell.write_bytes(valid["cell"][0].read_bytes()[:3000])
    _one_line_naming(_cli("check-config", cell), "cell.toml")
    grav = tmp_path / "gravity.json"
    grav.write_bytes(valid["calibration"][0].read_bytes()[:50])
    _one_line_naming(_cli("daemon", "--gravity", grav, "--max-cycles", "1"), "gravity.json")
    _one_line_naming(_cli("sim-cell", "--plan", plan_dir, "--duration", "0.1"), "plan.npz")
