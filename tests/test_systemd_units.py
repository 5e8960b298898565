"""The shipped systemd units: notify type, watchdog, real-time limits, dedicated user, hardening."""

import configparser
from pathlib import Path

import pytest

SYSTEMD_DIR = Path(__file__).resolve().parent.parent / "systemd"
UNITS = {"weldctl.service": "daemon", "weldctl-sim-cell.service": "sim-cell"}
CAPS = {"CAP_SYS_NICE", "CAP_IPC_LOCK", "CAP_NET_RAW"}
FAMILIES = {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK", "AF_PACKET"}


def load(name):
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # systemd keys are case-sensitive
    assert parser.read(SYSTEMD_DIR / name) == [str(SYSTEMD_DIR / name)]
    return parser


@pytest.mark.parametrize("name", sorted(UNITS))
def test_service_keys(name):
    svc = load(name)["Service"]
    assert svc["Type"] == "notify"
    assert svc["WatchdogSec"].rstrip("s").replace(".", "", 1).isdigit()
    assert svc["Restart"] == "on-failure"
    assert svc["LimitRTPRIO"] == "99"
    assert svc["LimitMEMLOCK"] == "infinity"
    assert svc["User"] == "weldctl" and svc["Group"] == "weldctl"
    assert svc["ExecStart"].startswith(f"/usr/local/bin/weldctl {UNITS[name]} --config /etc/weldctl/cell.toml")
    assert "MemoryDenyWriteExecute" not in svc  # numba's JIT writes the code it runs
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp", "ProtectKernelTunables", "ProtectControlGroups"):
        assert svc[key] == "yes", key
    assert svc["ProtectSystem"] == "strict"
    assert set(svc["RestrictAddressFamilies"].split()) == FAMILIES
    assert set(svc["CapabilityBoundingSet"].split()) == CAPS
    assert set(svc["AmbientCapabilities"].split()) == CAPS
    assert "RestrictRealtime" not in svc  # it would forbid SCHED_FIFO
    assert load(name)["Install"]["WantedBy"] == "multi-user.target"


def test_daemon_socket_directory_matches_the_default_ipc_path():
    from weldctl.config import Scheduler

    svc = load("weldctl.service")["Service"]
    assert svc["RuntimeDirectory"] == "weldctl"
    assert Scheduler.__dataclass_fields__["ipc_socket"].default == "/run/weldctl/weldctl.sock"


def test_units_do_not_share_a_runtime_directory():
    dirs = [load(n)["Service"].get("RuntimeDirectory") for n in UNITS]
    assert len(set(dirs)) == len(dirs)  # systemd removes a unit's RuntimeDirectory when that unit stops


def test_daemon_loads_its_calibration_from_the_state_directory_and_caches_kernels():
    svc = load("weldctl.service")["Service"]
    assert "--gravity /var/lib/weldctl/gravity.json" in svc["ExecStart"] and svc["StateDirectory"] == "weldctl"
    assert svc["Environment"] == "NUMBA_CACHE_DIR=/var/cache/weldctl" and svc["CacheDirectory"] == "weldctl"
