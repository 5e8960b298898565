"""The branch pipe's mass properties follow its axis (docs/SEAM.md); the orthogonal joint's are unchanged."""

import math
from dataclasses import replace

import numpy as np
import pytest

from weldctl.config import load_cell
from weldctl.workpiece import pipe_bodies, tube_inertia, workpiece_body


@pytest.mark.parametrize("beta_deg, e_m", [(45.0, 0.0), (60.0, 0.004), (90.0, -0.006), (30.0, 0.0065)])
def test_the_branch_body_lies_along_its_axis_from_where_it_meets_the_main_pipe(beta_deg, e_m):
    w = replace(load_cell().workpiece, branch_angle_rad=math.radians(beta_deg), branch_offset_m=e_m,
                lower_length_m=0.5)
    lower, upper = pipe_bodies(w)
    R, r, t, L = w.lower_radius_m, w.upper_radius_m, w.wall_m, w.upper_length_m
    a = np.array([math.cos(w.branch_angle_rad), 0.0, math.sin(w.branch_angle_rad)])
    # Where the axis (0, e, 0) + h a meets the main pipe: e^2 + (h sin beta)^2 = R^2.
    h_crown = math.sqrt(R**2 - e_m**2) / math.sin(w.branch_angle_rad)
    np.testing.assert_allclose(upper.com_m, [0.0, e_m, 0.0] + (h_crown + L / 2) * a, atol=1e-15)
    # Axial inertia about a, transverse about any axis across it; the mass does not depend on the angle.
    I_ax = 0.5 * upper.mass_kg * (r**2 + (r - t) ** 2)
    I_tr = upper.mass_kg * (3 * (r**2 + (r - t) ** 2) + L**2) / 12
    assert a @ upper.inertia_com @ a == pytest.approx(I_ax, rel=1e-12)
    across = np.array([0.0, 1.0, 0.0])
    assert across @ upper.inertia_com @ across == pytest.approx(I_tr, rel=1e-12)
    np.testing.assert_allclose(upper.inertia_com @ a, I_ax * a, atol=1e-18)
    assert upper.mass_kg == pytest.approx(pipe_bodies(load_cell().workpiece)[1].mass_kg, rel=1e-12)
    np.testing.assert_allclose(lower.com_m, 0.0)


def test_the_orthogonal_joint_keeps_its_bodies_bit_for_bit():
    w = load_cell().workpiece
    lower, upper = pipe_bodies(w)
    R, r, t, L = w.lower_radius_m, w.upper_radius_m, w.wall_m, w.upper_length_m
    m_b = w.density_kg_m3 * np.pi * (r**2 - (r - t) ** 2) * L
    assert upper.com_m.tolist() == [0.0, 0.0, R + 0.5 * L]
    assert np.array_equal(upper.inertia_com, tube_inertia(m_b, r, r - t, L))
    body = workpiece_body(w)
    assert body.com_m[0] == 0.0 and body.com_m[1] == 0.0
