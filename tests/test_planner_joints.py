"""Plans for oblique and offset branch joints, judged from plan.npz and the pipes' own geometry (docs/SEAM.md)."""

import json

import numpy as np
import pinocchio as pin
import pytest

from weldctl.config import load_cell
from weldctl.errors import PlanningError
from weldctl.planning.plan import Planner
from weldctl.scenario import load_scenario


def plan_scenario(tmp_path_factory, name):
    cell = load_scenario(name).cell
    planner = Planner(cell)
    plan = planner.plan(optimise=True)
    out = tmp_path_factory.mktemp(name)
    plan.save(out)
    with np.load(out / "plan.npz") as z:
        arrays = {k: z[k] for k in z.files}
    return cell, planner, arrays, json.loads((out / "plan.json").read_text())


# One plan per scenario per module (each takes 10-20 s here).
@pytest.fixture(scope="module")
def lateral45(tmp_path_factory):
    return plan_scenario(tmp_path_factory, "lateral45")


@pytest.fixture(scope="module")
def eccentric(tmp_path_factory):
    return plan_scenario(tmp_path_factory, "eccentric")


def tcp_world(p):
    """Every TCP from the URDFs in the file by pinocchio's forward kinematics, (N, 3, 4, 4)."""
    from weldctl.paths import REPO_ROOT

    T = np.zeros((len(p["t"]), 3, 4, 4))
    for i in range(3):
        model = pin.buildModelFromUrdf(str(REPO_ROOT / str(p["urdf"][i])))
        data = model.createData()
        fid = model.getFrameId(str(p["flange_frame"][i]))
        for k in range(len(p["t"])):
            pin.framesForwardKinematics(model, data, p["q"][k, 6 * i:6 * i + 6])
            T[k, i] = p["T_base_world"][i] @ data.oMf[fid].homogeneous @ p["T_tcp_flange"][i]
    return T


def check_joint_plan(cell, p, summary):
    w = cell.workpiece
    R, r, beta, e = w.lower_radius_m, w.upper_radius_m, w.branch_angle_rad, w.branch_offset_m
    T = tcp_world(p)
    Tw = p["T_workpiece_world"]
    # The torch tip in the object frame, on both pipes' surfaces: the main pipe around x_o, the branch around
    # its own axis (cos beta, 0, sin beta) through (0, e, 0). Nothing here comes from weldctl.seam.
    tip_o = np.einsum("nji,nj->ni", Tw[:, :3, :3], T[:, 2, :3, 3] - Tw[:, :3, 3])
    a = np.array([np.cos(beta), 0.0, np.sin(beta)])
    rel = tip_o - [0.0, e, 0.0]
    radial = rel - np.outer(rel @ a, a)
    assert np.abs(np.hypot(tip_o[:, 1], tip_o[:, 2]) - R).max() <= 1e-4
    assert np.abs(np.linalg.norm(radial, axis=1) - r).max() <= 1e-4
    assert tip_o[:, 2].min() > 0  # on the branch's free side
    # The fillet bisector from the two surface normals there, vertical in the world.
    n_a = tip_o * [0, 1, 1] / np.linalg.norm(tip_o * [0, 1, 1], axis=1, keepdims=True)
    n_b = radial / np.linalg.norm(radial, axis=1, keepdims=True)
    b_w = np.einsum("nij,nj->ni", Tw[:, :3, :3], n_a + n_b)
    b_w /= np.linalg.norm(b_w, axis=1, keepdims=True)
    assert np.degrees(np.arccos(np.clip(b_w[:, 2], -1, 1))).max() <= 0.1
    # The whole seam, once round the branch.
    phi = np.unwrap(np.arctan2(radial @ [0.0, 1.0, 0.0], radial @ np.cross([0.0, 1.0, 0.0], a)))
    assert abs(phi[-1] - phi[0]) == pytest.approx(cell.seam.sweep_rad, abs=1e-6)
    # Rigid grasps: the transfer TCPs' relative pose is constant.
    rel_T = np.linalg.inv(T[:, 0]) @ T[:, 1]
    assert np.linalg.norm(rel_T[:, :3, 3] - rel_T[0, :3, 3], axis=1).max() <= 1e-5
    # Joint limits: position, and velocity, acceleration and jerk by differences at the period.
    period = cell.scheduler.period_s
    q = p["q"]
    for key, order in (("vel_max_rad_s", 1), ("acc_max_rad_s2", 2), ("jerk_max_rad_s3", 3)):
        lim = np.concatenate([getattr(rb.joints, key) for rb in cell.robots])
        assert np.all(np.abs(np.diff(q, n=order, axis=0)) / period**order <= lim * (1 + 1e-9)), key
    lo = np.concatenate([rb.joints.pos_min_rad for rb in cell.robots])
    hi = np.concatenate([rb.joints.pos_max_rad for rb in cell.robots])
    assert np.all(q >= lo - 1e-9) and np.all(q <= hi + 1e-9)
    assert summary["min_clearance_m"] > 0
    assert summary["branch_angle_rad"] == beta and summary["branch_offset_m"] == e


