"""Every state of the daemon refuses every command it does not accept, naming the state (virtual clock)."""

import pytest
from test_daemon_lockstep import Cell, planned  # noqa: F401  (fixture)

from weldctl.errors import WeldctlError
from weldctl.runtime.daemon import ACCEPTS

COMMANDS = ("enable", "disable", "approach", "calibrate", "gravity", "weld", "stop", "reset")


def drive_to(c, state):
    d = c.daemon
    path = {
        "disabled": [],
        "enabling": [("enable", None)],
        "enabled": [("enable", "enabled")],
        "calibrating": [("enable", "enabled"), ("calibrate", None)],
        "moving": [("enable", "enabled"), ("approach", None)],
        "ready": [("enable", "enabled"), ("approach", "ready")],
        "engaging": [("enable", "enabled"), ("approach", "ready"), ("weld", None)],
        "welding": [("enable", "enabled"), ("approach", "ready"), ("weld", "welding")],
        "stopping": [("enable", "enabled"), ("approach", "ready"), ("weld", "welding"), ("stop", None)],
        "fault": [("enable", "enabled"), ("approach", "ready"), ("weld", "welding"), ("stop", "fault")],
    }[state]
    for cmd, until in path:
        if cmd == "calibrate":
            from weldctl.runtime.calibrate import wrist_poses

            d.command(cmd, {"poses": wrist_poses(d.kin, d.q_cmd, 8).tolist()})
        else:
            d.command(cmd)
        if until:
            c.run(until=until)
    if state == "welding":
        c.run(n=2)  # the arc comes on in the first full welding cycle
    assert d.state == state


@pytest.mark.parametrize("state", ["disabled", "enabling", "enabled", "calibrating", "moving", "ready", "engaging",
                                   "welding",
                                   "stopping", "fault"])
def test_refused_commands_in_every_state(planned, state):  # noqa: F811
    c = Cell(*planned)
    drive_to(c, state)
    refused = [cmd for cmd in COMMANDS if cmd not in ACCEPTS[state]]
    for cmd in refused:
        with pytest.raises(WeldctlError, match=f"{cmd} refused in state {state}"):
            c.daemon.command(cmd)
        assert c.daemon.state == state
    # status is answered in every state, with the same keys.
    s = c.daemon.command("status")
    assert s["state"] == state and {"fault", "cycle", "arc", "seam_progress_pct", "robots"} <= set(s)
    assert s["arc"] == (state == "welding")


def test_disable_from_ready_and_reset_from_fault_come_back_disabled(planned):  # noqa: F811
    c = Cell(*planned)
    drive_to(c, "ready")
    c.daemon.command("disable")
    c.run(n=3)
    assert c.daemon.state == "disabled"
    c2 = Cell(*planned)
    drive_to(c2, "fault")
    c2.daemon.command("reset")
    c2.run(n=3)
    assert c2.daemon.state == "disabled" and c2.daemon.fault is None


def test_approach_joint_forces_a_joint_move_even_where_the_flanges_hold_the_workpiece(planned):  # noqa: F811
    """`weldctl soak` goes back to the seam's start with the grippers open: the flanges still stand in the grasp
    relation there, which alone would pick the held (object-space) approach."""
    from weldctl.planning.moves import is_held

    c = Cell(*planned)
    drive_to(c, "ready")
    d = c.daemon
    assert is_held(d.kin, d.q_cmd)
    with pytest.raises(WeldctlError, match="approach: joint must be true or false, got 1"):
        d.command("approach", {"joint": 1})
    assert d.state == "ready"
    d.command("approach", {"joint": True})
    assert d.approach_mode == "joint"
    c.run(until="ready")
    assert d.state == "ready" and d.fault is None
