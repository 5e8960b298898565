"""Safety monitors: pure checks of one cycle's inputs plus small explicit state; each names source, value, limit, cycle.

Every check returns None or a `Trip`. A check reads only its arguments and the `MonitorState` it is given (no
clock, no I/O), so the same inputs give the same trips in lockstep, in the daemon and in unit tests. The daemon
latches the first trip (`Fault`) and chooses the reaction from `Trip.category` and `Trip.blind`:

- category 2 (controlled stop, power kept): every robot follows the same decelerating object trajectory, the
  internal force ramps to `safety.safe_internal_force_n`, then the fault latches with the drives holding;
- category 1 (controlled stop, then power off): the same stop over `safety.drive_fault_decel_s`, then every
  drive is disabled;
- `blind`: the force readings cannot be trusted (a sensor fault or the cross-check), so the stop freezes the
  impedance corrections at their last value instead of chasing a wrong force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from weldctl.config import Cell
from weldctl.drivers.cia402 import DriveState

# Sample verdicts of `sensor_sample`.
OK, STALE, STATUS, NAN, RANGE = "ok", "stale", "status", "nan", "range"
# Relative slack on the command checks: the interpolator clips to the limit exactly, but a hand-over between
# two command sources (hold -> controller) differs by ~1e-9 rad, which divided by period^2 is ~1e-6 of the
# limit. A discontinuity is orders of magnitude above this.
COMMAND_RTOL = 1e-3
_OP_ENABLED = int(DriveState.OPERATION_ENABLED)
_SEQ_MOD = 1 << 32


@dataclass(frozen=True)
class Trip:
    """One monitor's verdict: what tripped, the measured value against its limit, and the reaction class."""

    source: str
    message: str
    value: float
    limit: float
    cycle: int
    category: int = 2  # 1: stop then disable; 2: stop and hold
    blind: bool = False  # force readings untrusted: freeze the force loops during the stop


@dataclass(frozen=True)
class Limits:
    """The configured limits as arrays, built once from the cell. Not real-time: call at setup."""

    period_s: float
    max_internal_force_n: float
    max_external_force_n: float
    max_torque_nm: float
    max_torch_error_m: float
    sensor_timeout_cycles: int
    tpdo_timeout_cycles: int
    overrun_run_limit: int
    overrun_fraction_limit: float
    overrun_window_cycles: int
    crosscheck_n: float
    crosscheck_cycles: int
    range_n: np.ndarray  # (2,) rated force range per sensor
    range_nm: np.ndarray  # (2,)
    pos_min_rad: np.ndarray  # (18,)
    pos_max_rad: np.ndarray
    vel_max_rad_s: np.ndarray
    acc_max_rad_s2: np.ndarray
    jerk_cmd_max_rad_s3: np.ndarray
    following_error_max_rad: np.ndarray  # (18,)
    collision_bit: int
    sensor_names: tuple[str, ...]
    robot_names: tuple[str, ...]

    @classmethod
    def from_cell(cls, cell: Cell) -> Limits:
        s = cell.safety
        lim = lambda key: np.concatenate([np.array(getattr(r.joints, key), dtype=float) for r in cell.robots])
        sensors = [cell.sensor_for(cell.robots[i].name) for i in range(2)]
        period = cell.scheduler.period_s
        return cls(
            period_s=period, max_internal_force_n=s.max_internal_force_n,
            max_external_force_n=s.max_external_force_n, max_torque_nm=s.max_torque_nm,
            max_torch_error_m=s.max_torch_error_m, sensor_timeout_cycles=s.sensor_timeout_cycles,
            tpdo_timeout_cycles=s.tpdo_timeout_cycles, overrun_run_limit=s.overrun_run_limit,
            overrun_fraction_limit=s.overrun_fraction_limit, overrun_window_cycles=max(1, round(1.0 / period)),
            crosscheck_n=s.sensor_crosscheck_n, crosscheck_cycles=s.sensor_crosscheck_cycles,
            range_n=np.array([x.range_n for x in sensors]), range_nm=np.array([x.range_nm for x in sensors]),
            pos_min_rad=lim("pos_min_rad"), pos_max_rad=lim("pos_max_rad"), vel_max_rad_s=lim("vel_max_rad_s"),
            acc_max_rad_s2=lim("acc_max_rad_s2"), jerk_cmd_max_rad_s3=lim("jerk_max_rad_s3") * s.command_jerk_factor,
            following_error_max_rad=np.repeat([r.drive.following_error_max_rad for r in cell.robots], 6),
            collision_bit=s.collision_input_bit, sensor_names=tuple(x.name for x in sensors),
            robot_names=tuple(r.name for r in cell.robots))


