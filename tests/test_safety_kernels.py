"""The compiled monitors of weldctl.runtime.safety against the numpy code they replaced, on seeded random inputs.

The `ref_*` functions below are the monitors as they were before the numba kernels (verbatim apart from the
names); every Trip (source, message, value, limit, cycle, category, blind) and every side effect on the
monitor state must be the same.
"""

import numpy as np
import pytest

from weldctl.drivers.base import AxisFeedback
from weldctl.drivers.cia402 import DriveState
from weldctl.runtime import safety
from weldctl.runtime.safety import _OP_ENABLED, COMMAND_RTOL, Limits, MonitorState, Trip
from weldctl.scenario import load_scenario


# ---------------------------------------------------------------------------- the numpy reference
def ref_check_drives(ms: MonitorState, lim: Limits, feedback, cycle: int, expect_enabled: bool) -> Trip | None:
    """CiA 402 fault bit or a state other than OPERATION ENABLED, a new EMCY, a stale TPDO. Real-time safe.

    feedback: one `AxisFeedback` per robot. With expect_enabled False (enabling) only new EMCYs are taken in.
    """
    for j, fb in enumerate(feedback):
        robot = lim.robot_names[j]
        new_emcy = fb.emcy_count.astype(np.int64) - ms.emcy_seen[j]
        ms.emcy_seen[j] = fb.emcy_count
        if not expect_enabled:
            continue
        if fb.fault.any():
            a = int(np.argmax(fb.fault))
            return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} drive fault (EMCY "
                        f"0x{int(fb.last_emcy[a]):04X}) at cycle {cycle}", float(fb.last_emcy[a]), 0.0, cycle, 1)
        wrong = fb.state != _OP_ENABLED
        if wrong.any():
            a = int(np.argmax(wrong))
            st = int(fb.state[a])
            name = DriveState(st).name if st >= 0 else "UNKNOWN"
            return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} drive left operation enabled (now "
                        f"{name}, last EMCY 0x{int(fb.last_emcy[a]):04X}) at cycle {cycle}", float(st),
                        float(_OP_ENABLED), cycle, 1)
        if (new_emcy > 0).any():
            a = int(np.argmax(new_emcy > 0))
            return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} EMCY 0x{int(fb.last_emcy[a]):04X} "
                        f"at cycle {cycle}", float(fb.last_emcy[a]), 0.0, cycle, 1)
        age = fb.age_cycles
        if int(age.max()) > lim.tpdo_timeout_cycles:
            a = int(np.argmax(age))
            return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} feedback stale for {int(age[a])} "
                        f"cycles, limit {lim.tpdo_timeout_cycles} (cycle {cycle})", float(age[a]),
                        float(lim.tpdo_timeout_cycles), cycle, 1)
    return None


