"""Simulated wrist-sensor calibration: the gripper alone at well-spread orientations, through the sensor model."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from weldctl.config import Cell
from weldctl.control.gravity import GravityModel, identify

from .ft_model import FtSensorModel

G_MPS2 = 9.81
# Orientations averaged per pose, as a real calibration averages a second of samples at rest.
SAMPLES_PER_POSE = 50


def calibration_orientations(n: int, seed: int) -> np.ndarray:
    """n sensor orientations in the world, spread over the sphere of gravity directions (seeded)."""
    return Rotation.random(n, random_state=seed).as_matrix()


def simulate_calibration(cell: Cell, i: int, seed: int, n_poses: int = 10, noise: bool = True) -> GravityModel:
    """Identify sensor i's bias and gripper load from n_poses simulated readings at rest (docs/THEORY.md eq. 28)."""
    p = cell.plant
    sensor = FtSensorModel(cell.sensor_for(cell.robots[i].name), np.random.default_rng(seed + 1000 * i),
                           noise=noise)
    R = calibration_orientations(n_poses, seed + i)
    G_w = np.array([0.0, 0.0, -G_MPS2 * p.gripper_mass_kg])
    c = np.array(p.gripper_com_m)
    F = np.zeros((n_poses, 3))
    T = np.zeros((n_poses, 3))
    t = 0.0
    for k in range(n_poses):
        f_true = R[k].T @ G_w
        t_true = np.cross(c, f_true)
        for _ in range(SAMPLES_PER_POSE):
            t += 1.0 / sensor.rate_hz
            s = sensor.measure(t, f_true, t_true)
            F[k] += s.force_n / SAMPLES_PER_POSE
            T[k] += s.torque_nm / SAMPLES_PER_POSE
    return identify(R, F, T)