def test_a_45_degree_lateral_is_planned_flat_on_its_seam(lateral45):
    cell, planner, p, s = lateral45
    check_joint_plan(cell, p, s)
    assert s["seam_length_m"] == pytest.approx(0.36633, abs=1e-5)
    assert s["dihedral_deg_range"][0] == pytest.approx(45.0, abs=0.05)


def test_an_eccentric_branch_is_planned_flat_on_its_seam(eccentric):
    cell, planner, p, s = eccentric
    check_joint_plan(cell, p, s)
    assert s["dihedral_deg_range"][1] == pytest.approx(158.65, abs=0.05)


def test_clearance_of_the_lateral_is_positive_at_every_sample(lateral45):
    cell, planner, p, s = lateral45
    assert not any(planner.collision.collides(q) for q in p["q"])
    d = np.array([planner.collision.distances(q).min() for q in p["q"][::7]])
    assert d.min() > 0
    assert s["min_clearance_m"] == pytest.approx(d.min(), abs=2e-3)


def test_collision_model_puts_the_branch_on_its_axis(lateral45):
    cell, planner, _, _ = lateral45
    coll = planner.collision
    geoms = {g.name: g for g in coll.geom.geometryObjects}
    # Both pipes ride on one joint: the branch's placement seen from the main pipe's.
    T_lower = geoms["pipe/lower"].placement.homogeneous
    T_upper = geoms["pipe/upper"].placement.homogeneous
    T_lower_o = np.eye(4)
    T_lower_o[:3, :3] = pin.utils.rotate("y", np.pi / 2)
    T_upper_o = T_lower_o @ np.linalg.inv(T_lower) @ T_upper
    a = np.array([np.sqrt(0.5), 0.0, np.sqrt(0.5)])
    np.testing.assert_allclose(T_upper_o[:3, 2], a, atol=1e-12)
    np.testing.assert_allclose(np.cross(T_upper_o[:3, 3], a), 0.0, atol=1e-12)
    cyl = geoms["pipe/upper"].geometry
    assert cyl.radius == cell.workpiece.upper_radius_m
    # From the seam's lowest point on the axis to the free end, upper_length_m beyond the crown.
    crown = cell.workpiece.lower_radius_m / np.sin(np.pi / 4)
    far_end = T_upper_o[:3, 3] @ a + cyl.halfLength
    assert far_end == pytest.approx(crown + cell.workpiece.upper_length_m, abs=1e-12)


def test_a_branch_at_its_offset_bound_is_refused_naming_the_key():
    cell = load_cell(overrides={"workpiece": {"branch_offset_m": 0.0065},
                                "robots": [{}, {"grasp_xyz_m": [0.0, 0.0065, 0.111]}, {}]})
    with pytest.raises(PlanningError, match=r"workpiece.branch_offset_m = 0.0065 is at its bound \|e\| = R - r = "
                                            r"0.0065 m: at theta = 90 deg the pipe walls are tangent"):
        Planner(cell)


def test_equal_pipes_are_refused_at_their_tangent_points():
    cell = load_cell(overrides={"workpiece": {"upper_radius_m": 0.051}})
    with pytest.raises(PlanningError, match="at theta = -90, 90 deg the pipe walls are tangent"):
        Planner(cell)


def test_a_grasp_off_the_branch_axis_is_refused_naming_it():
    # The paper's grasp (0, 0, 0.111) on a 45 degree lateral: 78 mm off its axis.
    cell = load_scenario("lateral45").cell
    from dataclasses import replace

    robots = list(cell.robots)
    robots[1] = replace(robots[1], grasp_xyz_m=(0.0, 0.0, 0.111), grasp_rpy_rad=(np.pi, 0.0, 0.0))
    with pytest.raises(PlanningError, match=r"robots\[1\].grasp_xyz_m = \[0.0, 0.0, 0.111\] is 78.5 mm off the "
                                            r"branch axis"):
        Planner(replace(cell, robots=tuple(robots)))
