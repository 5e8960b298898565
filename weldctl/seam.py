"""Saddle-seam geometry of two intersecting pipes (docs/THEORY.md §1), vectorised over the seam parameter theta."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.integrate import cumulative_simpson

# Arc-length tables are built on this many intervals per turn; Simpson's rule on this grid is exact to ~1e-13 m.
_TABLE_INTERVALS = 4096
_GAUSS = np.polynomial.legendre.leggauss(8)


@dataclass(frozen=True)
class SeamGeometry:
    """Pipe Rb (upper, radius r_m, axis z_o) on pipe Ra (lower, radius R_m, axis x_o); all vectors in frame o."""

    r_m: float
    R_m: float

    def __post_init__(self):
        if not 0 < self.r_m < self.R_m:
            raise ValueError(f"seam needs 0 < r < R, got r = {self.r_m} m, R = {self.R_m} m")

    def z(self, theta):
        return np.sqrt(self.R_m**2 - self.r_m**2 * np.sin(theta) ** 2)

    def point(self, theta) -> np.ndarray:
        """C(theta), (..., 3) in o."""
        theta = np.asarray(theta, dtype=float)
        r = self.r_m
        return np.stack([r * np.cos(theta), r * np.sin(theta), self.z(theta)], axis=-1)

    def derivative(self, theta) -> np.ndarray:
        """C'(theta) = dC/dtheta, (..., 3) in m/rad."""
        theta = np.asarray(theta, dtype=float)
        r = self.r_m
        s, c = np.sin(theta), np.cos(theta)
        return np.stack([-r * s, r * c, -(r**2) * s * c / self.z(theta)], axis=-1)

    def speed(self, theta):
        """|C'(theta)|: metres of seam per radian of theta."""
        return np.linalg.norm(self.derivative(theta), axis=-1)

    def normal_upper(self, theta) -> np.ndarray:
        """n_b: outward normal of the upper pipe (Rb) at C."""
        theta = np.asarray(theta, dtype=float)
        return np.stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)], axis=-1)

    def normal_lower(self, theta) -> np.ndarray:
        """n_a: outward normal of the lower pipe (Ra) at C."""
        theta = np.asarray(theta, dtype=float)
        return np.stack([np.zeros_like(theta), self.r_m * np.sin(theta), self.z(theta)], axis=-1) / self.R_m

    def bisector(self, theta) -> np.ndarray:
        """b: the fillet bisector, unit."""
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
        # b is not exactly orthogonal to t in general (b lies in the normals' plane, t is orthogonal to both
        # normals, so it is), but normalise s anyway so F is orthonormal to rounding.
        s /= np.linalg.norm(s, axis=-1, keepdims=True)
        return np.stack([t, s, b], axis=-1)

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
            s = cumulative_simpson(self.speed(th + theta_start), x=th, initial=0.0)
            cache[key] = (th, s)
        return cache[key]