# ---------------------------------------------------------------------------- compiled per-axis checks
# The checks below run every cycle over 18 axes; as chains of small numpy calls (~1 us each on the target
# box) they cost ~45 us a cycle, as loops compiled by numba ~1 us per call. Each returns where the first
# (or worst) offender is; the Python side builds the Trip and its message only when one trips. Same IEEE
# arithmetic as the numpy expressions they replace (no fastmath); tests/test_safety_kernels.py checks them
# against that numpy code on seeded random inputs.
_DRIVE_FAULT, _DRIVE_STATE, _DRIVE_EMCY, _DRIVE_STALE = 1, 2, 3, 4
_CMD_POSITION, _CMD_VELOCITY, _CMD_ACCELERATION, _CMD_JERK = 1, 2, 3, 4
_FORCE_INTERNAL, _FORCE_EXTERNAL, _FORCE_TORQUE = 1, 2, 3


@numba.njit(cache=True)
def _drives_kernel(state, fault, age, emcy_count, emcy_seen, expect_enabled, tpdo_timeout, op_enabled):
    """One servo group: takes in the new EMCYs; returns code * 64 + axis of its first trip, or -1."""
    n = state.size
    new_emcy = -1
    for i in range(n):
        c = np.int64(emcy_count[i])
        if new_emcy < 0 and c - emcy_seen[i] > 0:
            new_emcy = i
        emcy_seen[i] = c
    if not expect_enabled:
        return -1
    for i in range(n):
        if fault[i]:
            return _DRIVE_FAULT * 64 + i
    for i in range(n):
        if state[i] != op_enabled:
            return _DRIVE_STATE * 64 + i
    if new_emcy >= 0:
        return _DRIVE_EMCY * 64 + new_emcy
    a = 0
    for i in range(1, n):
        if age[i] > age[a]:
            a = i
    if np.int64(age[a]) > tpdo_timeout:
        return _DRIVE_STALE * 64 + a
    return -1


@numba.njit(cache=True)
def sent_reference_kernel(ring, cycle, delay, age, age_max, out):
    """Per axis the command sent delay + age cycles ago, from the ring of sent commands (row = cycle % rows):
    feedback whose TPDO last arrived `age` cycles ago (the drivers' age_cycles, capped at age_max) shows the
    drive where that command had put it, so a TPDO one cycle late is not a cycle of following error. Writes out."""
    rows = ring.shape[0]
    for i in range(out.size):
        a = min(max(np.int64(age[i]), 0), age_max)
        out[i] = ring[(cycle - delay[i] - a) % rows, i]


@numba.njit(cache=True)
def _following_kernel(q_sent, q_fb, err_max):
    """The first axis whose |q_sent - q_fb| exceeds its limit, or -1."""
    for i in range(q_sent.size):
        if abs(q_sent[i] - q_fb[i]) > err_max[i]:
            return i
    return -1


@numba.njit(cache=True)
def _worst_over(x, x_max, rtol):
    """-1 if no |x| exceeds x_max (1 + rtol), else the axis of the largest |x| / x_max (the first of ties)."""
    over = False
    for i in range(x.size):
        if abs(x[i]) > x_max[i] * (1.0 + rtol):
            over = True
            break
    if not over:
        return -1
    a = 0
    r = abs(x[0]) / x_max[0]
    for i in range(1, x.size):
        ri = abs(x[i]) / x_max[i]
        if ri > r:
            a, r = i, ri
    return a


