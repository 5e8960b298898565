"""Collision model of the whole cell for coal through pinocchio: three robots, grippers, torch and both pipes."""

from __future__ import annotations

import re
from dataclasses import dataclass

import coal
import numpy as np
import pinocchio as pin

from weldctl.config import Cell
from weldctl.seam import seam_of

# Gripper and torch bodies (m). The jaws that close round each pipe are left out: they touch their own pipe by
# design. The torch's collision body stops short of the wire tip, which sits in the fillet by design; the
# nozzle is thin so that it fits the 90 deg corner of the seam at theta = 0 (bisector 45 deg to each wall).
GRIPPER_RADIUS_M = 0.04
GRIPPER_CLEARANCE_M = 0.005
TORCH_TIP_GAP_M = 0.02
NOZZLE_LENGTH_M = 0.05
NOZZLE_RADIUS_M = 0.008
TORCH_BODY_RADIUS_M = 0.02


def _prefixed_urdf(path, prefix: str) -> str:
    """The URDF with every link and joint name prefixed, so that two copies of one robot can share a model."""
    text = open(path).read()
    return re.sub(r'(<(?:link|joint|parent|child)\b[^>]*?\b(?:name|link)=")([^"]+)"', rf'\g<1>{prefix}\g<2>"', text)


@dataclass
class ClearanceReport:
    min_clearance_m: float
    pair: tuple[str, str]
    sample: int


