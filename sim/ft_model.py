"""Wrist F/T sensor measurement model: bias, seeded noise, int32 count quantisation, sample rate, sequence.

Frame and sign: the sensor frame is the robot's flange frame, and a sensor reports the wrench its tool side
exerts on the robot (force-on-robot), at the flange origin. The plant computes that true wrench; this model
turns it into what the device would send: counts = round(scale * (true + bias + noise)), saturated to int32
like the OptoForce ADC words of the RDT record, and engineering units decoded back from those counts (the
same numbers a driver gets from the UDP stream).

The sensor samples at `rate_hz` on its own clock: tick k at t = k / rate_hz from the plant's t = 0. `due(t)`
says whether a tick has passed since the last measurement; `measure` then makes one sample and advances the
running sequence number. `skip(n)` stands for n samples nobody will read (the plant evaluates only the
newest sample of a step): it advances the sequence number and draws their noise, so the noise of every sample
depends only on the seed and on its seq, whichever samples were actually evaluated. The normals are drawn
ahead in blocks (NORMALS_BLOCK) and used in order, which gives every sample the same noise as drawing its own
six would; the plant's compiled step takes them from that block. Nothing here reads a clock or does I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from weldctl.config import Sensor

_I32_MIN = -(2**31)
_I32_MAX = 2**31 - 1
# Normals drawn ahead per refill of a sensor's noise stream (1000 samples).
NORMALS_BLOCK = 6000
# Ticks: absorbs the rounding of t * rate when t sits on a tick (t = n * step_s accumulated exactly).
_TICK_EPS = 1e-7


@dataclass(frozen=True, eq=False)
class FtSample:
    """One sensor sample in the sensor (flange) frame, force-on-robot convention.

    force_n (3,), torque_nm (3,): engineering units decoded from the counts; counts (6,) int32 (Fx Fy Fz Tx Ty
    Tz); seq: running sample number from 0; tick: the sensor clock tick the sample belongs to; t_s: its time.
    """

    force_n: np.ndarray
    torque_nm: np.ndarray
    counts: np.ndarray
    seq: int
    tick: int
    t_s: float


def quantise(wrench: np.ndarray, counts_per_n: float, counts_per_nm: float) -> np.ndarray:
    """(6,) wrench in N, N m -> (6,) int32 counts, rounded half to even and saturated; real-time safe."""
    scale = np.array([counts_per_n] * 3 + [counts_per_nm] * 3)
    raw = np.rint(np.asarray(wrench, dtype=float) * scale)
    raw = np.where(np.isnan(raw), 0.0, raw)
    return np.clip(raw, _I32_MIN, _I32_MAX).astype(np.int32)


def dequantise(counts: np.ndarray, counts_per_n: float, counts_per_nm: float) -> np.ndarray:
    """(6,) counts -> (6,) wrench in N, N m; real-time safe."""
    scale = np.array([counts_per_n] * 3 + [counts_per_nm] * 3)
    return np.asarray(counts, dtype=float) / scale



def _counts(w: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """quantise() and dequantise() with the scale precomputed: same arithmetic. Saturation and NaN are
    checked by one min and max (a NaN fails both comparisons) instead of np.clip on every sample."""
    raw = np.rint(w * scale)
    if not (raw.min() >= _I32_MIN and raw.max() <= _I32_MAX):
        raw[np.isnan(raw)] = 0.0
        np.clip(raw, _I32_MIN, _I32_MAX, out=raw)
    counts = raw.astype(np.int32)
    return counts, counts / scale


@njit(cache=True, error_model="numpy")
def _stacked_counts(w_true, bias, std, z, noise, scale, counts, eng):  # pragma: no cover - compiled
    """_counts of (w_true + bias) + std z per row (std z only where noise[row]), into counts and eng: the
    same elementwise arithmetic as the numpy path (rint is round half to even in both)."""
    for i in range(w_true.shape[0]):
        for a in range(w_true.shape[1]):
            w = w_true[i, a] + bias[i, a]
            if noise[i]:
                w += std[i, a] * z[i, a]
            raw = np.rint(w * scale[i, a])
            if raw != raw:
                raw = 0.0
            elif raw < _I32_MIN:
                raw = float(_I32_MIN)
            elif raw > _I32_MAX:
                raw = float(_I32_MAX)
            counts[i, a] = np.int32(raw)
            eng[i, a] = counts[i, a] / scale[i, a]


def _sample(force_n, torque_nm, counts, seq, tick, t_s) -> FtSample:
    """FtSample(...) without the frozen dataclass's per-field object.__setattr__ (the same object, ~4x faster:
    the plant makes two per cycle)."""
    s = object.__new__(FtSample)
    s.__dict__.update(force_n=force_n, torque_nm=torque_nm, counts=counts, seq=seq, tick=tick, t_s=t_s)
    return s


class FtSensorModel:
    """One wrist sensor: configuration, its own seeded noise generator and its sample clock."""

    def __init__(self, sensor: Sensor, rng: np.random.Generator, noise: bool = True):
        """Not real-time safe (allocates); `rng` is owned by this model from now on."""
        self.config = sensor
        self.rate_hz = float(sensor.rate_hz)
        self.bias = np.array([*sensor.bias_n, *sensor.bias_nm], dtype=float)
        self.noise_std = np.array([sensor.noise_n] * 3 + [sensor.noise_nm] * 3, dtype=float)
        self.noise = bool(noise)
        self._scale = np.array([sensor.counts_per_n] * 3 + [sensor.counts_per_nm] * 3, dtype=float)
        self._rng = rng
        # [seq, last tick] in one array, so that the plant's compiled step can advance them in place.
        self._clock = np.array([0, -1], dtype=np.int64)
        # The noise stream, drawn ahead in blocks: the normals are used in order, so every sample gets the
        # same ones as drawing 6 at a time would give (numpy's Generator fills in order). _pos[0]: the next
        # unused one (an array, so that the plant's compiled step can advance it).
        self._normals = np.empty(0)
        self._pos = np.zeros(1, dtype=np.int64)

    @property
    def _seq(self) -> int:
        return int(self._clock[0])

    @_seq.setter
    def _seq(self, value: int) -> None:
        self._clock[0] = value

    @property
    def _last_tick(self) -> int:
        return int(self._clock[1])

    @_last_tick.setter
    def _last_tick(self, value: int) -> None:
        self._clock[1] = value

    @property
    def seq(self) -> int:
        """Number of samples made so far (the next sample's seq)."""
        return self._seq

    @property
    def last_tick(self) -> int:
        """The tick of the newest sample (-1 before the first)."""
        return self._last_tick

    def skip(self, n: int) -> None:
        """Count n samples as made without evaluating them: seq advances, their noise is drawn; RT-safe.

        One draw of 6 n normals gives the same stream as n draws of 6 (numpy's Generator fills in order).
        """
        if n < 0:
            raise ValueError(f"cannot skip {n} samples")
        if n == 0:
            return
        if self.noise:
            self.normals(6 * n)
        self._seq += n

    def reserve(self, n: int) -> None:
        """Make sure n normals are drawn ahead (the plant's compiled step takes them from `_normals`)."""
        rest = self._normals.size - int(self._pos[0])
        if rest >= n:
            return
        block = np.empty(max(n, NORMALS_BLOCK))
        block[:rest] = self._normals[self._normals.size - rest:]
        self._rng.standard_normal(out=block[rest:])
        self._normals = block
        self._pos[0] = 0

    def normals(self, n: int) -> np.ndarray:
        """The next n normals of this sensor's noise stream (a view, valid until the next call)."""
        self.reserve(n)
        p = int(self._pos[0])
        self._pos[0] = p + n
        return self._normals[p:p + n]

    def tick_at(self, t_s: float) -> int:
        """The sensor clock tick current at time t_s; real-time safe."""
        return math.floor(t_s * self.rate_hz + _TICK_EPS)

    def due(self, t_s: float) -> bool:
        """True when a tick has passed since the last sample; real-time safe."""
        return self.tick_at(t_s) > self._last_tick

    def measure(self, t_s: float, force_n: np.ndarray, torque_nm: np.ndarray) -> FtSample:
        """One sample of the true wrench (sensor frame, force-on-robot) at t_s; real-time safe.

        Draws the noise (if enabled) from this sensor's generator, so the noise sequence depends only on the
        seed and on how many samples were made.
        """
        return self.measure_wrench(t_s, np.concatenate((np.asarray(force_n, dtype=float),
                                                        np.asarray(torque_nm, dtype=float))))

    def measure_wrench(self, t_s: float, wrench: np.ndarray) -> FtSample:
        """`measure` with the true wrench as one (6,) array [f (N), n (N m)]; real-time safe."""
        w = wrench + self.bias
        if self.noise:
            w += self.noise_std * self.normals(6)
        counts, eng = _counts(w, self._scale)
        tick = self.tick_at(t_s)
        sample = FtSample(force_n=eng[:3], torque_nm=eng[3:], counts=counts, seq=self._seq, tick=tick,
                          t_s=t_s)
        self._seq += 1
        self._last_tick = tick
        return sample



class StackedSensors:
    """Several sensor models measured at one instant with shared numpy calls (the plant's two wrists).

    `measure(t, wrenches)` gives exactly the samples `measure_wrench` of each model would: each model draws
    its own noise from its own generator, in model order, and the arithmetic is the same elementwise.
    """

    def __init__(self, models: list[FtSensorModel]):
        """Not real-time safe (stacks the models' constants); the models stay usable one by one."""
        self.models = list(models)
        self.noise = [m.noise for m in self.models]
        self._bias = np.array([m.bias for m in self.models])
        self._std = np.array([m.noise_std for m in self.models])
        self._scale = np.array([m._scale for m in self.models])
        self._normals = np.zeros((len(self.models), 6))
        self._noise = np.array(self.noise, dtype=np.bool_)

    def measure(self, t_s: float, wrenches: np.ndarray, skip: tuple[int, ...] | None = None) -> list[FtSample]:
        """One sample per model of the true wrenches (n, 6) [f, n] at t_s; real-time safe.

        skip: per model, samples to `skip` first (their seq and noise, as FtSensorModel.skip): one draw of
        6 (skip + 1) normals per model then gives the skipped noise and this sample's in the same stream.
        """
        z = self._normals
        for i, m in enumerate(self.models):
            n_skip = 0 if skip is None else skip[i]
            if n_skip < 0:
                raise ValueError(f"cannot skip {n_skip} samples")
            if m.noise:  # the same draws as skip(n_skip) and measure_wrench's 6
                d = m.normals(6 * (n_skip + 1))
                z[i] = d[-6:]
            m._seq += n_skip
        n = len(self.models)
        counts, eng = np.empty((n, 6), dtype=np.int32), np.empty((n, 6))
        _stacked_counts(np.asarray(wrenches, dtype=float), self._bias, self._std, z, self._noise, self._scale,
                        counts, eng)
        out = []
        for i, m in enumerate(self.models):
            tick = m.tick_at(t_s)
            out.append(_sample(eng[i, :3], eng[i, 3:], counts[i], m._seq, tick, t_s))
            m._seq += 1
            m._last_tick = tick
        return out