@numba.njit(cache=True)
def _command_kernel(q, q_prev, v_prev, a_prev, n_sent, pos_min, pos_max, vel_max, acc_max, jerk_max, dt, rtol,
                    max_order, v, acc, jerk):
    """Position (finite and within limits), then velocity, acceleration, jerk against the history; returns
    code * 64 + axis of the trip, or -1 after taking the command into the history. v, acc, jerk: scratch."""
    n = q.size
    for i in range(n):
        if not (q[i] >= pos_min[i] and q[i] <= pos_max[i]):  # a NaN fails both
            return _CMD_POSITION * 64 + i
    if n_sent >= 1:
        for i in range(n):
            v[i] = (q[i] - q_prev[i]) / dt
        a = _worst_over(v, vel_max, rtol)
        if a >= 0:
            return _CMD_VELOCITY * 64 + a
        for i in range(n):
            acc[i] = (v[i] - v_prev[i]) / dt
        if n_sent >= 2 and max_order >= 2:
            a = _worst_over(acc, acc_max, rtol)
            if a >= 0:
                return _CMD_ACCELERATION * 64 + a
        if n_sent >= 3 and max_order >= 3:
            for i in range(n):
                jerk[i] = (acc[i] - a_prev[i]) / dt
            a = _worst_over(jerk, jerk_max, rtol)
            if a >= 0:
                return _CMD_JERK * 64 + a
        for i in range(n):
            a_prev[i] = acc[i]
            v_prev[i] = v[i]
    for i in range(n):
        q_prev[i] = q[i]
    return -1


@numba.njit(cache=True)
def _forces_kernel(h_meas, h_int_obj, h_ext_obj, h_ext_des, max_int, max_ext, max_torque, out):
    """out = [|f_int|, |f_ext - f_ext_des|, |n_1|, |n_2|]; returns the first limit crossed (code * 64 + sensor
    for a torque), or -1."""
    out[0] = np.sqrt(h_int_obj[0] * h_int_obj[0] + h_int_obj[1] * h_int_obj[1] + h_int_obj[2] * h_int_obj[2])
    d0, d1, d2 = h_ext_obj[0] - h_ext_des[0], h_ext_obj[1] - h_ext_des[1], h_ext_obj[2] - h_ext_des[2]
    out[1] = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    for i in range(2):
        b = 6 * i + 3
        out[2 + i] = np.sqrt(h_meas[b] * h_meas[b] + h_meas[b + 1] * h_meas[b + 1] + h_meas[b + 2] * h_meas[b + 2])
    if not np.isfinite(out[0]) or out[0] > max_int:
        return _FORCE_INTERNAL * 64
    if out[1] > max_ext:
        return _FORCE_EXTERNAL * 64
    for i in range(2):
        if out[2 + i] > max_torque:
            return _FORCE_TORQUE * 64 + i
    return -1


_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel of this module. Not real-time: call at setup."""
    global _warm
    if _warm:
        return
    z6, z18, z12 = np.zeros(6), np.zeros(18), np.zeros(12)
    _drives_kernel(np.zeros(6, np.int8), np.zeros(6, bool), np.zeros(6, np.uint32), np.zeros(6, np.uint32),
                   np.zeros(6, np.int64), True, 6, _OP_ENABLED)
    _following_kernel(z18, z18, np.ones(18))
    sent_reference_kernel(np.zeros((8, 18)), 0, np.ones(18, np.int64), np.zeros(18, np.int64), 3, z18.copy())
    _command_kernel(z18, z18.copy(), z18.copy(), z18.copy(), 3, -np.ones(18), np.ones(18), np.ones(18),
                    np.ones(18), np.ones(18), 0.005, COMMAND_RTOL, 3, z18.copy(), z18.copy(), z18.copy())
    _forces_kernel(z12, z6, z6, z6, 1.0, 1.0, 1.0, np.zeros(4))
    _warm = True


class MonitorState:
    """The monitors' explicit history, preallocated: sequence numbers, counters, the last three commands."""

    def __init__(self, lim: Limits, n_groups: int = 3):
        self.ft_seq = np.full(2, -1, dtype=np.int64)  # last accepted transport sequence (-1: none yet)
        self.ft_stale = np.zeros(2, dtype=np.int64)  # stale samples since the last good one
        self.ft_bad = [None, None]  # (verdict, value) of a rejected sample this cycle
        self.overrun_ring = np.zeros(lim.overrun_window_cycles, dtype=bool)
        self.overrun_i = 0
        self.overrun_run = 0
        self.overrun_total = 0
        self.emcy_seen = np.zeros((n_groups, 6), dtype=np.int64)
        self.crosscheck_run = 0
        self.q_prev = np.zeros(18)  # the last three commands sent (for velocity, acceleration and jerk)
        self.v_prev = np.zeros(18)
        self.a_prev = np.zeros(18)
        self.n_sent = 0  # how many of them are valid (0..3): a history starts when commanding starts
        self._v, self._acc, self._jerk = np.zeros(18), np.zeros(18), np.zeros(18)  # command check scratch
        self.forces = np.zeros(4)  # |f_int|, |f_ext - expected|, |n_1|, |n_2| of the last force check
        warm_up()

    def reset_commands(self, q_now: np.ndarray) -> None:
        """Start the command history at rest at q_now. Real-time safe."""
        self.q_prev[:] = q_now
        self.v_prev[:] = 0.0
        self.a_prev[:] = 0.0
        self.n_sent = 1


