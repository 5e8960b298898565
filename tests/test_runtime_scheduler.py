"""Fixed-period scheduler on a virtual clock, cycle statistics against numpy, and the GC budget."""

import gc
import os
import threading

import numpy as np
import pytest

from weldctl.bench.latency import attribute_late_cycles, latency_test, median_rows
from weldctl.errors import WeldctlError
from weldctl.runtime.clock import SLEEPERS, MonotonicClock, VirtualClock
from weldctl.runtime.scheduler import (
    GcBudget,
    Scheduler,
    _status_fields,
    apply_realtime,
    counters_delta,
    read_stat_steal_ticks,
    read_timer_slack_ns,
    realtime_state,
    restore_realtime,
)
from weldctl.runtime.stats import SOLVE, STAGES, WRITE, CycleStats, Histogram

MS = 1_000_000


def test_deadlines_advance_by_exactly_one_period_from_the_start():
    clock = VirtualClock(start_ns=123_456_789)
    sched = Scheduler(0.005, clock, busy_wait_s=0.0002)
    sched.start()
    rng = np.random.default_rng(1)
    for k in range(1, 1001):
        clock.advance_ns(int(rng.integers(0, 4 * MS)))  # work shorter than the period
        assert sched.wait_next() == 0
        assert sched.deadline_ns == 123_456_789 + k * 5 * MS
        assert clock.now_ns() == sched.deadline_ns
    assert sched.cycle == sched.cycles == 1000
    assert sched.overruns == sched.missed_deadlines == sched.consecutive_overruns == 0


def test_overruns_are_counted_and_the_schedule_skips_ahead():
    clock = VirtualClock(0)
    sched = Scheduler(0.005, clock)
    sched.start()
    assert sched.wait_next() == 0 and clock.now_ns() == 5 * MS          # cycle 1
    clock.advance_ns(7 * MS)                                           # 2 ms past deadline 10
    assert sched.wait_next() == 2 * MS                                 # runs at once, late
    assert (sched.deadline_ns, sched.cycle, sched.last_skipped) == (10 * MS, 2, 0)
    assert (sched.overruns, sched.consecutive_overruns, sched.missed_deadlines) == (1, 1, 0)
    clock.advance_ns(4 * MS)                                           # now 16: past 15 by 1 ms
    assert sched.wait_next() == 1 * MS
    assert (sched.overruns, sched.consecutive_overruns) == (2, 2)
    clock.advance_ns(1 * MS)                                           # now 17 < 20: on time again
    assert sched.wait_next() == 0 and clock.now_ns() == 20 * MS
    assert sched.consecutive_overruns == 0 and sched.max_consecutive_overruns == 2
    clock.advance_ns(13 * MS)                                          # now 33: deadlines 25, 30 passed
    assert sched.wait_next() == 0
    assert clock.now_ns() == 35 * MS and sched.deadline_ns == 35 * MS  # rejoined the grid
    assert (sched.missed_deadlines, sched.last_skipped, sched.overruns) == (2, 2, 3)
    assert sched.cycle == 7 and sched.cycles == 5                      # k counts skipped deadlines too
    clock.advance_ns(1 * MS)
    sched.wait_next()
    assert sched.deadline_ns == 40 * MS and sched.consecutive_overruns == 0
    stats = sched.stats
    assert stats["overruns"] == 3 and stats["missed_deadlines"] == 2 and stats["cycles"] == 6
    assert stats["overrun_fraction"] == pytest.approx(0.5)
    assert stats["lateness"]["max_us"] == 2000.0 and stats["lateness"]["count"] == 6


def test_exactly_one_period_late_skips_the_passed_deadlines():
    clock = VirtualClock(0)
    sched = Scheduler(0.005, clock)
    sched.start()
    clock.advance_ns(10 * MS)  # deadlines 5 and 10 have both come
    sched.wait_next()
    assert sched.deadline_ns == 15 * MS and sched.missed_deadlines == 2 and sched.overruns == 1


def test_wait_next_without_start_anchors_at_now():
    clock = VirtualClock(7)
    sched = Scheduler(0.001, clock)
    sched.wait_next()
    assert sched.start_ns == 7 and clock.now_ns() == 7 + MS


def test_rejects_bad_periods():
    with pytest.raises(WeldctlError, match="period_s"):
        Scheduler(0.0, VirtualClock())
    with pytest.raises(WeldctlError, match="busy_wait_s = 0.01"):
        Scheduler(0.005, VirtualClock(), busy_wait_s=0.01)
    with pytest.raises(WeldctlError, match="timer_slack_ns = -1"):
        Scheduler(0.005, VirtualClock(), timer_slack_ns=-1)


