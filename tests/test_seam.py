"""Seam geometry against the facts of docs/THEORY.md section 1."""

import numpy as np
import pytest
from scipy.integrate import quad

from weldctl.seam import SeamGeometry

PAPER = SeamGeometry(r_m=0.0445, R_m=0.051)


def eq4_alpha(theta, r, R):
    """The paper's Eq. 4, typed in as printed."""
    return np.arccos(np.sqrt(R**2 - r**2 * np.sin(theta) ** 2) / (R * np.sqrt(2 + 2 * (r / R) * np.sin(theta) ** 2)))


def test_alpha_equals_eq4_over_many_pipes():
    rng = np.random.default_rng(4)
    for _ in range(50):
        R = rng.uniform(0.02, 0.5)
        r = R * rng.uniform(0.05, 0.99)
        th = rng.uniform(-4 * np.pi, 4 * np.pi, 200)
        np.testing.assert_allclose(SeamGeometry(r, R).alpha(th), eq4_alpha(th, r, R), atol=1e-12)


def test_seam_length_of_the_papers_pipes():
    assert PAPER.length() == pytest.approx(0.30226, abs=5e-6)
    exact = quad(lambda t: float(PAPER.speed(t)), 0, 2 * np.pi, epsabs=1e-15, limit=200)[0]
    assert PAPER.length() == pytest.approx(exact, abs=1e-12)


def test_uniform_theta_speed_varies_by_7_4_percent():
    sp = PAPER.speed(np.linspace(0, 2 * np.pi, 20001))
    mid = 0.5 * (sp.max() + sp.min())
    assert (sp.max() - mid) / mid == pytest.approx(0.074, abs=0.002)