# ---------------------------------------------------------------------------- F/T sensors
def sensor_sample(ms: MonitorState, lim: Limits, i: int, seq: int, status: int, force_n, torque_nm) -> str:
    """Classify one sample of sensor i: OK (use it), STALE (ignore it), or a fault verdict. Real-time safe.

    A stale sample (sequence not newer than the last accepted one, modulo 2^32) is dropped and counted; the
    silence monitor then trips if no good sample follows. Status, NaN and range faults are kept in
    `ms.ft_bad[i]` for `check_sensors` this cycle.
    """
    if ms.ft_seq[i] >= 0:
        ahead = (int(seq) - int(ms.ft_seq[i])) % _SEQ_MOD
        if ahead == 0 or ahead >= _SEQ_MOD // 2:
            ms.ft_stale[i] += 1
            return STALE
    if int(status) != 0:
        ms.ft_bad[i] = (STATUS, float(status))
        return STATUS
    # Six plain floats: a handful of numpy calls on 3-vectors cost more than this whole check.
    f0, f1, f2 = float(force_n[0]), float(force_n[1]), float(force_n[2])
    t0, t1, t2 = float(torque_nm[0]), float(torque_nm[1]), float(torque_nm[2])
    if not (math.isfinite(f0 + f1 + f2) and math.isfinite(t0 + t1 + t2)):
        ms.ft_bad[i] = (NAN, float("nan"))
        return NAN
    fmax, tmax = max(abs(f0), abs(f1), abs(f2)), max(abs(t0), abs(t1), abs(t2))
    if fmax > lim.range_n[i] or tmax > lim.range_nm[i]:
        ms.ft_bad[i] = (RANGE, fmax if fmax > lim.range_n[i] else tmax)
        return RANGE
    ms.ft_seq[i] = int(seq)
    ms.ft_stale[i] = 0
    return OK


def check_sensors(ms: MonitorState, lim: Limits, age_cycles: np.ndarray, cycle: int) -> Trip | None:
    """F/T: a rejected sample this cycle, or silence longer than sensor_timeout_cycles. Real-time safe."""
    for i in range(2):
        name = lim.sensor_names[i]
        bad = ms.ft_bad[i]
        if bad is not None:
            ms.ft_bad[i] = None
            verdict, value = bad
            if verdict == STATUS:
                return Trip(f"sensor {name}", f"sensor {name} status 0x{int(value):08X} (limit 0: no fault bit) "
                            f"at cycle {cycle}", value, 0.0, cycle, blind=True)
            if verdict == NAN:
                return Trip(f"sensor {name}", f"sensor {name} reading is not finite at cycle {cycle}",
                            value, 0.0, cycle, blind=True)
            rng = lim.range_n[i] if value > lim.range_nm[i] else lim.range_nm[i]
            return Trip(f"sensor {name}", f"sensor {name} reading {value:.1f} outside its range {rng:.1f} "
                        f"at cycle {cycle}", value, float(rng), cycle, blind=True)
        age = int(age_cycles[i])
        if age > lim.sensor_timeout_cycles:
            what = (f"sequence stale ({int(ms.ft_stale[i])} repeated or old samples)" if ms.ft_stale[i]
                    else "silent")
            return Trip(f"sensor {name}", f"sensor {name} {what} for {age} cycles, limit "
                        f"{lim.sensor_timeout_cycles} (cycle {cycle})", float(age),
                        float(lim.sensor_timeout_cycles), cycle, blind=True)
    return None


