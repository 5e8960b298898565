"""Preallocated cycle statistics: stage compute times and wake-up lateness, summarised off the hot path.

Recording in the cycle touches only preallocated `array.array` slots and int attributes: it creates no
container objects, so it never advances the garbage collector's allocation counter. Percentiles are computed
by `snapshot()`, which allocates and is called from the publish stage at a low rate or from the CLI.
"""

from __future__ import annotations

import time
from array import array
from collections.abc import Callable, Sequence

import numpy as np

STAGES = ("read", "estimate", "update", "solve", "interpolate", "check", "write", "publish")
READ, ESTIMATE, UPDATE, SOLVE, INTERPOLATE, CHECK, WRITE, PUBLISH = range(len(STAGES))
QUANTILES = (("p50", 0.5), ("p99", 0.99), ("p999", 0.999))


class Histogram:
    """Fixed-width bins of `bin_ns` from 0 up to `n_bins * bin_ns`, one overflow bin, exact max and sum,
    and a ring of the last `ring_size` raw samples.

    Negative samples (a clock that misbehaved) land in bin 0 and are counted in `negative`.
    """

    def __init__(self, bin_ns: int = 1000, n_bins: int = 20_000, ring_size: int = 4096) -> None:
        if bin_ns <= 0 or n_bins <= 0 or ring_size <= 0:
            raise ValueError(f"bin_ns = {bin_ns}, n_bins = {n_bins}, ring_size = {ring_size} "
                             "must be positive")
        self.bin_ns = int(bin_ns)
        self.n_bins = int(n_bins)
        self.ring_size = int(ring_size)
        self._counts = array("q", bytes(8 * (self.n_bins + 1)))  # last slot is the overflow bin
        self._ring = array("q", bytes(8 * self.ring_size))
        self.reset()

    def reset(self) -> None:
        """Forget every sample. Real-time safe (no allocation), but meant for setup."""
        for i in range(self.n_bins + 1):
            self._counts[i] = 0
        self.count = 0
        self.sum_ns = 0
        self.max_ns = 0
        self.min_ns = 0
        self.negative = 0
        self._head = 0

    def record(self, value_ns: int) -> None:
        """Add one sample in ns. Real-time safe: no allocation beyond the int arithmetic itself."""
        if value_ns < 0:
            self.negative += 1
            value_ns = 0
        b = value_ns // self.bin_ns
        if b > self.n_bins:
            b = self.n_bins
        self._counts[b] += 1
        self._ring[self._head] = value_ns
        self._head += 1
        if self._head == self.ring_size:
            self._head = 0
        if self.count == 0:
            self.max_ns = value_ns
            self.min_ns = value_ns
        elif value_ns > self.max_ns:
            self.max_ns = value_ns
        elif value_ns < self.min_ns:
            self.min_ns = value_ns
        self.count += 1
        self.sum_ns += value_ns

    def counts(self) -> np.ndarray:
        """A copy of the bin counts, overflow bin last. Not real-time safe."""
        return np.array(self._counts, dtype=np.int64)

    def recent_ns(self) -> np.ndarray:
        """The last min(count, ring_size) raw samples, oldest first. Not real-time safe."""
        ring = np.frombuffer(self._ring, dtype=np.int64)
        if self.count < self.ring_size:
            return ring[: self.count].copy()
        return np.concatenate((ring[self._head :], ring[: self._head]))

    def quantile_ns(self, q: float) -> float:
        """The q-quantile of every sample so far, to within half a bin (exact when it falls in the overflow
        bin: then the recorded max). NaN when empty. Not real-time safe."""
        return self.quantiles_ns((q,))[0]

    def quantiles_ns(self, qs: Sequence[float]) -> list[float]:
        """`quantile_ns` of several q at the cost of one pass over the bins. Not real-time safe."""
        if self.count == 0:
            return [float("nan")] * len(qs)
        cum = np.cumsum(np.frombuffer(self._counts, dtype=np.int64))
        # The order statistic of rank ceil(q n) (1-based), i.e. numpy's "inverted_cdf" percentile.
        ranks = np.maximum(1, np.ceil(np.asarray(qs, dtype=float) * self.count)).astype(np.int64)
        out = []
        for b in np.searchsorted(cum, ranks).tolist():
            if b >= self.n_bins:
                out.append(float(self.max_ns))
            else:
                out.append(float(min(max((b + 0.5) * self.bin_ns, self.min_ns), self.max_ns)))
        return out

    def summary_us(self) -> dict:
        """Plain numbers in µs: count, mean, p50, p99, p99.9, max, overflow (samples above the last bin)."""
        out = {"count": self.count, "mean_us": self.sum_ns / self.count / 1e3 if self.count else 0.0}
        values = self.quantiles_ns([q for _, q in QUANTILES]) if self.count else [0.0] * len(QUANTILES)
        for (key, _), v in zip(QUANTILES, values, strict=True):
            out[f"{key}_us"] = v / 1e3
        out["max_us"] = self.max_ns / 1e3
        out["overflow"] = int(self._counts[self.n_bins])
        return out