def test_from_config(cell):
    sched = Scheduler.from_config(cell.scheduler, VirtualClock())
    assert sched.period_s == pytest.approx(cell.scheduler.period_s)
    assert sched.busy_wait_ns == round(cell.scheduler.busy_wait_s * 1e9)
    assert sched.timer_slack_ns == cell.scheduler.timer_slack_ns


def test_start_sets_the_timer_slack_of_its_own_thread_on_a_real_clock_only():
    main_slack = read_timer_slack_ns()
    virtual = Scheduler(0.005, VirtualClock(), timer_slack_ns=7)
    virtual.start()
    assert virtual.timer_slack_ns_in_effect == -1 and read_timer_slack_ns() == main_slack
    if os.sched_getscheduler(0) != os.SCHED_OTHER or main_slack < 0:
        pytest.skip("the kernel reports no settable slack for this thread (RT policy or no /proc)")
    seen = {}

    def body():  # slack is per thread: set it in a fresh one and leave this thread's alone
        clock = MonotonicClock()
        try:
            sched = Scheduler(0.005, clock, timer_slack_ns=7)
            sched.start()
            seen["in_effect"], seen["read"] = sched.timer_slack_ns_in_effect, read_timer_slack_ns()
            seen["stats"] = sched.stats["timer_slack_ns"]
        finally:
            clock.close()

    th = threading.Thread(target=body)
    th.start()
    th.join()
    assert seen == {"in_effect": 7, "read": 7, "stats": 7}
    assert read_timer_slack_ns() == main_slack


class WakeReportingClock(VirtualClock):
    """A virtual clock that reports scripted kernel wake-up lateness (-1: the call did not sleep)."""

    def __init__(self, wakes_ns):
        super().__init__(0)
        self._wakes = iter(wakes_ns)
        self.last_wake_late_ns = -1

    def sleep_until_ns(self, deadline_ns, spin_ns=0):
        super().sleep_until_ns(deadline_ns, spin_ns)
        self.last_wake_late_ns = next(self._wakes)


def test_wake_lateness_is_recorded_only_for_calls_that_slept():
    wakes = [120_000, -1, 80_000, 310_000, -1]
    sched = Scheduler(0.005, WakeReportingClock(wakes), busy_wait_s=0.0003)
    sched.start()
    for _ in wakes:
        assert sched.wait_next() == 0  # the virtual clock lands on the deadline whatever the wake report
    w = sched.stats["wake_lateness"]
    assert w["count"] == 3 and w["max_us"] == 310.0
    assert sched.stats["lateness"]["count"] == 5
    sched.reset_stats()
    assert sched.stats["wake_lateness"]["count"] == 0


@pytest.mark.parametrize("sleeper", SLEEPERS)
def test_monotonic_clock_never_wakes_early(sleeper):
    clock = MonotonicClock(sleeper)
    try:
        for spin_ns in (0, 200_000):
            t0 = clock.now_ns()
            deadline = t0 + 2 * MS
            clock.sleep_until_ns(deadline, spin_ns)
            assert clock.now_ns() >= deadline
            assert clock.last_wake_late_ns >= 0  # it slept, so the wake-up was measured
        past = clock.now_ns() - MS
        clock.sleep_until_ns(past)  # a deadline already gone returns at once
        assert clock.last_wake_late_ns == -1
    finally:
        clock.close()


def test_latency_test_on_a_virtual_clock_is_exact():
    r = latency_test(1.0, 0.005, 0.0002, VirtualClock())
    assert r["cycles"] == 200 and r["overruns"] == 0 and r["lateness_max_us"] == 0.0
    assert r["late_cycles"] == r["late_cycles_run_delay"] == 0 and r["realtime"] is None
    assert r["timer_slack_ns"] == -1 and r["busy_wait_s"] == pytest.approx(0.0002)
    for key in ("steal_ms", "run_delay_ms", "involuntary_ctxt_switches", "voluntary_ctxt_switches", "cpu_percent",
                "wake_p99_us"):
        assert key in r, key


def test_late_cycles_are_attributed_to_the_run_queue_when_it_explains_half_or_more():
    lateness = [0, 150_000, 250_000, 1_000_000, 3_000_000, 400_000]
    delay = [0, 150_000, 0, 600_000, 1_000_000, 200_000]
    # over 200 us: 250 us (no delay), 1 ms (0.6 ms delay: explained), 3 ms (1 ms: not), 400 us (200 us: explained)
    assert attribute_late_cycles(lateness, delay, 200_000) == (4, 2)
    assert attribute_late_cycles([], [], 200_000) == (0, 0)


