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
