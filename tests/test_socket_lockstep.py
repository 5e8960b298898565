"""The demo's weld on a virtual clock over every real socket stays as good as lockstep: the protocol path costs
no force accuracy (so what `weldctl demo` loses beyond this is wall-clock timing)."""

import pytest

from weldctl.planning.plan import Planner
from weldctl.runtime.lockstep import run_lockstep
from weldctl.scenario import load_scenario
from weldctl.sim.socket_lockstep import run_socket_lockstep


@pytest.mark.slow
def test_the_weld_over_the_real_sockets_matches_lockstep():
    scenario = load_scenario("paper")
    planner = Planner(scenario.cell)
    ls = run_lockstep(scenario, plan=planner.plan(optimise=False), planner=planner).summary
    res = run_socket_lockstep("paper")
    assert res["cycles"] > 6000
    # Within 20 % of lockstep or better (the emulated sensors' 50 Hz filter takes noise out: ~0.6x here).
    assert res["rms_internal_force_error_n"] <= 1.2 * ls["rms_internal_force_error_n"], (res, ls)
    assert res["max_internal_force_error_n"] <= 1.2 * ls["max_internal_force_error_n"], (res, ls)
    for m in res["calibration_mass_kg"]:  # calibrate-ft through the daemon over the sockets
        assert abs(m - 0.8) < 1e-3
