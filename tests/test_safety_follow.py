"""The drive-fault follow stop (weldctl.control.stop) on seeded random paths: index estimate, prior, mask."""

import numpy as np
import pytest

from weldctl.control import stop
from weldctl.drivers.base import AxisFeedback
from weldctl.drivers.cia402 import DriveState
from weldctl.runtime.safety import Limits, MonitorState, check_command

DT = 0.005


def random_path(rng, n=80, axes=18):
    """A smooth random joint path: cumulative sums of slowly varying per-sample steps (~1e-3 rad)."""
    steps = np.cumsum(rng.normal(0.0, 2e-4, (n, axes)), axis=0) + rng.normal(0.0, 1e-3, axes)
    return np.cumsum(steps, axis=0)


@pytest.mark.parametrize("seed", range(20))
def test_the_index_is_where_the_faulted_axes_really_are(seed):
    rng = np.random.default_rng(seed)
    path = random_path(rng)
    fs = stop.FollowState()
    k0 = float(rng.uniform(10, 60))
    q_off = rng.normal(0.0, 1e-3, 18)  # the controller's corrections at the trip
    q_cmd = stop.path_at(path, k0, np.zeros(18)) + q_off
    stop.begin(fs, path, k0, 1.0, 0.2, q_cmd)
    np.testing.assert_allclose(fs.q_off, q_off, atol=1e-12)
    fs.mask[:] = False
    fs.mask[rng.choice(18, size=int(rng.integers(1, 7)), replace=False)] = True
    k_true = k0 + float(rng.uniform(-2.0, 2.5))  # behind (servo lag) or a little ahead
    q_fb = stop.path_at(path, k_true, np.zeros(18)) + q_off
    q_fb[~fs.mask] += rng.normal(0.0, 1e-2, int((~fs.mask).sum()))  # the others say nothing about k
    q = stop.step(fs, q_fb, DT)
    assert fs.k == pytest.approx(k_true, abs=1e-3)
    # Every axis is commanded onto the shifted path at that index; the followed ones to where they are.
    np.testing.assert_allclose(q, stop.path_at(path, fs.k, np.zeros(18)) + q_off, atol=1e-12)
    assert np.abs(q[fs.mask] - q_fb[fs.mask]).max() < 1e-5


def test_an_axis_that_does_not_move_along_the_path_leaves_the_s_curve_in_charge():
    rng = np.random.default_rng(7)
    path = random_path(rng)
    path[:, 4] = 0.3  # joint 5 of transfer1 stands still along this stretch
    fs = stop.FollowState()
    stop.begin(fs, path, 20.0, 1.0, 0.2, stop.path_at(path, 20.0, np.zeros(18)))
    fs.mask[:] = False
    fs.mask[4] = True
    q_fb = np.full(18, 0.3)
    ks = []
    for _ in range(60):
        stop.step(fs, q_fb, DT)
        ks.append(fs.k)
    want = [stop.s_curve_index(20.0, 1.0, 0.2, (i + 1) * DT, DT) for i in range(60)]
    np.testing.assert_allclose(ks, want, atol=1e-9)
    assert ks[-1] == pytest.approx(20.0 + 0.2 / DT / 2.0, abs=1e-9)  # v0 T / 2 of a full-speed stop
    assert stop.at_rest(fs, 10)


def test_the_follow_comes_to_rest_with_the_faulted_axis_and_counts_it():
    rng = np.random.default_rng(3)
    path = random_path(rng)
    fs = stop.FollowState()
    stop.begin(fs, path, 30.0, 1.0, 0.2, stop.path_at(path, 30.0, np.zeros(18)))
    fs.mask[:] = False
    fs.mask[7] = True
    q_fb = stop.path_at(path, 29.4, np.zeros(18))
    for i in range(12):
        stop.step(fs, q_fb, DT)
        assert stop.at_rest(fs, 10) == (i >= 10)  # the first step moves from 30 to 29.4


def test_the_mask_is_the_axes_out_of_operation_enabled_with_fresh_feedback():
    fbs = [AxisFeedback.empty(6) for _ in range(3)]
    for fb in fbs:
        fb.state[:] = int(DriveState.OPERATION_ENABLED)
        fb.age_cycles[:] = 0
    mask = np.zeros(18, dtype=bool)
    assert not stop.not_following(fbs, mask, int(DriveState.OPERATION_ENABLED))
    fbs[1].state[0] = int(DriveState.FAULT)
    fbs[2].state[3] = int(DriveState.FAULT_REACTION_ACTIVE)
    fbs[2].state[5] = int(DriveState.FAULT)
    fbs[2].age_cycles[5] = 7  # stale: its position says nothing
    assert stop.not_following(fbs, mask, int(DriveState.OPERATION_ENABLED))
    assert np.flatnonzero(mask).tolist() == [6, 15]


def test_a_follow_command_is_checked_for_position_and_velocity_only(planned_cell):
    lim = Limits.from_cell(planned_cell)
    ms = MonitorState(lim)
    q = np.zeros(18)
    ms.reset_commands(q)
    step = lim.acc_max_rad_s2 * DT * DT * 5.0  # 5 x the acceleration limit from rest, well within velocity
    assert check_command(ms, lim, q + step, 1) is None  # history: 1 -> velocity only
    assert check_command(ms, lim, q + step, 2, max_order=1) is None  # the velocity drops to 0 at once
    assert check_command(ms, lim, q + 3 * step, 3) is not None  # a full check rejects the same kind of step
    t = check_command(ms, lim, q + lim.vel_max_rad_s * DT * 2.0, 4, max_order=1)
    assert t is not None and "velocity" in t.message


@pytest.fixture(scope="module")
def planned_cell():
    from weldctl.scenario import load_scenario

    return load_scenario("paper").cell