def test_median_rows_per_configuration():
    runs = {"a": [{"x": 1.0}, {"x": 9.0}, {"x": 3.0}], "b": [], "c": [{"x": 2.0}, {"x": 4.0}]}
    assert median_rows(runs, keys=("x",)) == {"a": {"x": 3.0}, "c": {"x": 3.0}}


def test_proc_parsers_and_counter_deltas():
    stat = "cpu  834507 189 46601 1047997 1733 0 2564 2364 0 0\ncpu0 1 2 3 4 5 6 7 8 9 10\n"
    assert read_stat_steal_ticks(stat) == 2364
    assert read_stat_steal_ticks("cpu  1 2 3 4\n") == 0  # old kernels without the column
    status = "Name:\tpython\nVmLck:\t   12 kB\nvoluntary_ctxt_switches:\t800\nnonvoluntary_ctxt_switches:\t3\n"
    assert _status_fields(status, ("VmLck", "nonvoluntary_ctxt_switches")) == {
        "VmLck": 12, "nonvoluntary_ctxt_switches": 3}
    a = {"wall_ns": 0, "cpu_ns": 0, "steal_ns": 10_000_000, "run_delay_ns": 5_000, "voluntary_ctxt_switches": 10,
         "nonvoluntary_ctxt_switches": -1}
    b = {"wall_ns": 2_000_000_000, "cpu_ns": 100_000_000, "steal_ns": 40_000_000, "run_delay_ns": 3_005_000,
         "voluntary_ctxt_switches": 410, "nonvoluntary_ctxt_switches": 7}
    d = counters_delta(a, b)
    assert d == {"steal_ms": 30.0, "run_delay_ms": 3.0, "voluntary_ctxt_switches": 400,
                 "involuntary_ctxt_switches": -1, "cpu_percent": 5.0}


def test_realtime_state_round_trips_through_restore():
    before = realtime_state()
    assert before["policy"] in ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
    assert before["cpus"] and before["locked_kb"] >= -1
    changed = False
    try:
        os.sched_setaffinity(0, {before["cpus"][0]})
        if before["policy"] == "SCHED_OTHER":
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))  # needs no privilege
        changed = True
        now = realtime_state()
        assert now["cpus"] == before["cpus"][:1]
        assert before["policy"] != "SCHED_OTHER" or now["policy"] == "SCHED_BATCH"
    finally:
        warnings = restore_realtime(before)
    assert changed and warnings == []
    after = realtime_state()
    assert (after["policy"], after["priority"], after["cpus"]) == (before["policy"], before["priority"],
                                                                    before["cpus"])


