"""The safety monitors as pure functions: analytic cases for each check, its limit and its message."""

import numpy as np
import pytest

from weldctl.config import load_cell
from weldctl.runtime import safety
from weldctl.runtime.safety import Limits, MonitorState


@pytest.fixture(scope="module")
def lim():
    return Limits.from_cell(load_cell())


def test_sensor_sequence_must_advance_modulo_2_32(lim):
    ms = MonitorState(lim)
    z = np.zeros(3)
    assert safety.sensor_sample(ms, lim, 0, 2**32 - 1, 0, z, z) == safety.OK
    assert safety.sensor_sample(ms, lim, 0, 0, 0, z, z) == safety.OK  # wrapped: newer
    assert safety.sensor_sample(ms, lim, 0, 0, 0, z, z) == safety.STALE  # duplicate
    assert safety.sensor_sample(ms, lim, 0, 2**32 - 5, 0, z, z) == safety.STALE  # older
    assert ms.ft_stale[0] == 2
    ages = np.array([lim.sensor_timeout_cycles + 1, 0])
    t = safety.check_sensors(ms, lim, ages, 7)
    assert t.source == "sensor ft1" and "sequence stale" in t.message and t.blind and t.cycle == 7
    assert safety.check_sensors(ms, lim, np.array([lim.sensor_timeout_cycles, 0]), 8) is None


@pytest.mark.parametrize("status, force, verdict, fragment", [
    (0x4, (0.0, 0.0, 1.0), safety.STATUS, "status 0x00000004"),
    (0, (0.0, np.nan, 1.0), safety.NAN, "not finite"),
    (0, (0.0, 0.0, 1500.0), safety.RANGE, "reading 1500.0 outside its range 1000.0"),
])
def test_a_bad_sample_is_rejected_and_trips_in_the_same_cycle(lim, status, force, verdict, fragment):
    ms = MonitorState(lim)
    assert safety.sensor_sample(ms, lim, 1, 10, status, force, np.zeros(3)) == verdict
    t = safety.check_sensors(ms, lim, np.zeros(2, int), 3)
    assert t.source == "sensor ft2" and fragment in t.message and t.blind
    assert safety.check_sensors(ms, lim, np.zeros(2, int), 4) is None  # reported once


def test_overruns_in_a_row_and_as_a_fraction_of_one_second():
    # The hardware limit (1 % in 1 s); the simulated cell's file allows 5 % for a shared machine.
    lim = Limits.from_cell(load_cell(overrides={"safety": {"overrun_fraction_limit": 0.01}}))
    ms = MonitorState(lim)
    assert [safety.check_overrun(ms, lim, True, c) is None for c in range(3)] == [True, True, False]
    ms = MonitorState(lim)
    trips = []
    for c in range(200):  # every 50th cycle late: 1 % of 200 is 2, the third one trips
        trips.append(safety.check_overrun(ms, lim, c % 50 == 0, c))
    first = next(i for i, t in enumerate(trips) if t is not None)
    assert first == 100 and "3 overruns in the last 200 cycles (1.5 %)" in trips[first].message


def test_a_discontinuous_command_is_rejected_and_the_substitute_brakes(lim):
    ms = MonitorState(lim)
    q = np.zeros(18)
    ms.reset_commands(q)
    dt, a = lim.period_s, lim.acc_max_rad_s2
    for c in range(1, 4):  # at rest, then just below the acceleration limit (finite differences of a parabola)
        assert safety.check_command(ms, lim, q + 0.49 * a * (c * dt) ** 2, c) is None
    jump = ms.q_prev.copy()
    jump[5] += 0.1
    t = safety.check_command(ms, lim, jump, 9)
    assert t.source == "command transfer1.j6" and "velocity" in t.message and "rejected" in t.message
    out = np.zeros(18)
    v0 = ms.v_prev.copy()
    safety.substitute_command(ms, lim, out)
    assert np.all(np.abs(ms.v_prev) <= np.maximum(np.abs(v0) - a * dt, 0.0) + 1e-12)
    assert safety.check_command(ms, lim, out + ms.v_prev * dt, 10) is None


def test_position_limits(lim):
    ms = MonitorState(lim)
    q = (lim.pos_min_rad + lim.pos_max_rad) / 2
    q[13] = lim.pos_max_rad[13] + 0.01
    t = safety.check_command(ms, lim, q, 1)
    assert t.source == "command welder.j2" and "position" in t.message


def test_force_limits_and_a_crosscheck_that_must_persist(lim):
    ms = MonitorState(lim)
    z6, z12 = np.zeros(6), np.zeros(12)
    h_int = np.array([0, 0, 61.0, 0, 0, 0])
    t = safety.check_forces(ms, lim, z12, h_int, z6, z6, 5)
    assert t.message == "internal force 61.0 N above limit 60.0 N at cycle 5" and not t.blind
    h_ext = np.array([0, 70.0, 0, 0, 0, 0])
    t = safety.check_forces(ms, lim, z12, z6, h_ext, z6, 6)
    assert t.source == "external force" and t.value == 70.0 and t.blind
    off = np.array([0, 0, lim.crosscheck_n + 1, 0, 0, 0])
    got = [safety.check_forces(ms, lim, z12, z6, off, z6, c) for c in range(lim.crosscheck_cycles)]
    assert all(x is None for x in got[:-1]) and got[-1].source == "sensor cross-check"
    ms.crosscheck_run = 0
    for c in range(3 * lim.crosscheck_cycles):  # an intermittent disagreement never persists long enough
        assert safety.check_forces(ms, lim, z12, z6, off if c % 2 else z6, z6, c) is None
    h_meas = z12.copy()
    h_meas[9:12] = (0, 0, 10.5)
    assert "wrist torque at ft2 10.50 N m" in safety.check_forces(ms, lim, h_meas, z6, z6, z6, 1).message


def test_following_error_torch_and_collision(lim):
    q = np.zeros(18)
    fb = q.copy()
    fb[7] = 0.06
    t = safety.check_following(lim, q, fb, 2)
    assert t.source == "following transfer2.j2" and t.category == 1
    assert safety.check_torch(lim, 0.0021, 3).message == "torch 2.10 mm from the seam, limit 2.00 mm at cycle 3"
    assert safety.check_torch(lim, 0.0019, 3) is None
    assert safety.check_collision(lim, 0b10, 4) is None
    assert safety.check_collision(lim, 0b11, 4).source == "collision"


def test_following_reference_is_the_command_as_old_as_the_feedback():
    """The following-error reference of axis i is the command sent delay_i + age_i cycles ago (age capped at
    age_max): a TPDO that arrived a cycle late is compared with the command it answered, not a newer one."""
    rng = np.random.default_rng(7)
    rows, n = 8, 18
    for _ in range(200):
        ring = rng.normal(size=(rows, n))
        cycle = int(rng.integers(0, 10_000))
        delay = rng.integers(1, 4, size=n).astype(np.int64)
        age = rng.integers(0, 9, size=n).astype(np.int64)
        age_max = int(rng.integers(0, 5))
        out = np.zeros(n)
        safety.sent_reference_kernel(ring, cycle, delay, age, age_max, out)
        for i in range(n):
            assert out[i] == ring[(cycle - delay[i] - min(age[i], age_max)) % rows, i]
