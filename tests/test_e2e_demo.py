"""End to end over loopback: `weldctl demo` runs sim-cell and the daemon as separate processes and welds.

Marked slow (about a minute, and two busy processes on a shared 2-core machine): run it with
`python3 -m pytest -m slow tests/test_e2e_demo.py`.
"""

import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from weldctl.runtime.telemetry import read_telemetry


@pytest.fixture
def work_dir(tmp_path):
    """Where `weldctl demo` would put its files by itself: tmpfs where there is one (see weldctl/commands/demo.py)."""
    if not (os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK)):
        yield tmp_path
        return
    d = Path(tempfile.mkdtemp(prefix="weldctl-e2e-demo-", dir="/dev/shm"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.mark.slow
def test_demo_completes_the_weld_and_telemetry_matches_the_cycle_counter(work_dir):
    tmp_path = work_dir
    mcap_path = tmp_path / "demo.mcap"
    res = subprocess.run([sys.executable, "-m", "weldctl.cli", "demo", "--json", "--keep", str(tmp_path),
                          "--mcap", str(mcap_path)], capture_output=True, text=True, timeout=600)
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert res.returncode == 0 and s["completed"], res.stderr[-2000:]
    assert s["exit_codes"] == {"daemon": 0, "sim_cell": 0}
    # The daemon with the real drivers compiled (or loaded from numba's cache) nothing once its loop ran.
    assert s["numba_signatures_added_in_loop"] == 0
    assert s["rms_internal_force_error_n"] < 0.5 and s["max_torch_error_m"] < 0.5e-3  # the plant's truth
    for c in s["calibration"]:  # calibrate-ft through the daemon found the simulated 0.8 kg gripper
        assert abs(c["mass_kg"] - 0.8) < 0.008 and abs(c["com_s"][2] - 0.08) < 1e-3
    header, records = read_telemetry(tmp_path / "telemetry.msgpack")
    assert header["format"] == "weldctl-telemetry"
    cycles = [r["cycle"] for r in records]
    # Every cycle between start and stop of the recording is in the file, none twice, none dropped.
    assert cycles == list(range(cycles[0], cycles[0] + len(cycles)))
    assert s["telemetry_dropped"] == 0
    # The same weld as MCAP, read back with the mcap package's own reader: every topic has one message a cycle.
    from mcap.reader import make_reader

    with open(mcap_path, "rb") as f:
        stats = make_reader(f).get_summary().statistics
    counts = {ch: n for ch, n in stats.channel_message_counts.items()}
    assert counts and set(counts.values()) == {len(records)}
    assert s["mcap"]["records"] == len(records)
    # `status` over the socket answered in every state the weld goes through.
    assert {"enabling", "enabled", "calibrating", "moving", "engaging", "welding", "releasing", "ready"} <= set(
        s["status_states"]), s["status_states"]
    states = {r["state"] for r in records}
    assert {"enabled", "calibrating", "moving", "ready", "engaging", "welding", "releasing"} <= states
