"""Mass, centre of mass and inertia of the two-pipe workpiece, from its geometry, in the object frame m."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from weldctl.config import Workpiece
from weldctl.seam import seam_of


def tube_inertia(mass_kg: float, r_out_m: float, r_in_m: float, length_m: float) -> np.ndarray:
    """Thick-walled cylinder about its centre, axis z: Izz = m (ro^2 + ri^2)/2, Ixx = m (3 (ro^2 + ri^2) + L^2)/12."""
    rr = r_out_m**2 + r_in_m**2
    i_axial = 0.5 * mass_kg * rr
    i_trans = mass_kg * (3 * rr + length_m**2) / 12.0
    return np.diag([i_trans, i_trans, i_axial])


@dataclass(frozen=True)
class PipeBody:
    """One pipe as a rigid body: mass, centre of mass and inertia about it, in frame m."""

    mass_kg: float
    com_m: np.ndarray
    inertia_com: np.ndarray


def pipe_bodies(w: Workpiece) -> tuple[PipeBody, PipeBody]:
    """Lower pipe Ra along x_m centred at the origin; upper pipe Rb along its branch axis (docs/SEAM.md).

    The branch runs from where its axis meets the main pipe (z = R for the orthogonal joint) to upper_length_m
    further along the axis; its saddle-cut end is ignored for its mass: a few percent of a 0.08 m tube.
    """
    R, r, t = w.lower_radius_m, w.upper_radius_m, w.wall_m
    m_a = w.density_kg_m3 * np.pi * (R**2 - (R - t) ** 2) * w.lower_length_m
    m_b = w.density_kg_m3 * np.pi * (r**2 - (r - t) ** 2) * w.upper_length_m
    Ry = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
    I_a = Ry @ tube_inertia(m_a, R, R - t, w.lower_length_m) @ Ry.T
    seam = seam_of(w)
    T_b = seam.T_branch_o
    I_b = T_b[:3, :3] @ tube_inertia(m_b, r, r - t, w.upper_length_m) @ T_b[:3, :3].T
    lower = PipeBody(m_a, np.zeros(3), I_a)
    com_b = T_b[:3, :3] @ np.array([0.0, 0.0, seam.crown_axial_m + 0.5 * w.upper_length_m]) + T_b[:3, 3]
    upper = PipeBody(m_b, com_b, I_b)
    return lower, upper


@dataclass(frozen=True)
class WorkpieceBody:
    """The joined workpiece as one rigid body in frame m (Eq. 13)."""

    mass_kg: float
    com_m: np.ndarray
    inertia_com: np.ndarray


def workpiece_body(w: Workpiece) -> WorkpieceBody:
    lower, upper = pipe_bodies(w)
    mass = lower.mass_kg + upper.mass_kg
    com = (lower.mass_kg * lower.com_m + upper.mass_kg * upper.com_m) / mass
    inertia = np.zeros((3, 3))
    for body in (lower, upper):
        d = body.com_m - com
        # Parallel-axis theorem: I + m (|d|^2 I - d d^T).
        inertia += body.inertia_com + body.mass_kg * (d @ d * np.eye(3) - np.outer(d, d))
    return WorkpieceBody(mass, com, inertia)