class CellCollision:
    """One pinocchio model of all 18 joints plus one coal geometry model; pairs: robot-robot and robot-pipe."""

    def __init__(self, cell: Cell, T_flange_obj: np.ndarray):
        self.cell = cell
        model, geom = None, None
        for r in cell.robots:
            prefix = f"{r.name}/"
            xml = _prefixed_urdf(cell.urdf_path(r), prefix)
            m = pin.buildModelFromXML(xml)
            g = pin.buildGeomFromUrdfString(m, xml, pin.GeometryType.COLLISION)
            if model is None:
                model, geom = m, g
                # Robot 1's base is the world (checked at config load).
            else:
                model, geom = pin.appendModel(model, m, geom, g, 0, pin.SE3(r.T_base_world))
        self.model, self.geom = model, geom
        self.owner: dict[str, str] = {}
        for obj in geom.geometryObjects:
            self.owner[obj.name] = obj.name.split("/")[0]
        j6 = [model.getJointId(f"{r.name}/joint_6") for r in cell.robots]
        flange_in_j6 = [model.frames[model.getFrameId(f"{r.name}/{r.flange_frame}")].placement for r in cell.robots]
        w = cell.workpiece

        def add(name, owner, joint, T_geom_flange_or_j6, shape):
            obj = pin.GeometryObject(name, joint, pin.SE3(T_geom_flange_or_j6), shape)
            geom.addGeometryObject(obj)
            self.owner[name] = owner

        def along_z(z0, z1):
            T = np.eye(4)
            T[2, 3] = 0.5 * (z0 + z1)
            return T

        for i in range(2):
            r = cell.robots[i]
            tcp_z = r.tcp_xyz_m[2]
            pipe_r = w.lower_radius_m if i == 0 else 0.0
            z1 = tcp_z - pipe_r - GRIPPER_CLEARANCE_M if i == 0 else tcp_z - 0.02 - GRIPPER_CLEARANCE_M
            add(f"{r.name}/gripper", r.name, j6[i], flange_in_j6[i].homogeneous @ along_z(0.0, z1),
                coal.Cylinder(GRIPPER_RADIUS_M, z1))
        weld = cell.welder
        L = weld.tcp_xyz_m[2]
        nozzle0, nozzle1 = L - TORCH_TIP_GAP_M - NOZZLE_LENGTH_M, L - TORCH_TIP_GAP_M
        add(f"{weld.name}/nozzle", weld.name, j6[2], flange_in_j6[2].homogeneous @ along_z(nozzle0, nozzle1),
            coal.Cylinder(NOZZLE_RADIUS_M, nozzle1 - nozzle0))
        add(f"{weld.name}/torch", weld.name, j6[2], flange_in_j6[2].homogeneous @ along_z(0.0, nozzle0),
            coal.Cylinder(TORCH_BODY_RADIUS_M, nozzle0))
        # Both pipes ride on robot 1's joint 6: the grasp is rigid in the plan.
        T_obj_j6 = flange_in_j6[0].homogeneous @ np.linalg.inv(T_flange_obj[0])
        T_lower = np.eye(4)
        T_lower[:3, :3] = pin.utils.rotate("y", np.pi / 2)
        # The branch along its own axis, from the seam's lowest point on that axis (what lies between there and
        # the wall is inside the main pipe: solid to the torch either way) to its free end (docs/SEAM.md).
        seam = seam_of(w)
        h0 = float(seam.axial(np.linspace(0.0, 2 * np.pi, 721)).min())
        T_upper = seam.T_branch_o @ along_z(h0, seam.crown_axial_m + w.upper_length_m)
        add("pipe/lower", "pipe", j6[0], T_obj_j6 @ T_lower, coal.Cylinder(w.lower_radius_m, w.lower_length_m))
        add("pipe/upper", "pipe", j6[0], T_obj_j6 @ T_upper,
            coal.Cylinder(w.upper_radius_m, seam.crown_axial_m + w.upper_length_m - h0))
        own = {(f"{cell.robots[0].name}/gripper", "pipe/lower"), (f"{cell.robots[1].name}/gripper", "pipe/upper")}
        names = [o.name for o in geom.geometryObjects]
        self.pairs: list[tuple[str, str]] = []
        for a in range(len(names)):
            for b in range(a + 1, len(names)):
                na, nb = names[a], names[b]
                oa, ob = self.owner[na], self.owner[nb]
                if oa == ob or (na, nb) in own or (nb, na) in own:
                    continue
                geom.addCollisionPair(pin.CollisionPair(a, b))
                self.pairs.append((na, nb))
        self.data = model.createData()
        self.gdata = pin.GeometryData(geom)
        self.margin_m = 0.0
        # A second workspace whose collision requests carry a security margin: "closer than margin" = collision.
        self.gdata_margin = pin.GeometryData(geom)
        # The robots' joint order inside the combined model is config order, six each.
        assert model.nq == 18

    def distances(self, q18: np.ndarray) -> np.ndarray:
        """Signed distance of every pair at one configuration (negative = penetration)."""
        pin.computeDistances(self.model, self.data, self.geom, self.gdata, np.asarray(q18, dtype=float))
        return np.array([r.min_distance for r in self.gdata.distanceResults])

    def set_margin(self, margin_m: float) -> None:
        """Margin on every pair except torch-pipe: the torch works inside the fillet, millimetres from both."""
        for (a, b), req in zip(self.pairs, self.gdata_margin.collisionRequests, strict=True):
            torch_pipe = {self.owner[a], self.owner[b]} == {self.cell.welder.name, "pipe"} and (
                "torch" in a + b or "nozzle" in a + b)
            req.security_margin = 0.0 if torch_pipe else margin_m
        self.margin_m = margin_m

    def collides(self, q18: np.ndarray, with_margin: bool = False) -> bool:
        """Any pair in contact (or closer than the margin); stops at the first hit."""
        gdata = self.gdata_margin if with_margin else self.gdata
        return bool(pin.computeCollisions(self.model, self.data, self.geom, gdata, np.asarray(q18, dtype=float), True))

    def clearance(self, Q18: np.ndarray, every: int = 1) -> ClearanceReport:
        """The minimum clearance over samples and the pair that sets it."""
        best = ClearanceReport(np.inf, ("", ""), -1)
        for k in range(0, len(Q18), every):
            d = self.distances(Q18[k])
            j = int(np.argmin(d))
            if d[j] < best.min_clearance_m:
                best = ClearanceReport(float(d[j]), self.pairs[j], k)
        last = len(Q18) - 1
        if every > 1 and last % every:
            d = self.distances(Q18[last])
            j = int(np.argmin(d))
            if d[j] < best.min_clearance_m:
                best = ClearanceReport(float(d[j]), self.pairs[j], last)
        return best
