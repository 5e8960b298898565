"""The object's and the torch's trajectory in the flat welding position (docs/THEORY.md §2) and the seam time law."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from ruckig import InputParameter, OutputParameter, Result, Ruckig

from weldctl.config import Cell
from weldctl.errors import PlanningError
from weldctl.seam import seam_of


def rot_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def torch_in_weld_frame(travel_angle_rad: float) -> np.ndarray:
    """Torch orientation in weld-frame coordinates [t, s, b]: z along a = -cos(tau) b + sin(tau) t, x ahead."""
    tau = travel_angle_rad
    z = np.array([np.sin(tau), 0.0, -np.cos(tau)])
    x = np.array([np.cos(tau), 0.0, np.sin(tau)])
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class TimeLaw:
    """Arc length s(t) along the seam, sampled at the controller period: t, s, s_dot, s_ddot, s_dddot."""

    t_s: np.ndarray
    s_m: np.ndarray
    v_m_s: np.ndarray
    a_m_s2: np.ndarray
    j_m_s3: np.ndarray

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])


def seam_time_law(length_m: float, v_max: float, a_max: float, j_max: float, period_s: float) -> TimeLaw:
    """A jerk-limited rest-to-rest move of the seam parameter, constant speed in between (ruckig, 1 DoF)."""
    otg = Ruckig(1, period_s)
    inp, out = InputParameter(1), OutputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [0.0], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [length_m], [0.0], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [v_max], [a_max], [j_max]
    rows = [(0.0, 0.0, 0.0, 0.0, 0.0)]
    result = Result.Working
    while result == Result.Working:
        result = otg.update(inp, out)
        if result not in (Result.Working, Result.Finished):
            raise PlanningError(f"ruckig could not time the seam: {result}")
        rows.append((out.time, out.new_position[0], out.new_velocity[0], out.new_acceleration[0], out.new_jerk[0]))
        out.pass_to_input(inp)
    arr = np.array(rows)
    # ruckig's last step lands exactly on the target; pin it so the last sample is the seam end to rounding.
    arr[-1, 1:4] = (length_m, 0.0, 0.0)
    return TimeLaw(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4])


@dataclass(frozen=True)
class WeldPath:
    """Everything the closed chain needs, per sample k, in frame o (object reference) unless named otherwise."""

    theta_rad: np.ndarray          # (N,)
    R_m_o: np.ndarray              # (N, 3, 3) object orientation
    p_m_o: np.ndarray              # (N, 3) object position
    T_m_o: np.ndarray              # (N, 4, 4)
    T_torch_o: np.ndarray          # (N, 4, 4) the torch tip frame (TCP of the welding robot)
    seam_o: np.ndarray             # (N, 3) the arc point = R_m^o C(theta) + p_m^o


class ObjectTrajectory:
    """R_m^o(theta) = F_d F(theta)^T: the weld frame stays constant in the world, so the weld is always flat."""

    def __init__(self, cell: Cell):
        w, s = cell.workpiece, cell.seam
        self.geometry = seam_of(w)
        self.F_d = rot_z(s.weld_yaw_rad)
        self.mode = s.position_mode
        self.theta_start_rad = s.theta_start_rad
        self.R_torch_o = self.F_d @ torch_in_weld_frame(s.travel_angle_rad)
        # Seam-fixed mode holds the arc where object-fixed mode starts it, so both modes share the first sample.
        geo, th0 = self.geometry, self.theta_start_rad
        self.p_arc_o = self.F_d @ geo.frame(th0).T @ geo.point(th0)

    def at(self, theta_rad: np.ndarray) -> WeldPath:
        theta = np.atleast_1d(np.asarray(theta_rad, dtype=float))
        F = self.geometry.frame(theta)
        R = self.F_d @ np.swapaxes(F, -1, -2)
        C_rot = np.einsum("nij,nj->ni", R, self.geometry.point(theta))
        if self.mode == "object-fixed":
            p = np.zeros_like(C_rot)
        else:
            p = self.p_arc_o - C_rot
        T = np.tile(np.eye(4), (len(theta), 1, 1))
        T[:, :3, :3], T[:, :3, 3] = R, p
        T_torch = np.tile(np.eye(4), (len(theta), 1, 1))
        T_torch[:, :3, :3] = self.R_torch_o
        T_torch[:, :3, 3] = C_rot + p
        return WeldPath(theta, R, p, T, T_torch, C_rot + p)

    def twist_o(self, theta_rad: np.ndarray) -> np.ndarray:
        """Object twist per unit theta, [dp/dtheta; omega/theta_dot] in o, (N, 6), by central differences."""
        h = 1e-6
        a, b = self.at(theta_rad - h), self.at(theta_rad + h)
        v = (b.p_m_o - a.p_m_o) / (2 * h)
        dR = (b.R_m_o - a.R_m_o) / (2 * h)
        W = dR @ np.swapaxes(self.at(theta_rad).R_m_o, -1, -2)
        w = np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=-1)
        return np.concatenate([v, w], axis=-1)

    def theta_of_time(self, law: TimeLaw) -> np.ndarray:
        return self.geometry.theta_at(law.s_m, self.theta_start_rad)
