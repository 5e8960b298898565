"""The drive-fault stop: every robot follows the faulted axes along the path, so the closed chain stays consistent.

A drive in FAULT (or any state other than OPERATION ENABLED) no longer takes commands: its own fault reaction
brings the axis to rest (the in-process simulation holds it where it stands; the CiA 402 emulator and a real
drive ramp it down on the quick-stop deceleration 0x6085, fault reaction option 0x605E = 2). An S-curve over
`drive_fault_decel_s` for the other 17 axes then moves them ~v0 T / 2 further along the path than the faulted
axis went, and the two transfer robots tear the workpiece (measured: 12 mm of grasp drift and 52 N at the wrist
for a transfer2 joint 1 fault before this module existed).

Instead, every cycle the seam (or joint-move) parameter is estimated from the faulted axes' FEEDBACK: the
fractional path index k at which the path, shifted by the command's offset from it at the trip (impedance and
calibration corrections, frozen from then on), passes through their actual positions. Every robot is
commanded to that index. Since all axes have the same servo, an axis commanded to where the faulted axis
really is does what the faulted axis does, so the chain stays consistent while the faulted axes decelerate
on their own. Where the faulted axes hardly move along the path (their planned slope is near zero) the
estimate is ill-conditioned; a Tikhonov term then pulls k towards the jerk-limited S-curve, which is then
consistent anyway (the faulted axis need not move).

Pure functions over an explicit, preallocated `FollowState`; real-time safe (a few 18-element operations).
"""

from __future__ import annotations

import numpy as np

# One standard deviation of the faulted axes' position against the shifted path, in rad (a few encoder
# counts of 2^21 / 2 pi counts/rad): below this a residual is noise, not a path position.
FOLLOW_SIGMA_RAD = 2e-6
# Weight (1 / samples^2) pulling the estimate to the S-curve; negligible against a faulted axis moving
# 1e-3 rad per sample (weight 2.5e5), dominant for one moving 1e-7 rad per sample.
FOLLOW_PRIOR_WEIGHT = 1.0
# Gauss-Newton steps of the estimate (piecewise-linear path: one per sample boundary crossed).
FOLLOW_ITERATIONS = 3
# The path counts as at rest while its index moves less than this per cycle (samples).
FOLLOW_REST_SAMPLES = 1e-3
# The estimate stays within this many samples behind the trip index or ahead of the S-curve's end point: a
# faulted axis that coasts further (no brake) is not followed off the planned motion.
FOLLOW_MARGIN_SAMPLES = 5.0


class FollowState:
    """Explicit state of one follow stop, preallocated for n axes; `active` while it runs."""

    def __init__(self, n_axes: int = 18):
        self.active = False
        self.path: np.ndarray | None = None  # (N, n) joint path sampled at the cycle period
        self.q_off = np.zeros(n_axes)  # the command's offset from the path at the trip
        self.q_cmd = np.zeros(n_axes)  # this cycle's command
        self.mask = np.zeros(n_axes, dtype=bool)  # the axes followed (not taking commands, fresh feedback)
        self.k = 0.0  # the current fractional index
        self.k0 = 0.0  # where the stop began
        self.v0 = 0.0  # path velocity at the trip, samples per cycle
        self.T_s = 1.0  # the S-curve's duration
        self.t_s = 0.0  # time since the trip
        self.k_lo = 0.0
        self.k_hi = 0.0
        self.still_cycles = 0
        self.cycles = 0
        self._r = np.zeros(n_axes)
        self._s = np.zeros(n_axes)
        self._sm = np.zeros(n_axes)


def s_curve_index(k0: float, v0: float, T_s: float, t_s: float, period_s: float) -> float:
    """The jerk-limited stop of the coordinated stop (weldctl.control.cycle): path velocity v0 (1 - 3u^2 + 2u^3),
    u = t / T, so the index is k0 + v0 (T / dt) (u - u^3 + u^4 / 2). Pure."""
    u = min(1.0, t_s / T_s)
    return k0 + v0 * (T_s / period_s) * (u - u ** 3 + 0.5 * u ** 4)


def path_at(path: np.ndarray, k: float, out: np.ndarray) -> np.ndarray:
    """The path linearly interpolated at fractional index k (clamped to the path). Writes out; pure."""
    n = len(path)
    k = min(max(k, 0.0), float(n - 1))
    k0 = min(int(k), n - 1)
    k1 = min(k0 + 1, n - 1)
    np.subtract(path[k1], path[k0], out=out)
    out *= k - k0
    out += path[k0]
    return out


