"""Seam geometry of a set-on branch joint (oblique, offset or both; docs/SEAM.md), vectorised over theta."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Arc-length tables are built on this many intervals per turn, each integrated by 8-point Gauss-Legendre.
_TABLE_INTERVALS = 4096
_GAUSS = np.polynomial.legendre.leggauss(8)
# Branch angles the planner takes: below 30 deg the acute side's fillet is too narrow for a torch.
BETA_MIN_RAD = math.pi / 6
BETA_MAX_RAD = math.pi / 2
# Relative slack on the bounds, so that values typed from a formula (pi/2, R - r) are not refused by rounding.
_BOUND_SLACK = 1e-12


def _cos_sin(beta_rad: float) -> tuple[float, float]:
    """cos and sin of the branch angle, exactly (0, 1) at pi/2: the orthogonal joint keeps the paper's numbers."""
    if beta_rad == math.pi / 2:
        return 0.0, 1.0
    return math.cos(beta_rad), math.sin(beta_rad)


@dataclass(frozen=True)
class SeamGeometry:
    """Branch pipe Rb (radius r_m) set on main pipe Ra (radius R_m, axis x_o through the origin); vectors in o.

    The branch axis runs along a = (cos beta, 0, sin beta) through (0, offset_m, 0). theta is the angle
    around the branch pipe, from x_b = (sin beta, 0, -cos beta) towards y_b = y_o, so for beta = pi/2,
    offset 0 (the paper's joint, axis z_o) every formula is the paper's: C(theta) = (r cos, r sin, z).
    Each seam point is the outer intersection (z > 0, the branch's free side) of the branch pipe's generator
    at theta with the main pipe, in closed form (docs/SEAM.md). With |offset| = R - r the seam reaches the
    main pipe's horizontal diameter plane at tangent points, where both walls are flush: see tangent_points.
    """

    r_m: float
    R_m: float
    beta_rad: float = math.pi / 2
    offset_m: float = 0.0

    def __post_init__(self):
        r, R, beta, e = self.r_m, self.R_m, self.beta_rad, self.offset_m
        if not (0 < r and 0 < R and r <= R * (1 + _BOUND_SLACK)):
            raise ValueError(f"seam needs 0 < r < R, or r = R (equal pipes: tangent points), "
                             f"got r = {r} m, R = {R} m")
        if not BETA_MIN_RAD * (1 - _BOUND_SLACK) <= beta <= BETA_MAX_RAD * (1 + _BOUND_SLACK):
            raise ValueError(f"seam needs a branch angle beta in [30, 90] deg, got {math.degrees(beta):.6g} deg")
        if not abs(e) <= (R - r) + _BOUND_SLACK * R:
            raise ValueError(f"seam needs |offset| <= R - r = {R - r:.6g} m, got offset {e} m: "
                             "the branch would overhang the main pipe")

    # ---------------------------------------------------------------- the branch pipe's frame
    @property
    def branch_axis(self) -> np.ndarray:
        """a: the branch axis, unit, pointing to its free end."""
        cb, sb = _cos_sin(self.beta_rad)
        return np.array([cb, 0.0, sb])

    @property
    def T_branch_o(self) -> np.ndarray:
        """Frame b of the branch pipe in o: x_b, y_b = y_o, z_b = a; origin (0, e, 0) on its axis."""
        cb, sb = _cos_sin(self.beta_rad)
        T = np.eye(4)
        T[:3, :3] = [[sb, 0.0, cb], [0.0, 1.0, 0.0], [-cb, 0.0, sb]]
        T[1, 3] = self.offset_m
        return T

    @property
    def crown_axial_m(self) -> float:
        """Where the branch axis meets the main pipe's outer surface, along a from (0, e, 0).

        R for the orthogonal joint ("the lower pipe's top line"): the branch pipe's length counts from here.
        """
        R, e = self.R_m, self.offset_m
        return math.sqrt((R - e) * (R + e)) / _cos_sin(self.beta_rad)[1]

    # ---------------------------------------------------------------- per point
    def _u(self, theta):
        """y of the seam point: e + r sin theta (its distance from the main axis' vertical plane)."""
        return self.offset_m + self.r_m * np.sin(theta)

    def z(self, theta):
        """z of the seam point, w = sqrt(R^2 - (e + r sin theta)^2): the outer root."""
        theta = np.asarray(theta, dtype=float)
        # R^2 - u^2 = (R - u)(R + u) with R -+ u = (R - r -+ e) + r (1 -+ sin theta) and 1 -+ sin theta written
        # as squares: no cancellation near a tangent point, where u -> R.
        half = np.pi / 4 - 0.5 * theta
        lo = (self.R_m - self.r_m - self.offset_m) + 2 * self.r_m * np.sin(half) ** 2
        hi = (self.R_m - self.r_m + self.offset_m) + 2 * self.r_m * np.cos(half) ** 2
        return np.sqrt(np.maximum(lo * hi, 0.0))

    def axial(self, theta):
        """h(theta): the seam point's distance along the branch axis from (0, e, 0)."""
        theta = np.asarray(theta, dtype=float)
        cb, sb = _cos_sin(self.beta_rad)
        return (self.r_m * np.cos(theta) * cb + self.z(theta)) / sb

    def point(self, theta) -> np.ndarray:
        """C(theta) = (r cos theta / sin beta + w cot beta, e + r sin theta, w), (..., 3) in o."""
        theta = np.asarray(theta, dtype=float)
        cb, sb = _cos_sin(self.beta_rad)
        w = self.z(theta)
        return np.stack([self.r_m * np.cos(theta) / sb + w * cb / sb, self._u(theta), w], axis=-1)

    def point_scalar(self, theta: float) -> tuple[float, float, float]:
        """point() for one plain float, without numpy's per-call overhead (the simulator asks every cycle)."""
        r, R = self.r_m, self.R_m
        cb, sb = _cos_sin(self.beta_rad)
        e = self.offset_m
        half = math.pi / 4 - 0.5 * theta
        lo, hi = (R - r - e) + 2 * r * math.sin(half) ** 2, (R - r + e) + 2 * r * math.cos(half) ** 2
        w = math.sqrt(max(lo * hi, 0.0))
        return (r * math.cos(theta) / sb + w * cb / sb, e + r * math.sin(theta), w)

    def derivative(self, theta) -> np.ndarray:
        """C'(theta) = dC/dtheta, (..., 3) in m/rad; infinite-slope-free except at tangent points (w = 0)."""
        theta = np.asarray(theta, dtype=float)
        r = self.r_m
        cb, sb = _cos_sin(self.beta_rad)
        s, c = np.sin(theta), np.cos(theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            dw = -self._u(theta) * r * c / self.z(theta)
        return np.stack([-r * s / sb + dw * cb / sb, r * c, dw], axis=-1)

    def speed(self, theta):
        """|C'(theta)|: metres of seam per radian of theta."""
        return np.linalg.norm(self.derivative(theta), axis=-1)

    def normal_upper(self, theta) -> np.ndarray:
        """n_b: outward normal of the branch pipe (Rb) at C, cos theta x_b + sin theta y_b."""
        theta = np.asarray(theta, dtype=float)
        cb, sb = _cos_sin(self.beta_rad)
        c = np.cos(theta)
        return np.stack([c * sb, np.sin(theta), -c * cb], axis=-1)

    def normal_lower(self, theta) -> np.ndarray:
        """n_a: outward normal of the main pipe (Ra) at C, (0, y, z)/R."""
        theta = np.asarray(theta, dtype=float)
        return np.stack([np.zeros_like(theta), self._u(theta), self.z(theta)], axis=-1) / self.R_m

    def dihedral(self, theta):
        """The angle between the two pipe walls across the fillet (rad): pi - angle(n_a, n_b).

        pi/2 at the orthogonal joint's crown, near beta on a lateral's acute side and pi - beta on its obtuse
        side, and pi (walls flush, no fillet) at a tangent point.
        """
        d = np.einsum("...i,...i->...", self.normal_lower(theta), self.normal_upper(theta))
        return np.pi - np.arccos(np.clip(d, -1.0, 1.0))

    def bisector(self, theta) -> np.ndarray:
        """b: the fillet bisector, unit (n_a + n_b is never 0: the outward normals are never opposite)."""
        b = self.normal_lower(theta) + self.normal_upper(theta)
        return b / np.linalg.norm(b, axis=-1, keepdims=True)

    def tangent(self, theta) -> np.ndarray:
        """t: the unit seam tangent in the direction of increasing theta."""
        d = self.derivative(theta)
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def alpha(self, theta):
        """Angle between b and z_o (the paper's Eq. 4)."""
        return np.arccos(self.bisector(theta)[..., 2])

    def frame(self, theta) -> np.ndarray:
        """F(theta) = [t, s, b] as columns, (..., 3, 3), with s = b x t."""
        t = self.tangent(theta)
        b = self.bisector(theta)
        s = np.cross(b, t)
        # b lies in the normals' plane and t is orthogonal to both normals, so s is unit to rounding; normalise
        # anyway so F is orthonormal to rounding.
        s /= np.linalg.norm(s, axis=-1, keepdims=True)
        return np.stack([t, s, b], axis=-1)

    # ---------------------------------------------------------------- tangent points
    @property
    def tangent_margin_m(self) -> float:
        """R - r - |e|: how far the seam stays from the main pipe's horizontal diameter plane (0: it touches)."""
        return self.R_m - self.r_m - abs(self.offset_m)

    def tangent_points(self) -> np.ndarray:
        """theta of the points where the walls are tangent (empty unless |e| = R - r).

        There w = 0: the seam point lies on the main pipe's horizontal diameter plane, n_a = n_b = (0, +-1, 0),
        the dihedral angle is pi (no fillet to weld), and the intersection of the two cylinders crosses itself:
        the outer root's curve has a corner (dw/dtheta jumps from -sqrt(R r) to +sqrt(R r)), so the tangent
        and the weld frame F are undefined there. The flat-position planner refuses such joints.
        """
        if self.tangent_margin_m > _BOUND_SLACK * self.R_m * 1e3:
            return np.zeros(0)
        if self.offset_m > 0:
            return np.array([math.pi / 2])
        if self.offset_m < 0:
            return np.array([-math.pi / 2])
        return np.array([-math.pi / 2, math.pi / 2])

    # ---------------------------------------------------------------- arc length
    def arc_length(self, theta_end, theta_start: float = 0.0):
        """Seam length from theta_start to theta_end (rad), vectorised over theta_end."""
        th, s = self._table(theta_start)
        dth = np.asarray(theta_end, dtype=float) - theta_start
        turns = np.floor(dth / (2 * np.pi))
        rem = dth - turns * 2 * np.pi
        # Whole turns from the table, the remainder from the nearest grid node by Gauss-Legendre: exact to
        # rounding, which linear interpolation of the table (~1e-9 m) is not.
        i = np.clip(np.rint(rem / (th[1] - th[0])).astype(int), 0, len(th) - 1)
        a, half = th[i] + theta_start, 0.5 * (rem - th[i])
        nodes, weights = _GAUSS
        mid = a + half
        quad = half * np.tensordot(weights, self.speed(mid[..., None] + half[..., None] * nodes), axes=([0], [-1]))
        return turns * s[-1] + s[i] + quad

    def length(self) -> float:
        """The whole closed seam's length."""
        return float(self._table(0.0)[1][-1])

    def theta_at(self, s_m, theta_start: float = 0.0):
        """theta(s): the inverse of the arc length, so that uniform s gives constant travel speed."""
        th, s = self._table(theta_start)
        s_m = np.asarray(s_m, dtype=float)
        # A linear interpolation first, then Newton steps on s(theta) = s_m to machine precision.
        theta = np.interp(s_m, s, th) + theta_start
        for _ in range(3):
            err = self.arc_length(theta, theta_start) - s_m
            theta = theta - err / self.speed(theta)
        return theta

    def _table(self, theta_start: float):
        key = float(theta_start)
        cache = self.__dict__.setdefault("_tables", {})
        if key not in cache:
            th = np.linspace(0.0, 2 * np.pi, _TABLE_INTERVALS + 1)
            # Gauss-Legendre on every interval rather than Simpson's rule: near a tangent point the speed
            # changes within a few intervals, and Simpson's error there reaches 1e-11 m.
            nodes, weights = _GAUSS
            half = 0.5 * (th[1] - th[0])
            mid = th[:-1] + half + theta_start
            pieces = half * (self.speed(mid[:, None] + half * nodes) @ weights)
            cache[key] = (th, np.concatenate([[0.0], np.cumsum(pieces)]))
        return cache[key]


def seam_of(workpiece) -> SeamGeometry:
    """The seam of a config.Workpiece (its radii, branch angle and offset)."""
    return SeamGeometry(workpiece.upper_radius_m, workpiece.lower_radius_m,
                        workpiece.branch_angle_rad, workpiece.branch_offset_m)