def test_apply_realtime_returns_warnings_not_exceptions():
    # An impossible CPU index must come back as a warning naming the setting.
    warnings = apply_realtime(cpu=1023, fifo_priority=0, mlockall=False, timer_slack_ns=0)
    assert len(warnings) == 1 and "scheduler.cpu = 1023" in warnings[0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_histogram_percentiles_match_numpy_within_a_bin(seed):
    rng = np.random.default_rng(seed)
    samples = np.concatenate((rng.lognormal(np.log(30_000), 0.6, 20_000),      # ~30 us body
                              rng.uniform(0, 2_000_000, 200))).astype(np.int64)  # a 2 ms tail
    h = Histogram(bin_ns=1000, n_bins=5000, ring_size=1024)
    for v in samples:
        h.record(int(v))
    for q in (0.5, 0.99, 0.999):
        exact = np.percentile(samples, 100 * q, method="inverted_cdf")
        assert abs(h.quantile_ns(q) - exact) <= 500.0  # half a bin: the bin midpoint
        # numpy's default interpolates between neighbouring order statistics: add their gap in the sparse tail.
        srt = np.sort(samples)
        r = int(np.ceil(q * samples.size)) - 1
        gap = srt[r + 1] - srt[r - 1]
        assert abs(h.quantile_ns(q) - np.percentile(samples, 100 * q)) <= 1000.0 + gap
    s = h.summary_us()
    assert s["max_us"] == samples.max() / 1e3 and s["count"] == samples.size
    assert s["mean_us"] == pytest.approx(samples.mean() / 1e3)
    assert np.array_equal(h.recent_ns(), samples[-1024:])
    assert h.counts().sum() == samples.size


def test_histogram_overflow_and_negative_samples():
    h = Histogram(bin_ns=1000, n_bins=10, ring_size=8)
    for v in (500, 20_000, 30_000, -5):
        h.record(v)
    assert h.negative == 1 and h.summary_us()["overflow"] == 2
    assert h.quantile_ns(1.0) == 30_000.0  # in the overflow bin: the exact max
    assert h.quantile_ns(0.25) == 500.0    # bin 0's midpoint, half a bin from the true 0
    assert np.array_equal(h.recent_ns(), [500, 20_000, 30_000, 0])


def test_stage_timer_charges_each_stage_its_own_interval():
    times = [0, 1_000, 4_000, 9_000, 9_500, 20_000, 21_000, 21_300, 25_000, 40_000, 40_000]
    it = iter(times)
    stats = CycleStats(timer_ns=lambda: next(it))
    stats.begin()
    for stage in range(len(STAGES)):
        stats.lap(stage)
    stats.end()
    deltas = np.diff(times[:9])
    for stage, h in enumerate(stats.stage):
        assert h.count == 1 and h.max_ns == deltas[stage]
    assert stats.compute.max_ns == 40_000
    snap = stats.snapshot()
    assert set(snap["stages"]) == set(STAGES) and snap["cycles"] == 1
    assert snap["stages"]["solve"]["max_us"] == deltas[SOLVE] / 1e3
    assert snap["stages"]["write"]["p50_us"] == pytest.approx(deltas[WRITE] / 1e3)


def test_recording_creates_no_gc_tracked_objects():
    stats = CycleStats()
    sched = Scheduler(0.001, VirtualClock())
    sched.start()
    for _ in range(50):  # warm any lazily built state
        stats.begin()
        stats.lap(0)
        stats.end()
        stats.record_lateness(sched.wait_next())
    gc.collect()
    was = gc.isenabled()
    gc.disable()
    try:
        before = gc.get_count()[0]
        for _ in range(5000):
            stats.begin()
            for s in range(len(STAGES)):
                stats.lap(s)
            stats.end()
            stats.record_lateness(sched.wait_next())
        after = gc.get_count()[0]
    finally:
        if was:
            gc.enable()
    assert after - before < 10  # 5000 cycles: allocations of containers would count thousands


def test_gc_budget_collects_on_its_schedule():
    budget = GcBudget(every_cycles=5, full_every_steps=2)
    try:
        frozen = budget.warm_up_done()
        assert frozen > 0 and not gc.isenabled()
        for _ in range(4):
            budget.step()
        assert budget.collections == 0
        budget.step()
        assert budget.collections == 1
        for _ in range(15):
            budget.step()
        assert budget.collections == 4
        a = []
        a.append(a)  # a reference cycle: only a collection frees it
        del a
        for _ in range(5):
            budget.step()
        assert budget.collected >= 1
    finally:
        budget.restore()
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_bench_latency_cli_reports_what_was_in_effect_and_restores_it(capsys):
    import json

    from weldctl.cli import main

    before = realtime_state()
    assert main(["bench", "latency", "--json", "--seconds", "0.05", "--sleeper", "nanosleep",
                 "--busy-wait-us", "250", "--slack-ns", "3"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["cycles"] == 10 and r["sleeper"] == "nanosleep" and r["busy_wait_s"] == pytest.approx(250e-6)
    assert r["realtime"]["policy"] == before["policy"]
    if before["policy"] == "SCHED_OTHER":
        assert r["timer_slack_ns"] == 3 == r["realtime"]["timer_slack_ns"]
    assert 0 <= r["late_cycles_run_delay"] <= r["late_cycles"] <= r["cycles"]
    assert r["lateness_p50_us"] <= r["lateness_p99_us"] <= r["lateness_max_us"]
    after = realtime_state()
    assert (after["policy"], after["cpus"], after["timer_slack_ns"]) == (before["policy"], before["cpus"],
                                                                         before["timer_slack_ns"])
    assert main(["bench", "latency", "--seconds", "0"]) == 1


def test_numba_signatures_counts_what_the_weldctl_kernels_hold():
    """The daemon's stall detector: the count grows by one when a weldctl kernel meets a new argument type."""
    import numpy as np

    from weldctl.runtime import safety
    from weldctl.runtime.stats import numba_dispatchers, numba_signatures

    safety.warm_up()
    kernels = numba_dispatchers()  # as the daemon takes them before its loop
    before = numba_signatures()
    assert before >= 1 and numba_signatures(kernels) == before
    out = np.zeros(18, dtype=np.float32)  # a dtype the daemon never passes: one more signature
    safety.sent_reference_kernel(np.zeros((8, 18), np.float32), 0, np.ones(18, np.int64), np.zeros(18, np.int64), 3,
                                 out)
    assert numba_signatures() == before + 1 and numba_signatures(kernels) == before + 1