def not_following(feedback, out_mask: np.ndarray, op_enabled: int, max_age_cycles: int = 1) -> bool:
    """Mark the axes that take no commands (state other than OPERATION ENABLED) and whose position feedback is
    fresh (at most max_age_cycles old). Returns True when at least one such axis exists. Real-time safe.

    feedback: one `AxisFeedback` of 6 axes per robot, in robot order.
    """
    for j, fb in enumerate(feedback):
        m = out_mask[6 * j:6 * j + 6]
        np.not_equal(fb.state, op_enabled, out=m)
        m &= fb.age_cycles <= max_age_cycles
    return bool(out_mask.any())


def begin(fs: FollowState, path: np.ndarray, k_now: float, v0: float, T_s: float, q_cmd_now: np.ndarray) -> None:
    """Start following at fractional index k_now of `path`, where the controller's current command is q_cmd_now
    (its offset from the path is kept), the path moving at v0 samples per cycle. Real-time safe."""
    fs.active = True
    fs.path = path
    path_at(path, k_now, fs.q_off)
    np.subtract(q_cmd_now, fs.q_off, out=fs.q_off)
    fs.k = fs.k0 = float(k_now)
    fs.v0 = float(v0)
    fs.T_s = float(T_s)
    fs.t_s = 0.0
    fs.still_cycles = 0
    fs.cycles = 0
    fs.k_lo = max(0.0, fs.k0 - FOLLOW_MARGIN_SAMPLES)
    fs.k_hi = float(len(path) - 1)
    fs.q_cmd[:] = q_cmd_now


def step(fs: FollowState, q_fb_rad: np.ndarray, period_s: float) -> np.ndarray:
    """One cycle: estimate the path index from the followed axes' feedback, command every axis there.

    Minimises sum_j ((q_fb_j - q_off_j - path_j(k)) / sigma)^2 + w (k - k_scurve)^2 over the followed axes j
    by Gauss-Newton on the piecewise-linear path. Returns fs.q_cmd. Real-time safe.
    """
    path, mask = fs.path, fs.mask
    n = len(path)
    dt = period_s
    k_prev = fs.k
    fs.t_s += dt
    fs.cycles += 1
    k_s = s_curve_index(fs.k0, fs.v0, fs.T_s, fs.t_s, dt)
    hi = min(fs.k_hi, s_curve_index(fs.k0, fs.v0, fs.T_s, fs.T_s, dt) + FOLLOW_MARGIN_SAMPLES)
    k = min(max(k_prev, fs.k_lo), hi)
    w_data = 1.0 / (FOLLOW_SIGMA_RAD * FOLLOW_SIGMA_RAD)
    r, s, sm = fs._r, fs._s, fs._sm
    for _ in range(FOLLOW_ITERATIONS):
        i0 = min(int(k), n - 2) if n > 1 else 0
        i1 = min(i0 + 1, n - 1)
        np.subtract(path[i1], path[i0], out=s)  # slope, rad per sample
        np.multiply(s, k - i0, out=r)
        r += path[i0]
        r += fs.q_off
        np.subtract(q_fb_rad, r, out=r)  # residual of the followed axes at k
        r *= mask
        np.multiply(s, mask, out=sm)
        sr = float(np.dot(sm, r))
        ss = float(np.dot(sm, s))
        dk = (w_data * sr + FOLLOW_PRIOR_WEIGHT * (k_s - k)) / (w_data * ss + FOLLOW_PRIOR_WEIGHT)
        k_new = min(max(k + dk, fs.k_lo), hi)
        done = abs(k_new - k) < 1e-9
        k = k_new
        if done:
            break
    fs.k = k
    fs.still_cycles = fs.still_cycles + 1 if abs(k - k_prev) < FOLLOW_REST_SAMPLES else 0
    path_at(path, k, fs.q_cmd)
    fs.q_cmd += fs.q_off
    return fs.q_cmd


def at_rest(fs: FollowState, settle_cycles: int) -> bool:
    """The path index has moved less than FOLLOW_REST_SAMPLES per cycle for settle_cycles cycles. Pure."""
    return fs.still_cycles >= settle_cycles