# ---------------------------------------------------------------------------- drives
def check_drives(ms: MonitorState, lim: Limits, feedback, cycle: int, expect_enabled: bool) -> Trip | None:
    """CiA 402 fault bit or a state other than OPERATION ENABLED, a new EMCY, a stale TPDO. Real-time safe.

    feedback: one `AxisFeedback` per robot. With expect_enabled False (enabling) only new EMCYs are taken in.
    """
    for j, fb in enumerate(feedback):
        r = _drives_kernel(fb.state, fb.fault, fb.age_cycles, fb.emcy_count, ms.emcy_seen[j], expect_enabled,
                           lim.tpdo_timeout_cycles, _OP_ENABLED)
        if r >= 0:
            return _drive_trip(lim, fb, j, r >> 6, r & 63, cycle)
    return None


def _drive_trip(lim: Limits, fb, j: int, code: int, a: int, cycle: int) -> Trip:
    robot = lim.robot_names[j]
    emcy = int(fb.last_emcy[a])
    if code == _DRIVE_FAULT:
        return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} drive fault (EMCY 0x{emcy:04X}) at cycle "
                    f"{cycle}", float(emcy), 0.0, cycle, 1)
    if code == _DRIVE_STATE:
        st = int(fb.state[a])
        name = DriveState(st).name if st >= 0 else "UNKNOWN"
        return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} drive left operation enabled (now "
                    f"{name}, last EMCY 0x{emcy:04X}) at cycle {cycle}", float(st), float(_OP_ENABLED), cycle, 1)
    if code == _DRIVE_EMCY:
        return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} EMCY 0x{emcy:04X} at cycle {cycle}",
                    float(emcy), 0.0, cycle, 1)
    age = int(fb.age_cycles[a])
    return Trip(f"drive {robot}.j{a + 1}", f"{robot} joint {a + 1} feedback stale for {age} cycles, limit "
                f"{lim.tpdo_timeout_cycles} (cycle {cycle})", float(age), float(lim.tpdo_timeout_cycles), cycle, 1)


