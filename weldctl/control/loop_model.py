"""Discrete-time model of one force-loop axis: margins, crossover and the gain schedule (docs/THEORY.md, loop model).

One axis of the inner (internal-force) loop, as the cycle runs it, sampled at the controller period T:

    eps_k -> [wrench filter F(z)] -> [admittance C(z)] -> x_k (correction)
    x_k   -> [one-period latch, linear ramp to x_k over the next period (CSP), servo G_s(s)] -> position
    position -> [spring k_e: wrists and contact in series] -> [sensor filter H(s)] -> [n extra cycles] -> force

L(z) = k_e C(z) F(z) z^-1 G_foh(z) z^-n, where G_foh is the exact first-order-hold equivalent of the servo and
sensor filter (scipy.signal.cont2discrete, method "foh": the drive ramps its target linearly between SYNCs,
which is exactly a first-order hold of the command delayed by one period).

The admittance per axis (weldctl/control/kernels.py, _impedance):
    Phi_k = Phi_k-1 + (sigma/B) eps_k-1,  u_k = eps_k + B Phi_k,
    v_k = a v_k-1 + ((1 - a)/B) (u_k - K x_k-1),  x_k = x_k-1 + T v_k,  a = exp(-T B / M)
so C(z) = g T (1 - (1 - sigma) z^-1) / ((1 - z^-1) ((1 - z^-1)(1 - a z^-1) + g K T z^-1)), g = (1 - a)/B.

Why a schedule: with B = k_e / (2 pi f_c), M = B / (mass_ratio 2 pi f_c) and sigma = T integral_ratio 2 pi f_c,
L(z) depends on f_c, the period, the delays and the servo, but not on k_e: the margins a crossover leaves are a
property of the timing alone, and the stiffness only sets B. So the largest crossover with the required
margins is found once per configuration (`best_crossover`) and the identified stiffness gives B at engage.
A fixed B (the paper's) has f_c = k_e / (2 pi B): ten times the stiffness, ten times the crossover, and the
delay then eats the phase margin (the ringing seen at 5e4 N/m with B = 90).

Not real-time safe (numpy/scipy, allocates): it runs at load, in check-config and in the benchmarks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import signal

from weldctl.errors import ConfigError

# Frequency grid density: points per decade up to Nyquist.
_POINTS_PER_DECADE = 400
_F_LOW_HZ = 1e-3


@dataclass(frozen=True)
class LoopTiming:
    """Everything in the loop that is not a gain: the period, the delays and the lags."""

    period_s: float
    extra_delay_cycles: int = 0          # transport delay of the force reading beyond the CSP latch
    servo_bandwidth_hz: float = 100.0    # the drive's position loop (second order)
    servo_damping: float = 1.0
    wrench_filter_hz: float = 40.0       # the controller's bilinear low-pass on the wrenches
    sensor_filter_hz: float = 0.0        # the sensor's own low-pass (first order); 0: none


@dataclass(frozen=True)
class AxisGains:
    """One axis of the admittance: M (kg), B (N s/m), sigma (-), K (N/m: a spring to the plan, outer loop)."""

    M: float
    B: float
    sigma: float
    K: float = 0.0


@dataclass(frozen=True)
class Margins:
    """What the model says of one loop: stable (closed-loop poles inside the unit circle), the crossover (Hz),
    the phase margin (deg), the gain margin (dB, upward: inf when the phase never crosses -180 above the
    crossover) and the largest closed-loop pole modulus."""

    stable: bool
    crossover_hz: float
    phase_margin_deg: float
    gain_margin_db: float
    pole_radius: float

    def ok(self, phase_margin_min_deg: float, gain_margin_min_db: float) -> bool:
        return (self.stable and self.phase_margin_deg >= phase_margin_min_deg
                and self.gain_margin_db >= gain_margin_min_db)

    def as_dict(self) -> dict:
        return {"stable": self.stable, "crossover_hz": self.crossover_hz, "phase_margin_deg": self.phase_margin_deg,
                "gain_margin_db": self.gain_margin_db, "pole_radius": self.pole_radius}


def lowpass_coefficients(corner_hz: float, period_s: float, where: str) -> np.ndarray:
    """(p, g) of the bilinear (Tustin, pre-warped) first-order low-pass y_k = p y_k-1 + g (x_k + x_k-1):
    unit gain at DC, -3 dB at corner_hz, a zero at the Nyquist frequency (where the finite-difference jerk
    of white noise has most of its power). Raises ConfigError at or above Nyquist."""
    nyquist_hz = 0.5 / period_s
    if not 0.0 < corner_hz < nyquist_hz:
        raise ConfigError(f"{where} = {corner_hz} Hz must be below the controller's Nyquist frequency "
                          f"{nyquist_hz:g} Hz")
    w = np.tan(np.pi * corner_hz * period_s)
    return np.array([(1.0 - w) / (1.0 + w), w / (1.0 + w)])


def wrench_filter_tf(corner_hz: float, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """The controller's wrench filter (lowpass_coefficients) as (num, den) in z^-1."""
    p, g = lowpass_coefficients(corner_hz, period_s, "control.wrench_filter_hz")
    return np.array([g, g]), np.array([1.0, -p])