def test_frame_is_orthonormal_and_tangent_orthogonal_to_both_normals():
    rng = np.random.default_rng(7)
    for _ in range(20):
        R = rng.uniform(0.02, 0.5)
        g = SeamGeometry(R * rng.uniform(0.05, 0.99), R)
        th = rng.uniform(0, 2 * np.pi, 500)
        F = g.frame(th)
        np.testing.assert_allclose(np.einsum("nji,njk->nik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)
        t = g.tangent(th)
        assert np.abs(np.einsum("ni,ni->n", t, g.normal_upper(th))).max() < 1e-12
        assert np.abs(np.einsum("ni,ni->n", t, g.normal_lower(th))).max() < 1e-12
        np.testing.assert_allclose(F[..., 2], g.bisector(th), atol=1e-15)


def test_seam_lies_on_both_pipes_and_normals_are_surface_normals():
    th = np.linspace(0, 2 * np.pi, 361)
    C = PAPER.point(th)
    # Upper pipe: x^2 + y^2 = r^2 around z_o; lower pipe: y^2 + z^2 = R^2 around x_o.
    np.testing.assert_allclose(C[:, 0] ** 2 + C[:, 1] ** 2, PAPER.r_m**2, atol=1e-15)
    np.testing.assert_allclose(C[:, 1] ** 2 + C[:, 2] ** 2, PAPER.R_m**2, atol=1e-15)
    np.testing.assert_allclose(PAPER.normal_upper(th), C * [1, 1, 0] / PAPER.r_m, atol=1e-15)
    np.testing.assert_allclose(PAPER.normal_lower(th), C * [0, 1, 1] / PAPER.R_m, atol=1e-15)


def test_derivative_matches_finite_difference():
    th = np.linspace(0, 2 * np.pi, 97)
    h = 1e-6
    fd = (PAPER.point(th + h) - PAPER.point(th - h)) / (2 * h)
    np.testing.assert_allclose(PAPER.derivative(th), fd, atol=1e-9)


def test_theta_of_s_inverts_arc_length_for_constant_travel_speed():
    s = np.linspace(0, PAPER.length(), 1001)
    th = PAPER.theta_at(s)
    np.testing.assert_allclose(PAPER.arc_length(th), s, atol=1e-13)
    # Constant ds per step means constant travel speed: the chord lengths are all equal to within curvature.
    chords = np.linalg.norm(np.diff(PAPER.point(th), axis=0), axis=1)
    assert chords.max() / chords.min() - 1 < 1e-4
    th2 = PAPER.theta_at(s, theta_start=1.0)
    np.testing.assert_allclose(PAPER.arc_length(th2, 1.0), s, atol=1e-13)
    assert th2[0] == pytest.approx(1.0) and th2[-1] == pytest.approx(1.0 + 2 * np.pi)


def test_bad_pipes_are_refused():
    with pytest.raises(ValueError, match="r < R"):
        SeamGeometry(0.06, 0.05)


# ---------------------------------------------------------------- the general set-on branch (docs/SEAM.md)
def random_joints(seed, n, r_max_ratio=0.99):
    """Seeded (R, r, beta, e) over the whole range the planner takes, the bounds included now and then."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        R = rng.uniform(0.02, 0.5)
        r = R * (1.0 if k % 7 == 3 else rng.uniform(0.05, r_max_ratio))
        beta = np.pi / 6 if k % 5 == 1 else rng.uniform(np.pi / 6, np.pi / 2)
        e = rng.uniform(-1.0, 1.0) * (R - r)
        yield SeamGeometry(r, R, beta, e)


def numeric_intersection(g, theta):
    """Each seam point found by root-finding on the branch pipe's generator at theta, from the pipes alone."""
    from scipy.optimize import brentq

    a = np.array([np.cos(g.beta_rad), 0.0, np.sin(g.beta_rad)])
    y = np.array([0.0, 1.0, 0.0])
    x = np.cross(y, a)
    out = []
    for th in np.atleast_1d(theta):
        foot = np.array([0.0, g.offset_m, 0.0]) + g.r_m * (np.cos(th) * x + np.sin(th) * y)

        def f(h, foot=foot):
            p = foot + h * a
            return p[1] ** 2 + p[2] ** 2 - g.R_m**2

        # f is a parabola in h; the outer (free-end) root lies above its vertex.
        h_v = -(foot[1] * a[1] + foot[2] * a[2]) / (a[1] ** 2 + a[2] ** 2)
        h = brentq(f, h_v, h_v + 4 * g.R_m / np.sin(g.beta_rad), xtol=1e-15, rtol=1e-15, maxiter=500)
        out.append(foot + h * a)
    return np.array(out)


def test_general_seam_matches_a_numerical_intersection_of_the_two_cylinders():
    for g in random_joints(11, 60):
        th = np.random.default_rng(int(g.R_m * 1e6)).uniform(0, 2 * np.pi, 40)
        C = g.point(th)
        np.testing.assert_allclose(C, numeric_intersection(g, th), atol=1e-12)
        # On both pipes: distance R from the main axis x_o, r from the branch axis through (0, e, 0).
        np.testing.assert_allclose(np.hypot(C[:, 1], C[:, 2]), g.R_m, atol=1e-9)
        a = g.branch_axis
        rel = C - [0.0, g.offset_m, 0.0]
        radial = rel - np.outer(rel @ a, a)
        np.testing.assert_allclose(np.linalg.norm(radial, axis=1), g.r_m, atol=1e-9)
        np.testing.assert_allclose(rel @ a, g.axial(th), atol=1e-12)
        # The branch's free side: above the main axis' horizontal plane.
        assert C[:, 2].min() >= 0.0


def test_general_seam_normals_are_the_outward_surface_normals():
    for g in random_joints(12, 40):
        th = np.linspace(0, 2 * np.pi, 73)
        C = g.point(th)
        a = g.branch_axis
        rel = C - [0.0, g.offset_m, 0.0]
        radial = rel - np.outer(rel @ a, a)
        np.testing.assert_allclose(g.normal_upper(th), radial / g.r_m, atol=1e-9)
        np.testing.assert_allclose(g.normal_lower(th), C * [0, 1, 1] / g.R_m, atol=1e-9)


def test_general_bisector_halves_the_angle_between_the_normals_and_the_dihedral_is_its_complement():
    for g in random_joints(13, 40):
        th = np.random.default_rng(3).uniform(0, 2 * np.pi, 200)
        na, nb, b = g.normal_lower(th), g.normal_upper(th), g.bisector(th)
        np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0, atol=1e-14)
        ca, cb = np.einsum("ni,ni->n", b, na), np.einsum("ni,ni->n", b, nb)
        np.testing.assert_allclose(ca, cb, atol=1e-12)
        assert ca.min() > 0
        # In the normals' plane: orthogonal to their cross product.
        assert np.abs(np.einsum("ni,ni->n", b, np.cross(na, nb))).max() < 1e-12
        dot = np.einsum("ni,ni->n", na, nb)
        np.testing.assert_allclose(g.dihedral(th), np.pi - np.arccos(dot), atol=1e-12)
        # The bisector makes half the normals' angle with each: (pi - dihedral) / 2.
        np.testing.assert_allclose(np.arccos(np.clip(ca, -1, 1)), (np.pi - g.dihedral(th)) / 2, atol=1e-7)


def test_lateral_dihedral_is_beta_on_the_acute_side_and_its_supplement_on_the_obtuse_side():
    g = SeamGeometry(0.0445, 0.051, np.radians(45.0), 0.0)
    assert np.degrees(g.dihedral(0.0)) == pytest.approx(45.0, abs=1e-9)
    assert np.degrees(g.dihedral(np.pi)) == pytest.approx(135.0, abs=1e-9)


def test_general_tangent_is_the_derivative_and_orthogonal_to_both_normals():
    for g in random_joints(14, 40, r_max_ratio=0.95):
        if g.tangent_margin_m < 1e-3 * g.R_m:
            continue  # near a tangent point the curvature makes a finite difference meaningless
        th = np.linspace(0, 2 * np.pi, 97)
        h = 1e-6
        fd = (g.point(th + h) - g.point(th - h)) / (2 * h)
        np.testing.assert_allclose(g.derivative(th), fd, atol=1e-8 * g.R_m / 0.05 + 1e-9)
        t = g.tangent(th)
        assert np.abs(np.einsum("ni,ni->n", t, g.normal_upper(th))).max() < 1e-12
        assert np.abs(np.einsum("ni,ni->n", t, g.normal_lower(th))).max() < 1e-12
        F = g.frame(th)
        np.testing.assert_allclose(np.einsum("nji,njk->nik", F, F), np.broadcast_to(np.eye(3), F.shape), atol=1e-12)
        np.testing.assert_allclose(np.linalg.det(F), 1.0, atol=1e-12)


def test_general_arc_length_matches_numerical_integration_and_inverts():
    for g in random_joints(15, 12, r_max_ratio=0.95):
        if g.tangent_margin_m < 1e-3 * g.R_m:
            continue
        for end in (1.3, 2 * np.pi):
            exact = quad(lambda t, g=g: float(g.speed(t)), 0.4, 0.4 + end, epsabs=1e-15, limit=400)[0]
            assert float(g.arc_length(0.4 + end, 0.4)) == pytest.approx(exact, abs=1e-12)
        # The polygon through many points converges to the length from below.
        chord = np.linalg.norm(np.diff(g.point(np.linspace(0, 2 * np.pi, 200001)), axis=0), axis=1).sum()
        assert 0 <= g.length() - chord < 1e-9
        s = np.linspace(0, g.length(), 301)
        np.testing.assert_allclose(g.arc_length(g.theta_at(s)), s, atol=1e-12)


def test_orthogonal_joint_keeps_the_papers_formulas():
    rng = np.random.default_rng(16)
    for _ in range(30):
        R = rng.uniform(0.02, 0.5)
        r = R * rng.uniform(0.05, 0.99)
        g = SeamGeometry(r, R, np.pi / 2, 0.0)
        th = rng.uniform(-4 * np.pi, 4 * np.pi, 300)
        s, c = np.sin(th), np.cos(th)
        z = np.sqrt(R**2 - r**2 * s**2)
        np.testing.assert_allclose(g.point(th), np.stack([r * c, r * s, z], -1), atol=1e-15)
        np.testing.assert_allclose(g.derivative(th), np.stack([-r * s, r * c, -(r**2) * s * c / z], -1), atol=1e-15)
        np.testing.assert_allclose(g.normal_upper(th), np.stack([c, s, 0 * c], -1), atol=1e-15)
        np.testing.assert_allclose(g.normal_lower(th), np.stack([0 * c, r * s, z], -1) / R, atol=1e-15)
        np.testing.assert_allclose(g.T_branch_o, np.eye(4), atol=1e-15)
        assert g.crown_axial_m == pytest.approx(R, rel=1e-15)
        assert g.point_scalar(float(th[0])) == pytest.approx(tuple(g.point(th[0])), abs=1e-15)


def test_point_scalar_is_point():
    for g in random_joints(17, 20):
        for th in np.random.default_rng(5).uniform(-7, 7, 20):
            np.testing.assert_allclose(g.point_scalar(float(th)), g.point(th), atol=1e-15)


def test_equal_pipes_have_tangent_points_where_the_walls_are_flush_and_the_seam_has_a_corner():
    R = 0.05
    for beta in (np.pi / 2, np.radians(45.0)):
        g = SeamGeometry(R, R, beta, 0.0)
        np.testing.assert_allclose(g.tangent_points(), [-np.pi / 2, np.pi / 2])
        assert g.tangent_margin_m == 0.0
        for th in g.tangent_points():
            np.testing.assert_allclose(g.point(th), [0.0, R * np.sin(th), 0.0], atol=1e-15)
            np.testing.assert_allclose(g.normal_lower(th), g.normal_upper(th), atol=1e-15)
            assert g.dihedral(th) == pytest.approx(np.pi, abs=1e-7)
            # Either side of it dz/dtheta tends to -+sqrt(R r): the seam has a corner, its tangent no limit.
            d = 1e-9
            dz_before, dz_after = g.derivative(th - d)[2], g.derivative(th + d)[2]
            assert abs(abs(dz_before) - R) < 1e-6 * R and abs(abs(dz_after) - R) < 1e-6 * R
            assert np.sign(dz_before) != np.sign(dz_after)
        np.testing.assert_allclose(g.point(np.linspace(0, 2 * np.pi, 50)) @ [0, 1, 1], 0, atol=2 * R)


def test_an_offset_branch_at_the_bound_touches_on_one_side_only():
    g = SeamGeometry(0.03, 0.05, np.pi / 2, 0.02)
    np.testing.assert_allclose(g.tangent_points(), [np.pi / 2])
    assert g.z(np.pi / 2) < 1e-9  # R - r - e is 3.5e-18 m in floating point, not 0
    assert SeamGeometry(0.03, 0.05, np.pi / 2, -0.02).tangent_points().tolist() == [-np.pi / 2]
    inside = SeamGeometry(0.03, 0.05, np.pi / 2, 0.0199)
    assert inside.tangent_points().size == 0 and inside.tangent_margin_m == pytest.approx(1e-4)
    assert np.all(np.isfinite(inside.frame(np.linspace(0, 2 * np.pi, 1000))))


@pytest.mark.parametrize("args, match", [
    ((0.051, 0.05), "r < R, or r = R"),
    ((0.03, 0.05, np.radians(29.9)), "branch angle beta in \\[30, 90\\] deg, got 29.9 deg"),
    ((0.03, 0.05, np.radians(90.1)), "got 90.1 deg"),
    ((0.03, 0.05, np.pi / 2, 0.0201), "\\|offset\\| <= R - r = 0.02 m, got offset 0.0201 m"),
    ((0.03, 0.05, np.pi / 2, -0.0201), "got offset -0.0201 m"),
    ((0.05, 0.05, np.pi / 2, 1e-6), "R - r = 0 m"),
])
def test_joints_that_cannot_exist_are_refused(args, match):
    with pytest.raises(ValueError, match=match):
        SeamGeometry(*args)


def test_the_bounds_themselves_are_joints():
    SeamGeometry(0.03, 0.05, np.pi / 6, 0.02)
    SeamGeometry(0.05, 0.05, np.pi / 2, 0.0)
    SeamGeometry(0.03, 0.05, np.pi / 2 * (1 + 1e-15), -0.02 * (1 + 1e-15))
