"""The demo's weld on a virtual clock over every real socket stays as good as lockstep: the protocol path costs
no force accuracy (so what `weldctl demo` loses beyond this is wall-clock timing)."""

import pytest

from weldctl.planning.plan import Planner
from weldctl.scenario import load_scenario
from weldctl.sim.lockstep import run_lockstep
from weldctl.sim.socket_lockstep import run_socket_lockstep


@pytest.fixture(scope="module")
def lockstep():
    scenario = load_scenario("paper")
    planner = Planner(scenario.cell)
    return run_lockstep(scenario, plan=planner.plan(optimise=False), planner=planner).summary


@pytest.mark.slow
def test_the_weld_over_the_real_sockets_matches_lockstep(lockstep):
    ls = lockstep
    res = run_socket_lockstep("paper")
    assert res["cycles"] > 6000
    # Within 20 % of lockstep or better (the emulated sensors' 50 Hz filter takes noise out: ~0.6x here).
    assert res["rms_internal_force_error_n"] <= 1.2 * ls["rms_internal_force_error_n"], (res, ls)
    assert res["max_internal_force_error_n"] <= 1.2 * ls["max_internal_force_error_n"], (res, ls)
    for m in res["calibration_mass_kg"]:  # calibrate-ft through the daemon over the sockets
        assert abs(m - 0.8) < 1e-3


@pytest.mark.slow
def test_stalls_of_the_simulated_cell_are_caught_up_as_the_drives_had_interpolated(lockstep):
    """Four 20 ms stalls of the simulated cell during the weld (its sockets unread, its ticks owed): over the real
    sockets the catch-ups pass through every cycle's target at its own SYNC instant, so the plant's internal
    force at the catch-up ticks stays within lockstep's largest error. Handling the backlog at one instant and
    taking only the newest target gave 0.16 N here (0.15-0.21 N spikes in `weldctl demo` on the dev VM)."""
    res = run_socket_lockstep("paper", sim_stalls=(800, 2100, 3400, 4700), stall_cycles=4)
    assert res["cycles"] > 6000
    assert 0.0 < res["max_internal_force_error_n_catchup"] <= lockstep["max_internal_force_error_n"], res
    assert res["max_internal_force_error_n"] <= 1.2 * lockstep["max_internal_force_error_n"], res