def check_following(lim: Limits, q_sent_rad: np.ndarray, q_fb_rad: np.ndarray, cycle: int) -> Trip | None:
    """Per axis: the last command sent against the feedback it produced. Real-time safe."""
    a = _following_kernel(q_sent_rad, q_fb_rad, lim.following_error_max_rad)
    if a < 0:
        return None
    err = np.abs(q_sent_rad - q_fb_rad)
    robot = lim.robot_names[a // 6]
    return Trip(f"following {robot}.j{a % 6 + 1}", f"{robot} joint {a % 6 + 1} following error {err[a]:.4f} rad "
                f"above limit {lim.following_error_max_rad[a]:.4f} rad at cycle {cycle}", float(err[a]),
                float(lim.following_error_max_rad[a]), cycle, 1)


# ---------------------------------------------------------------------------- commands
def check_command(ms: MonitorState, lim: Limits, q_cmd_rad: np.ndarray, cycle: int, max_order: int = 3) -> Trip | None:
    """Position, velocity, acceleration and jerk of the command about to be sent; history updated if it passes.

    max_order: the highest derivative checked (1: position and velocity only, for a stop that follows a
    faulted drive's own deceleration). A command that fails is not taken into the history (the daemon sends
    a substitute instead). Real-time safe.
    """
    r = _command_kernel(q_cmd_rad, ms.q_prev, ms.v_prev, ms.a_prev, ms.n_sent, lim.pos_min_rad, lim.pos_max_rad,
                        lim.vel_max_rad_s, lim.acc_max_rad_s2, lim.jerk_cmd_max_rad_s3, lim.period_s, COMMAND_RTOL,
                        max_order, ms._v, ms._acc, ms._jerk)
    if r < 0:
        ms.n_sent = min(3, ms.n_sent + 1)
        return None
    code, a = r >> 6, r & 63
    if code == _CMD_POSITION:
        q = float(q_cmd_rad[a])
        bound = lim.pos_max_rad[a] if q > lim.pos_max_rad[a] else lim.pos_min_rad[a]
        return _cmd_trip(lim, "position", a, q, float(bound), "rad", cycle)
    what, x, x_max, unit = {
        _CMD_VELOCITY: ("velocity", ms._v, lim.vel_max_rad_s, "rad/s"),
        _CMD_ACCELERATION: ("acceleration", ms._acc, lim.acc_max_rad_s2, "rad/s^2"),
        _CMD_JERK: ("jerk", ms._jerk, lim.jerk_cmd_max_rad_s3, "rad/s^3"),
    }[code]
    return _cmd_trip(lim, what, a, float(x[a]), float(x_max[a]), unit, cycle)


def _cmd_trip(lim: Limits, what: str, a: int, value: float, limit: float, unit: str, cycle: int) -> Trip:
    robot = lim.robot_names[a // 6]
    return Trip(f"command {robot}.j{a % 6 + 1}", f"{robot} joint {a % 6 + 1} commanded {what} {value:.4g} {unit} "
                f"beyond limit {limit:.4g} {unit}: command rejected at cycle {cycle}", value, limit, cycle)


def substitute_command(ms: MonitorState, lim: Limits, out: np.ndarray) -> np.ndarray:
    """The command sent instead of a rejected one: the last one, braking each axis at its acceleration limit.

    Continuous by construction (velocity changes by at most acc_max * period, position within limits); a
    rejected source is never trusted to bring the axes to rest, so repeated substitutes come to a stand still
    and stay there. Real-time safe; writes `out` and takes it into the history.
    """
    dv_max = lim.acc_max_rad_s2 * lim.period_s
    v = ms.v_prev - np.clip(ms.v_prev, -dv_max, dv_max)
    np.multiply(v, lim.period_s, out=out)
    out += ms.q_prev
    np.clip(out, lim.pos_min_rad, lim.pos_max_rad, out=out)
    ms.a_prev[:] = (v - ms.v_prev) / lim.period_s
    ms.v_prev[:] = v
    ms.q_prev[:] = out
    ms.n_sent = min(3, ms.n_sent + 1)
    return out


# ---------------------------------------------------------------------------- forces
def check_forces(ms: MonitorState, lim: Limits, h_meas: np.ndarray, h_int_obj: np.ndarray, h_ext_obj: np.ndarray,
                 h_ext_des: np.ndarray, cycle: int) -> Trip | None:
    """Internal force, external force, wrist torques, then the two-sensor cross-check. Real-time safe.

    h_meas (12,): robot-on-object wrenches at the grasps (frame m); h_int_obj (6,) the internal wrench;
    h_ext_obj (6,) the measured resultant W h_r; h_ext_des (6,) the object's expected wrench (Eq. 13 along
    the plan). The external force is the part of the resultant the model does not explain. The cross-check
    compares the same resultant with the model under a tighter tolerance that must persist for
    crosscheck_cycles: a drifting or dead sensor shows up there long before it reaches a force limit.
    """
    out = ms.forces
    r = _forces_kernel(h_meas, h_int_obj, h_ext_obj, h_ext_des, lim.max_internal_force_n, lim.max_external_force_n,
                       lim.max_torque_nm, out)
    if r < 0:
        f_ext = out[1]
        if f_ext > lim.crosscheck_n:
            ms.crosscheck_run += 1
            if ms.crosscheck_run >= lim.crosscheck_cycles:
                return _crosscheck_trip(lim, ms, float(f_ext), cycle)
        else:
            ms.crosscheck_run = 0
        return None
    f_int, f_ext = float(out[0]), float(out[1])
    if r >> 6 == _FORCE_INTERNAL:
        return Trip("internal force", f"internal force {f_int:.1f} N above limit {lim.max_internal_force_n:.1f} N "
                    f"at cycle {cycle}", f_int, lim.max_internal_force_n, cycle)
    if r >> 6 == _FORCE_EXTERNAL:
        # Blind: a resultant the model cannot explain is as likely one failed sensor as a real external force,
        # and a loop chasing a failed sensor drives the workpiece; the stop holds the corrections instead.
        return Trip("external force", f"external force {f_ext:.1f} N above limit {lim.max_external_force_n:.1f} N "
                    f"at cycle {cycle}", f_ext, lim.max_external_force_n, cycle, blind=True)
    i = r & 63
    tq = float(out[2 + i])
    return Trip(f"torque {lim.sensor_names[i]}", f"wrist torque at {lim.sensor_names[i]} {tq:.2f} N m above "
                f"limit {lim.max_torque_nm:.2f} N m at cycle {cycle}", tq, lim.max_torque_nm, cycle)


def _crosscheck_trip(lim: Limits, ms: MonitorState, f_ext: float, cycle: int) -> Trip:
    return Trip("sensor cross-check", f"sensors' resultant differs from the object model by {f_ext:.1f} N "
                f"for {ms.crosscheck_run} cycles, tolerance {lim.crosscheck_n:.1f} N for "
                f"{lim.crosscheck_cycles} cycles (drift or a failed sensor) at cycle {cycle}",
                f_ext, lim.crosscheck_n, cycle, blind=True)


def check_torch(lim: Limits, torch_error_m: float, cycle: int) -> Trip | None:
    """Torch distance from the seam (the controller's feedback estimate). Real-time safe."""
    if torch_error_m > lim.max_torch_error_m or not np.isfinite(torch_error_m):
        return Trip("torch", f"torch {torch_error_m * 1e3:.2f} mm from the seam, limit "
                    f"{lim.max_torch_error_m * 1e3:.2f} mm at cycle {cycle}", torch_error_m,
                    lim.max_torch_error_m, cycle)
    return None


# ---------------------------------------------------------------------------- timing and inputs
def check_calibration_load(lim: Limits, ft: np.ndarray, ft_fresh: np.ndarray, f_ref_n: np.ndarray,
                           max_change_n: float, cycle: int) -> Trip | None:
    """While the wrists are calibrated only the grippers hang on the sensors, and a hanging load's force
    magnitude does not change as the wrist turns (only the bias, a few newtons, and the gripper's own
    acceleration add to it). A change from the magnitude at the start beyond max_change_n, or any force above
    the external limit, means the workpiece is still held (the wrists twist the closed chain) or a gripper hit
    something: caught within millimetres of wrist motion, while the move is still slow. RT-safe."""
    for i in range(len(ft_fresh)):
        if ft_fresh[i]:
            f = math.sqrt(ft[i, 0] * ft[i, 0] + ft[i, 1] * ft[i, 1] + ft[i, 2] * ft[i, 2])
            change = abs(f - f_ref_n[i]) if f_ref_n[i] == f_ref_n[i] else 0.0  # NaN: no reference yet
            if f > lim.max_external_force_n or change > max_change_n:
                return Trip(f"sensor {i + 1}", f"sensor {i + 1} reads {f:.1f} N during the wrist calibration, "
                            f"{change:.1f} N from {f_ref_n[i]:.1f} N at the start (limit {max_change_n:g} N, "
                            f"absolute {lim.max_external_force_n:g} N): workpiece still held, or a collision, "
                            f"at cycle {cycle}", change, max_change_n, cycle)
    return None


def check_overrun(ms: MonitorState, lim: Limits, overran: bool, cycle: int) -> Trip | None:
    """overrun_run_limit overruns in a row, or more than overrun_fraction_limit of the last second. RT-safe."""
    ring = ms.overrun_ring
    ms.overrun_total += int(overran) - int(ring[ms.overrun_i])
    ring[ms.overrun_i] = overran
    ms.overrun_i = (ms.overrun_i + 1) % len(ring)
    ms.overrun_run = ms.overrun_run + 1 if overran else 0
    if ms.overrun_run >= lim.overrun_run_limit:
        return Trip("overrun", f"{ms.overrun_run} overruns in a row, limit {lim.overrun_run_limit} at cycle {cycle}",
                    float(ms.overrun_run), float(lim.overrun_run_limit), cycle)
    frac = ms.overrun_total / len(ring)
    if frac > lim.overrun_fraction_limit:
        return Trip("overrun", f"{ms.overrun_total} overruns in the last {len(ring)} cycles ({100 * frac:.1f} %), "
                    f"limit {100 * lim.overrun_fraction_limit:.1f} % at cycle {cycle}", frac,
                    lim.overrun_fraction_limit, cycle)
    return None


def check_collision(lim: Limits, inputs_mask: int, cycle: int) -> Trip | None:
    """The collision sensor's digital input (active high). Real-time safe."""
    if (int(inputs_mask) >> lim.collision_bit) & 1:
        return Trip("collision", f"collision sensor input {lim.collision_bit} active (limit: inactive) at cycle "
                    f"{cycle}", 1.0, 0.0, cycle)
    return None
