"""The closed kinematic chain in planning: a failed path solution as a PlanningError (docs/THEORY.md §3)."""

from __future__ import annotations

import numpy as np

# The cell's kinematics moved to weldctl/cell_kinematics.py (control uses it too and must not import planning);
# re-exported here for code written against the old place.
from weldctl.cell_kinematics import REASONS, TWO_PI, CellKinematics, PathIK, inv_T, translation  # noqa: F401
from weldctl.errors import PlanningError


def require(path: PathIK, robot_name: str, theta_rad: np.ndarray) -> None:
    """Turn a failed path solution into a PlanningError naming the robot, the reason and where."""
    if bool(np.all(path.ok)):
        return
    k = int(np.ravel(path.bad_sample)[0])
    why = REASONS[int(np.ravel(path.reason)[0])]
    raise PlanningError(
        f"{robot_name}: {why} at sample {k} (theta = {np.degrees(theta_rad[min(k, len(theta_rad) - 1)]):.1f} deg)"
    )