def admittance_tf(gains: AxisGains, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """C(z) = x/eps of the kernel's admittance step, (num, den) in powers of z^-1 (see the module note)."""
    M, B, sigma, K, T = gains.M, gains.B, gains.sigma, gains.K, period_s
    if B <= 0.0:
        raise ValueError("admittance_tf: B must be > 0 (a rigid axis has no loop)")
    a = math.exp(-T * B / M) if M > 0.0 else 0.0
    g = (1.0 - a) / B
    inner = np.convolve([1.0, -1.0], [1.0, -a])
    inner = inner + np.array([0.0, g * K * T, 0.0])
    if sigma == 0.0:
        # no integral: its (1 - z^-1) cancels, and a cancelled pole on the unit circle is no instability
        return g * T * np.array([1.0]), inner
    num = g * T * np.array([1.0, -(1.0 - sigma)])
    den = np.convolve([1.0, -1.0], inner)
    return num, den


def plant_tf(stiffness_n_m: float, timing: LoopTiming) -> tuple[np.ndarray, np.ndarray]:
    """Force per commanded correction, z^-1 polynomials: the one-period latch, the FOH-equivalent servo (and
    sensor filter), the spring and the extra delay."""
    ws = 2.0 * math.pi * timing.servo_bandwidth_hz
    num_c = np.array([ws * ws])
    den_c = np.array([1.0, 2.0 * timing.servo_damping * ws, ws * ws])
    if timing.sensor_filter_hz > 0.0:
        wf = 2.0 * math.pi * timing.sensor_filter_hz
        num_c = num_c * wf
        den_c = np.convolve(den_c, [1.0, wf])
    num_d, den_d, _ = signal.cont2discrete((num_c, den_c), timing.period_s, method="foh")
    num_d = np.atleast_1d(np.squeeze(num_d))
    den_d = np.atleast_1d(np.squeeze(den_d))
    # Proper discrete TFs with len(num) == len(den): the z-power and z^-1-power coefficient arrays coincide.
    if len(num_d) < len(den_d):
        num_d = np.concatenate([np.zeros(len(den_d) - len(num_d)), num_d])
    delay = np.zeros(1 + timing.extra_delay_cycles + 1)
    delay[-1] = 1.0  # z^-(1 + n); every polynomial here is in ascending powers of z^-1 (np.convolve keeps
    # leading zeros, np.polymul would drop them)
    return stiffness_n_m * np.convolve(num_d, delay), den_d


def open_loop(stiffness_n_m: float, gains: AxisGains, timing: LoopTiming) -> tuple[np.ndarray, np.ndarray]:
    """L(z) = plant * wrench filter * admittance, (num, den) in powers of z^-1."""
    nc, dc = admittance_tf(gains, timing.period_s)
    nf, df = wrench_filter_tf(timing.wrench_filter_hz, timing.period_s)
    npl, dpl = plant_tf(stiffness_n_m, timing)
    return np.convolve(np.convolve(nc, nf), npl), np.convolve(np.convolve(dc, df), dpl)


def freq_response(num: np.ndarray, den: np.ndarray, w_rad: np.ndarray) -> np.ndarray:
    """num/den (ascending powers of z^-1) at the normalised frequencies w_rad (rad per sample)."""
    zi = np.exp(-1j * w_rad)  # z^-1 on the unit circle
    return np.polyval(num[::-1], zi) / np.polyval(den[::-1], zi)


def margins(stiffness_n_m: float, gains: AxisGains, timing: LoopTiming) -> Margins:
    """Closed-loop stability (exact, from the poles), crossover, phase and gain margins of one axis."""
    num, den = open_loop(stiffness_n_m, gains, timing)
    n = max(len(num), len(den))
    char = np.zeros(n)
    char[:len(num)] += num
    char[:len(den)] += den
    poles = np.roots(char)
    radius = float(np.max(np.abs(poles))) if poles.size else 0.0
    T = timing.period_s
    f_nyq = 0.5 / T
    f = np.logspace(math.log10(_F_LOW_HZ), math.log10(f_nyq), int(_POINTS_PER_DECADE * math.log10(f_nyq / _F_LOW_HZ)))
    L = freq_response(num, den, 2.0 * math.pi * f * T)
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    # At the lowest frequency a (double) integrator loop sits near -90 or -180 deg: bring the unwrapped phase
    # into (-360, 0] there so that "-180" means what it should.
    phase -= 2.0 * math.pi * math.ceil(phase[0] / (2.0 * math.pi))
    if phase[0] <= -2.0 * math.pi:
        phase += 2.0 * math.pi
    below = np.nonzero(mag < 1.0)[0]
    if below.size == 0 or below[0] == 0:
        fc, pm, i_c = (float("nan"), float("nan"), 0) if below.size else (f_nyq, -180.0, len(f) - 1)
    else:
        i_c = int(below[0])
        # log-linear interpolation of the 0 dB crossing between i_c - 1 and i_c
        m0, m1 = math.log(mag[i_c - 1]), math.log(mag[i_c])
        u = m0 / (m0 - m1)
        fc = float(math.exp(math.log(f[i_c - 1]) + u * (math.log(f[i_c]) - math.log(f[i_c - 1]))))
        ph = phase[i_c - 1] + u * (phase[i_c] - phase[i_c - 1])
        pm = float(math.degrees(ph) + 180.0)
    gm = float("inf")
    above = phase[i_c:] + math.pi
    cross = np.nonzero((above[:-1] > 0.0) & (above[1:] <= 0.0))[0]
    if cross.size:
        j = i_c + int(cross[0])
        gm = float(-20.0 * math.log10(max(mag[j], 1e-300)))
    return Margins(stable=radius < 1.0, crossover_hz=fc, phase_margin_deg=pm, gain_margin_db=gm,
                   pole_radius=radius)


@dataclass(frozen=True)
class ScheduleShape:
    """How the gains scale with the crossover f_c (rad/s w_c = 2 pi f_c): B = k_e / w_c, M = B / (mass_ratio w_c),
    sigma = T integral_ratio w_c (the adaptive integral's gain sigma/T as a fraction of w_c)."""

    mass_ratio: float = 4.0
    integral_ratio: float = 0.25

    def gains(self, stiffness_n_m: float, crossover_hz: float, period_s: float) -> AxisGains:
        wc = 2.0 * math.pi * crossover_hz
        B = stiffness_n_m / wc
        return AxisGains(M=B / (self.mass_ratio * wc), B=B, sigma=period_s * self.integral_ratio * wc)


def best_crossover(timing: LoopTiming, shape: ScheduleShape, phase_margin_min_deg: float,
                   gain_margin_min_db: float, crossover_max_hz: float,
                   crossover_min_hz: float = 0.05) -> tuple[float, Margins] | None:
    """The largest crossover in [crossover_min_hz, crossover_max_hz] whose loop meets both margins (the
    stiffness drops out, see the module note), with its margins; None if even the smallest does not."""
    f_grid = np.logspace(math.log10(crossover_min_hz), math.log10(crossover_max_hz), 60)[::-1]
    k_ref = 1e4
    for fc in f_grid:
        m = margins(k_ref, shape.gains(k_ref, float(fc), timing.period_s), timing)
        if m.ok(phase_margin_min_deg, gain_margin_min_db):
            return float(fc), m
    return None
