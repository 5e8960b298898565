"""Multi-pass welds and weaving (docs/PASSES.md): the weave profile, the pass config, and a three-pass plan."""

import numpy as np
import pinocchio as pin
import pytest

from weldctl.config import Weave, load_cell
from weldctl.errors import ConfigError, PlanningError
from weldctl.paths import REPO_ROOT
from weldctl.planning.passes import weave_profile
from weldctl.planning.plan import Planner
from weldctl.scenario import load_scenario

PERIOD = 0.005


def test_zigzag_weave_reaches_both_edges_dwells_there_at_its_frequency_within_its_jerk():
    w = Weave(pattern="zigzag", amplitude_m=0.003, frequency_hz=1.0, dwell_s=0.15, accel_max_m_s2=0.5,
              jerk_max_m_s3=20.0)
    x = weave_profile(w, 12.0, PERIOD)
    assert len(x) == int(round(12.0 / PERIOD)) + 1
    assert x.max() == pytest.approx(0.003, abs=1e-15) and x.min() == pytest.approx(-0.003, abs=1e-15)
    # At rest in the centre at both ends.
    assert x[0] == 0.0 and abs(x[-1]) < 1e-15 and abs(x[-2]) < 1e-12
    # Each dwell: the samples held at an edge, in runs of dwell_s (one sample more: the arrival).
    at_edge = np.abs(np.abs(x) - 0.003) < 1e-12
    starts = np.flatnonzero(np.diff(at_edge.astype(int)) == 1) + 1
    ends = np.flatnonzero(np.diff(at_edge.astype(int)) == -1) + 1
    runs = (ends - starts[:len(ends)]) * PERIOD
    assert np.all(np.abs(runs - 0.15) <= 1.5 * PERIOD), runs
    # Arrivals at +A every 1/f, at -A half a period later.
    arrive_plus = starts[x[starts] > 0] * PERIOD
    np.testing.assert_allclose(np.diff(arrive_plus), 1.0, atol=1.5 * PERIOD)
    arrive_minus = starts[x[starts] < 0] * PERIOD
    np.testing.assert_allclose(arrive_minus[:len(arrive_plus)] - arrive_plus[:len(arrive_minus)], 0.5,
                               atol=1.5 * PERIOD)
    assert len(arrive_plus) >= 10
    # Jerk-limited: the sampled third difference within the limit, and so acceleration.
    assert np.abs(np.diff(x, 3)).max() / PERIOD**3 <= 20.0 * (1 + 1e-6)
    assert np.abs(np.diff(x, 2)).max() / PERIOD**2 <= 0.5 * (1 + 1e-6)


def test_no_weave_is_zero_and_an_impossible_weave_is_refused_naming_its_limits():
    assert not weave_profile(Weave(), 3.0, PERIOD).any()
    fast = Weave(pattern="zigzag", amplitude_m=0.01, frequency_hz=5.0, accel_max_m_s2=0.5, jerk_max_m_s3=20.0)
    with pytest.raises(PlanningError, match="accel_max_m_s2 = 0.5 / jerk_max_m_s3 = 20.0 to cross 20 mm"):
        weave_profile(fast, 3.0, PERIOD)


def test_a_dwell_longer_than_half_a_weave_is_a_config_error():
    over = {"seam": {"passes": [{"name": "cap", "travel_speed_m_s": 0.006,
                                 "weave": {"pattern": "zigzag", "amplitude_m": 0.002, "frequency_hz": 2.0,
                                           "dwell_s": 0.3}}]}}
    with pytest.raises(ConfigError, match=r"seam.passes\[0\].weave.dwell_s = 0.3 must be below half a weave "
                                          r"period, 0.5 / frequency_hz = 0.25 s"):
        load_cell(overrides=over)


@pytest.fixture(scope="module")
def multipass(tmp_path_factory):
    cell = load_scenario("multipass").cell
    planner = Planner(cell)
    plan = planner.plan(optimise=False)
    out = tmp_path_factory.mktemp("multipass")
    plan.save(out)
    with np.load(out / "passes.npz") as z:
        segs = {k: z[k] for k in z.files}
    return cell, planner, plan, segs


def welder_tcp_world(cell, q):
    r = cell.welder
    model = pin.buildModelFromUrdf(str(REPO_ROOT / "config" / r.urdf))
    data = model.createData()
    fid = model.getFrameId(r.flange_frame)
    T = np.zeros((len(q), 4, 4))
    for k, qk in enumerate(q[:, 12:18]):
        pin.framesForwardKinematics(model, data, qk)
        T[k] = r.T_base_world @ data.oMf[fid].homogeneous @ r.T_tcp_flange
    return T