def ref_check_following(lim: Limits, q_sent_rad: np.ndarray, q_fb_rad: np.ndarray, cycle: int) -> Trip | None:
    """Per axis: the last command sent against the feedback it produced. Real-time safe."""
    err = np.abs(q_sent_rad - q_fb_rad)
    over = err > lim.following_error_max_rad
    if not over.any():
        return None
    a = int(np.argmax(over))
    robot = lim.robot_names[a // 6]
    return Trip(f"following {robot}.j{a % 6 + 1}", f"{robot} joint {a % 6 + 1} following error {err[a]:.4f} rad "
                f"above limit {lim.following_error_max_rad[a]:.4f} rad at cycle {cycle}", float(err[a]),
                float(lim.following_error_max_rad[a]), cycle, 1)


# ---------------------------------------------------------------------------- commands
def ref_check_command(ms: MonitorState, lim: Limits, q_cmd_rad: np.ndarray, cycle: int, max_order: int = 3) -> Trip | None:
    """Position, velocity, acceleration and jerk of the command about to be sent; history updated if it passes.

    max_order: the highest derivative checked (1: position and velocity only, for a stop that follows a
    faulted drive's own deceleration). A command that fails is not taken into the history (the daemon sends
    a substitute instead). Real-time safe.
    """
    dt = lim.period_s
    below, above = q_cmd_rad < lim.pos_min_rad, q_cmd_rad > lim.pos_max_rad
    if below.any() or above.any():
        a = int(np.argmax(below | above))
        bound = lim.pos_min_rad[a] if below[a] else lim.pos_max_rad[a]
        return ref__cmd_trip(lim, "position", a, float(q_cmd_rad[a]), float(bound), "rad", cycle)
    if ms.n_sent >= 1:
        v = (q_cmd_rad - ms.q_prev) / dt
        t = ref__over(lim, "velocity", v, lim.vel_max_rad_s, "rad/s", cycle)
        if t is not None:
            return t
        acc = (v - ms.v_prev) / dt
        if ms.n_sent >= 2 and max_order >= 2:
            t = ref__over(lim, "acceleration", acc, lim.acc_max_rad_s2, "rad/s^2", cycle)
            if t is not None:
                return t
        if ms.n_sent >= 3 and max_order >= 3:
            t = ref__over(lim, "jerk", (acc - ms.a_prev) / dt, lim.jerk_cmd_max_rad_s3, "rad/s^3", cycle)
            if t is not None:
                return t
        ms.a_prev[:] = acc
        ms.v_prev[:] = v
    ms.q_prev[:] = q_cmd_rad
    ms.n_sent = min(3, ms.n_sent + 1)
    return None


def ref__over(lim: Limits, what: str, x: np.ndarray, x_max: np.ndarray, unit: str, cycle: int) -> Trip | None:
    over = np.abs(x) > x_max * (1.0 + COMMAND_RTOL)
    if not over.any():
        return None
    a = int(np.argmax(np.abs(x) / x_max))
    return ref__cmd_trip(lim, what, a, float(x[a]), float(x_max[a]), unit, cycle)


def ref__cmd_trip(lim: Limits, what: str, a: int, value: float, limit: float, unit: str, cycle: int) -> Trip:
    robot = lim.robot_names[a // 6]
    return Trip(f"command {robot}.j{a % 6 + 1}", f"{robot} joint {a % 6 + 1} commanded {what} {value:.4g} {unit} "
                f"beyond limit {limit:.4g} {unit}: command rejected at cycle {cycle}", value, limit, cycle)


def ref_check_forces(ms: MonitorState, lim: Limits, h_meas: np.ndarray, h_int_obj: np.ndarray, h_ext_obj: np.ndarray,
                 h_ext_des: np.ndarray, cycle: int) -> Trip | None:
    """Internal force, external force, wrist torques, then the two-sensor cross-check. Real-time safe.

    h_meas (12,): robot-on-object wrenches at the grasps (frame m); h_int_obj (6,) the internal wrench;
    h_ext_obj (6,) the measured resultant W h_r; h_ext_des (6,) the object's expected wrench (Eq. 13 along
    the plan). The external force is the part of the resultant the model does not explain. The cross-check
    compares the same resultant with the model under a tighter tolerance that must persist for
    crosscheck_cycles: a drifting or dead sensor shows up there long before it reaches a force limit.
    """
    f_int = float(np.sqrt(h_int_obj[0] ** 2 + h_int_obj[1] ** 2 + h_int_obj[2] ** 2))
    if not np.isfinite(f_int) or f_int > lim.max_internal_force_n:
        return Trip("internal force", f"internal force {f_int:.1f} N above limit {lim.max_internal_force_n:.1f} N "
                    f"at cycle {cycle}", f_int, lim.max_internal_force_n, cycle)
    d = h_ext_obj[:3] - h_ext_des[:3]
    f_ext = float(np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2))
    if f_ext > lim.max_external_force_n:
        # Blind: a resultant the model cannot explain is as likely one failed sensor as a real external force,
        # and a loop chasing a failed sensor drives the workpiece; the stop holds the corrections instead.
        return Trip("external force", f"external force {f_ext:.1f} N above limit {lim.max_external_force_n:.1f} N "
                    f"at cycle {cycle}", f_ext, lim.max_external_force_n, cycle, blind=True)
    for i in range(2):
        n = h_meas[6 * i + 3:6 * i + 6]
        tq = float(np.sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2))
        if tq > lim.max_torque_nm:
            return Trip(f"torque {lim.sensor_names[i]}", f"wrist torque at {lim.sensor_names[i]} {tq:.2f} N m above "
                        f"limit {lim.max_torque_nm:.2f} N m at cycle {cycle}", tq, lim.max_torque_nm, cycle)
    if f_ext > lim.crosscheck_n:
        ms.crosscheck_run += 1
        if ms.crosscheck_run >= lim.crosscheck_cycles:
            return Trip("sensor cross-check", f"sensors' resultant differs from the object model by {f_ext:.1f} N "
                        f"for {ms.crosscheck_run} cycles, tolerance {lim.crosscheck_n:.1f} N for "
                        f"{lim.crosscheck_cycles} cycles (drift or a failed sensor) at cycle {cycle}",
                        f_ext, lim.crosscheck_n, cycle, blind=True)
    else:
        ms.crosscheck_run = 0
    return None




# ---------------------------------------------------------------------------- the comparisons
N_CASES = 400


@pytest.fixture(scope="module")
def lim():
    return Limits.from_cell(load_scenario("paper").cell)