class CycleStats:
    """Per-stage compute time, whole-cycle compute time and wake-up lateness of the fixed cycle.

    In the cycle: `begin()` once after waking, `lap(STAGE)` after each stage, `end()` after the last one;
    `record_lateness(ns)` with what the scheduler's `wait_next()` returned. A stage that was skipped in a
    cycle is simply not lapped; the time since the previous mark is then charged to the next lapped stage.
    """

    def __init__(
        self,
        stages: Sequence[str] = STAGES,
        *,
        bin_ns: int = 1000,
        n_bins: int = 20_000,
        ring_size: int = 4096,
        timer_ns: Callable[[], int] = time.perf_counter_ns,
    ) -> None:
        self.stages = tuple(stages)
        self.stage = [Histogram(bin_ns, n_bins, ring_size) for _ in self.stages]
        self.compute = Histogram(bin_ns, n_bins, ring_size)
        self.lateness = Histogram(bin_ns, n_bins, ring_size)
        self._timer_ns = timer_ns
        self._t_begin_ns = 0
        self._t_mark_ns = 0
        self.cycles = 0

    def begin(self) -> None:
        """Start timing one cycle. Real-time safe."""
        t = self._timer_ns()
        self._t_begin_ns = t
        self._t_mark_ns = t

    def lap(self, stage: int) -> None:
        """Charge the time since the previous mark to `stage` (an index into `stages`). Real-time safe."""
        t = self._timer_ns()
        self.stage[stage].record(t - self._t_mark_ns)
        self._t_mark_ns = t

    def end(self) -> None:
        """Record the whole cycle's compute time. Real-time safe."""
        self.compute.record(self._timer_ns() - self._t_begin_ns)
        self.cycles += 1

    def record_lateness(self, lateness_ns: int) -> None:
        """Record one wake-up lateness in ns. Real-time safe."""
        self.lateness.record(lateness_ns)

    def reset(self) -> None:
        """Forget every sample (e.g. after warm-up). Not meant for the cycle."""
        for h in self.stage:
            h.reset()
        self.compute.reset()
        self.lateness.reset()
        self.cycles = 0

    def snapshot(self) -> dict:
        """Plain numbers: {"cycles", "lateness": {...}, "compute": {...}, "stages": {name: {...}}}, all in µs.
        Not real-time safe (allocates); about 0.6 ms with the default bins on the dev box, so at most
        once a second from the publish stage, or on a CLI request."""
        return {
            "cycles": self.cycles,
            "lateness": self.lateness.summary_us(),
            "compute": self.compute.summary_us(),
            "stages": {name: h.summary_us() for name, h in zip(self.stages, self.stage, strict=True)},
        }


def numba_dispatchers() -> list:
    """Every numba kernel (CPUDispatcher) of the loaded weldctl modules. Not real-time safe (walks the modules,
    ~0.3 ms): the daemon takes the list once before its loop and counts signatures on it (`numba_signatures`)."""
    import sys

    try:
        from numba.core.registry import CPUDispatcher
    except ImportError:
        return []
    return [value for name, module in list(sys.modules.items()) if module is not None and name.startswith("weldctl")
            for value in list(vars(module).values()) if isinstance(value, CPUDispatcher)]


def numba_signatures(dispatchers: list | None = None) -> int:
    """How many compiled signatures the kernels hold (compiled here or loaded from the on-disk cache: both take
    milliseconds to seconds, so the count must not grow once the loop runs; the daemon reports the growth in
    `stats`). dispatchers: a list from numba_dispatchers() (a few microseconds), None to walk the modules now."""
    return sum(len(d.signatures) for d in (numba_dispatchers() if dispatchers is None else dispatchers))