def test_three_passes_and_two_arc_off_returns_run_back_to_back(multipass):
    cell, planner, plan, segs = multipass
    assert [str(n) for n in segs["names"]] == ["root", "to fill", "fill", "to cap", "cap"]
    assert [str(k) for k in segs["kinds"]] == ["weld", "reposition", "weld", "reposition", "weld"]
    assert [p["arc"] for p in plan.summary["passes"]] == [True, False, True, False, True]
    for i in range(4):
        np.testing.assert_allclose(segs[f"seg{i}_q"][-1], segs[f"seg{i + 1}_q"][0], atol=1e-9)
    np.testing.assert_allclose(segs["seg0_q"][0, :12], plan.q[0, :12], atol=1e-12)


def test_each_pass_puts_the_torch_on_its_offset_path_flat_with_rigid_grasps_and_limits_kept(multipass):
    cell, planner, plan, segs = multipass
    F_d = planner.traj.F_d
    geo = planner.traj.geometry
    period = cell.scheduler.period_s
    lim = {k: np.concatenate([getattr(r.joints, k) for r in cell.robots])
           for k in ("vel_max_rad_s", "acc_max_rad_s2", "jerk_max_rad_s3")}
    for i, name in enumerate(str(n) for n in segs["names"]):
        q, theta, off, Tw = (segs[f"seg{i}_{k}"] for k in ("q", "theta", "offset_weld_m", "T_workpiece_world"))
        tip = welder_tcp_world(cell, q[::4])[:, :3, 3]
        seam_w = np.einsum("nij,nj->ni", Tw[::4, :3, :3], geo.point(theta[::4])) + Tw[::4, :3, 3]
        assert np.linalg.norm(tip - (seam_w + off[::4] @ F_d.T), axis=1).max() <= 1e-4, name
        b_w = np.einsum("nij,nj->ni", Tw[:, :3, :3], geo.bisector(theta))
        assert np.degrees(np.arccos(np.clip(b_w[:, 2], -1, 1))).max() <= 0.1, name
        for key, order in (("vel_max_rad_s", 1), ("acc_max_rad_s2", 2), ("jerk_max_rad_s3", 3)):
            assert np.all(np.abs(np.diff(q, n=order, axis=0)) / period**order <= lim[key] * (1 + 1e-9)), (name, key)
        s = plan.summary["passes"][i]
        assert s["min_clearance_m"] > 0 and s["max_grasp_drift_m"] < 1e-9, name
    fill = plan.summary["passes"][2]
    assert fill["offset_bisector_m"] == 0.003


def test_the_object_path_is_the_single_pass_one_and_only_the_torch_moves_off_it(multipass):
    cell, planner, plan, segs = multipass
    # The fill pass runs at the single pass's 10 mm/s: the same samples, the same transfer joints, exactly.
    np.testing.assert_array_equal(segs["seg2_theta"], plan.theta)
    np.testing.assert_allclose(segs["seg2_q"][:, :12], plan.q[:, :12], atol=1e-12)
    np.testing.assert_allclose(segs["seg2_T_workpiece_world"], plan.T_workpiece_world, atol=1e-15)
    assert np.abs(segs["seg2_q"][:, 12:] - plan.q[:, 12:]).max() > 1e-3


def test_the_cap_weaves_across_the_seam_and_the_return_lifts_the_torch(multipass):
    cell, planner, plan, segs = multipass
    F_d = planner.traj.F_d
    geo = planner.traj.geometry
    q, theta, Tw = segs["seg4_q"], segs["seg4_theta"], segs["seg4_T_workpiece_world"]
    tip = welder_tcp_world(cell, q)[:, :3, 3]
    seam_w = np.einsum("nij,nj->ni", Tw[:, :3, :3], geo.point(theta)) + Tw[:, :3, 3]
    across = (tip - seam_w) @ F_d[:, 1]
    up = (tip - seam_w) @ F_d[:, 2]
    assert across.max() == pytest.approx(0.003, abs=1e-6) and across.min() == pytest.approx(-0.003, abs=1e-6)
    np.testing.assert_allclose(up, 0.005, atol=1e-6)
    # About one side-to-side cycle per second of the pass.
    crossings = np.count_nonzero(np.diff(np.sign(across[np.abs(across) > 1e-4])) != 0)
    assert abs(crossings / 2 - plan.summary["passes"][4]["duration_s"]) <= 2
    # The return: the torch 30 mm up the bisector while the workpiece turns back, arc off.
    qr, thr, Twr = segs["seg1_q"], segs["seg1_theta"], segs["seg1_T_workpiece_world"]
    mid = len(qr) // 2
    tip_r = welder_tcp_world(cell, qr[mid:mid + 1])[0, :3, 3]
    seam_r = Twr[mid, :3, :3] @ geo.point(thr[mid]) + Twr[mid, :3, 3]
    np.testing.assert_allclose(tip_r - seam_r, 0.03 * F_d[:, 2], atol=1e-6)
    # It runs the workpiece from the seam's end back to its start, never forward.
    th0 = cell.seam.theta_start_rad
    assert thr[0] == pytest.approx(th0 + cell.seam.sweep_rad, abs=1e-12) and thr[-1] == pytest.approx(th0, abs=1e-12)
    assert np.all(np.diff(thr) <= 1e-12)