def _feedback(rng, k_fault):
    fbs = []
    for _ in range(3):
        fb = AxisFeedback.empty(6)
        fb.state[:] = _OP_ENABLED
        fb.age_cycles[:] = rng.integers(0, 3, 6)
        fb.emcy_count[:] = rng.integers(0, 3, 6)
        fb.last_emcy[:] = rng.integers(0, 0xFFFF, 6)
        for _ in range(k_fault):
            a = int(rng.integers(0, 6))
            kind = int(rng.integers(0, 4))
            if kind == 0:
                fb.fault[a] = True
                fb.state[a] = int(DriveState.FAULT)
            elif kind == 1:
                fb.state[a] = int(rng.choice([-1, 1, 2, 3, 5, 6, 7]))
            elif kind == 2:
                fb.emcy_count[a] += 1
            else:
                fb.age_cycles[a] = int(rng.integers(0, 12))
        fbs.append(fb)
    return fbs


@pytest.mark.parametrize("expect_enabled", [True, False])
def test_drives_kernel_matches_numpy(lim, expect_enabled):
    rng = np.random.default_rng(11)
    ms_a, ms_b = MonitorState(lim), MonitorState(lim)
    for case in range(N_CASES):
        fbs = _feedback(rng, int(rng.integers(0, 3)))
        ms_a.emcy_seen[:] = ms_b.emcy_seen[:] = rng.integers(0, 3, (3, 6))
        want = ref_check_drives(ms_a, lim, fbs, case, expect_enabled)
        got = safety.check_drives(ms_b, lim, fbs, case, expect_enabled)
        assert got == want, case
        np.testing.assert_array_equal(ms_b.emcy_seen, ms_a.emcy_seen)


def test_following_kernel_matches_numpy(lim):
    rng = np.random.default_rng(12)
    for case in range(N_CASES):
        q = rng.normal(0.0, 1.0, 18)
        err = rng.normal(0.0, 1.0, 18) * lim.following_error_max_rad * rng.choice([0.3, 1.0, 2.0])
        assert safety.check_following(lim, q + err, q, case) == ref_check_following(lim, q + err, q, case), case


@pytest.mark.parametrize("max_order", [1, 2, 3])
def test_command_kernel_matches_numpy(lim, max_order):
    """Random command sequences around the limits; the histories must stay identical, trips or not."""
    rng = np.random.default_rng(13 + max_order)
    dt = lim.period_s
    ms_a, ms_b = MonitorState(lim), MonitorState(lim)
    q = 0.5 * (lim.pos_min_rad + lim.pos_max_rad)
    ms_a.reset_commands(q)
    ms_b.reset_commands(q)
    ms_a.n_sent = ms_b.n_sent = 0
    v = np.zeros(18)
    trips = 0
    for case in range(N_CASES):
        scale = rng.choice([0.2, 0.9, 1.05, 3.0])
        a = rng.uniform(-1.0, 1.0, 18) * lim.acc_max_rad_s2 * scale
        v = np.clip(v + a * dt, -lim.vel_max_rad_s * scale, lim.vel_max_rad_s * scale)
        q_cmd = ms_a.q_prev + v * dt
        if rng.random() < 0.05:
            q_cmd[int(rng.integers(0, 18))] = lim.pos_max_rad[0] + 1.0  # out of range
        want = ref_check_command(ms_a, lim, q_cmd, case, max_order)
        got = safety.check_command(ms_b, lim, q_cmd, case, max_order)
        assert got == want, case
        trips += want is not None
        for key in ("q_prev", "v_prev", "a_prev"):
            np.testing.assert_array_equal(getattr(ms_b, key), getattr(ms_a, key), err_msg=key)
        assert ms_b.n_sent == ms_a.n_sent
        if want is not None:
            v = ms_a.v_prev.copy()
    assert 0 < trips < N_CASES  # both outcomes were exercised


def test_a_nan_command_is_rejected(lim):
    """The numpy check let a NaN through (every comparison with NaN is false); the kernel rejects it."""
    ms = MonitorState(lim)
    q = 0.5 * (lim.pos_min_rad + lim.pos_max_rad)
    ms.reset_commands(q)
    bad = q.copy()
    bad[5] = np.nan
    t = safety.check_command(ms, lim, bad, 7)
    assert t is not None and t.source.endswith(".j6") and "position nan" in t.message
    np.testing.assert_array_equal(ms.q_prev, q)


def test_forces_kernel_matches_numpy(lim):
    rng = np.random.default_rng(14)
    ms_a, ms_b = MonitorState(lim), MonitorState(lim)
    for case in range(N_CASES):
        s = rng.choice([1.0, 5.0, 20.0, 70.0])
        h_meas = rng.normal(0.0, 1.0, 12) * np.array([s, s, s, s / 8, s / 8, s / 8] * 2)
        h_int, h_ext, h_des = (rng.normal(0.0, s, 6) for _ in range(3))
        if rng.random() < 0.02:
            h_int[0] = np.nan
        want = ref_check_forces(ms_a, lim, h_meas, h_int, h_ext, h_des, case)
        got = safety.check_forces(ms_b, lim, h_meas, h_int, h_ext, h_des, case)
        assert got == want or (want.value != want.value and got.message == want.message), case
        assert ms_b.crosscheck_run == ms_a.crosscheck_run

