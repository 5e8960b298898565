"""Wrist F/T calibration (docs/THEORY.md §6): choose well-spread wrist poses, run them in the cycle, fit the models.

Three parts, split by where they may run:
- `wrist_poses` (offline, in the CLI): for each transfer robot, candidate orientations that move only the three
  wrist joints about the current configuration, and a greedy farthest-point choice of n of them that spreads the
  direction of gravity in the sensor frame (what makes the least-squares problem of `gravity.identify`
  well conditioned; rotations about the vertical alone are rank deficient).
- `CalibrationRun` (in the daemon's 5 ms cycle): one synchronised, jerk-limited 18-axis move per pose (ruckig,
  planned when the segment starts, ~0.1 ms, read sample by sample), a settle time, then the sensors averaged
  at rest; finally the move back to where it started. Pure state machine over preallocated sums.
- `fit` (offline, in the CLI): `gravity.identify` per sensor on the averaged readings, with the residuals and
  condition number checked against limits so a poor fit is refused rather than written.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from weldctl.control.gravity import MAX_CONDITION, GravityCalibrationError, GravityModel, identify
from weldctl.errors import ConfigError, WeldctlError
from weldctl.planning.moves import SampledMove

POSES_MIN, POSES_MAX = 8, 12
# Wrist offsets from the current configuration (joints 4, 5, 6): a quarter turn of the forearm roll, 60 deg of
# wrist bend and the flange roll in quarter turns give gravity directions over most of the sphere in the
# sensor frame while the arm (joints 1-3), and so the wrist centre, stays where it is.
D4_RAD = np.radians([-90.0, -45.0, 0.0, 45.0, 90.0])
D5_RAD = np.radians([-60.0, -30.0, 0.0, 30.0, 60.0])
D6_RAD = np.radians([-90.0, 0.0, 90.0, 180.0])
WRIST = slice(3, 6)
# The daemon refuses a pose that moves a wrist joint further than this from where the run started, or any
# other joint at all: the calibration envelope is the wrist alone.
MAX_WRIST_EXCURSION_RAD = np.radians(200.0)
# Moves run at this fraction of every axis's velocity, acceleration and jerk limit: the wrist joints' full speed
# (6-9 rad/s) would put the following error near its 0.05 rad window once the feedback's age jitters by a cycle
# or two (0.056 rad measured at half speed against sim-cell); a quarter keeps it near half the window.
SPEED_FRACTION = 0.25
SETTLE_S = 0.4        # the servos and the sensor's filter at rest before averaging
AVERAGE_S = 0.3       # readings averaged per pose
# Fit acceptance: RMS residual per component. The simulated sensors (0.05 N / 0.002 N m noise, averaged)
# fit to ~0.01 N; a held workpiece or a loose gripper leaves residuals of newtons.
MAX_RESIDUAL_N = 0.3
MAX_RESIDUAL_NM = 0.03
MIN_MASS_KG = 0.05
# The daemon stops a calibration whose sensor force magnitude changes by more than this from the start: a
# hanging gripper's changes as the wrist turns only by up to twice the bias (~2.6 N with the simulated sensors'
# 1.3 N) and its own acceleration (< 0.3 N at SPEED_FRACTION); a held workpiece reaches it after ~0.6 mm of
# wrist motion at 1e4 N/m, early in a jerk-limited move (15 N let the stop reach 94 N of contact force in
# lockstep; 6 N keeps it below 10 N). A sensor with a larger bias needs a larger value.
MAX_LOAD_CHANGE_N = 6.0


def gravity_in_sensor(R_s_w: np.ndarray) -> np.ndarray:
    """Unit direction of gravity in each sensor frame: R^T (0, 0, -1), (K, 3)."""
    return -np.asarray(R_s_w)[:, 2, :]


def force_condition(R_s_w: np.ndarray) -> float:
    """Condition number of the force problem [I3, R_k^T] of `gravity.identify` for these orientations."""
    K = len(R_s_w)
    A = np.zeros((K, 3, 6))
    A[:, :, :3] = np.eye(3)
    A[:, :, 3:] = np.transpose(R_s_w, (0, 2, 1))
    return float(np.linalg.cond(A.reshape(3 * K, 6)))


def _farthest_points(dirs: np.ndarray, n: int, first: int) -> list[int]:
    """Greedy farthest-point choice on the unit sphere, starting from `first`."""
    chosen = [first]
    d_min = np.arccos(np.clip(dirs @ dirs[first], -1.0, 1.0))
    for _ in range(n - 1):
        j = int(np.argmax(d_min))
        chosen.append(j)
        d_min = np.minimum(d_min, np.arccos(np.clip(dirs @ dirs[j], -1.0, 1.0)))
    return chosen


def wrist_poses(kin, q_start_rad: np.ndarray, n: int, transfer=(0, 1)) -> np.ndarray:
    """(n, 18) joint targets: pose k moves each transfer robot's wrist to its k-th chosen orientation; the
    welder and every arm joint stay at q_start. Raises WeldctlError if n is out of range or the reachable
    orientations cannot make a well-conditioned problem. Not real-time safe (batch FK over ~100 candidates)."""
    if not POSES_MIN <= n <= POSES_MAX:
        raise WeldctlError(f"calibrate-ft: {n} poses requested, {POSES_MIN} to {POSES_MAX} allowed")
    q_start_rad = np.asarray(q_start_rad, dtype=float)
    poses = np.repeat(q_start_rad[None], n, axis=0)
    grid = np.stack(np.meshgrid(D4_RAD, D5_RAD, D6_RAD, indexing="ij"), axis=-1).reshape(-1, 3)
    # Offset (0, 0, 0), the start itself, is the first pose: the run begins with a reading where it stands.
    zero = int(np.flatnonzero(~grid.any(axis=1))[0])
    for i in transfer:
        model = kin.models[i]
        sl = slice(6 * i, 6 * i + 6)
        Q = np.repeat(q_start_rad[sl][None], len(grid), axis=0)
        Q[:, WRIST] += grid
        ok = np.all((Q >= model.pos_min_rad) & (Q <= model.pos_max_rad), axis=1)
        ok[zero] = True
        idx = np.flatnonzero(ok)
        R = kin.T_base_world[i, :3, :3] @ model.fk_flange_batch(Q[idx])[:, :3, :3]
        chosen = _farthest_points(gravity_in_sensor(R), n, int(np.flatnonzero(idx == zero)[0]))
        cond = force_condition(R[chosen])
        if not cond <= 0.5 * MAX_CONDITION:
            raise WeldctlError(
                f"calibrate-ft: robot {i + 1}'s reachable wrist orientations give a condition number of {cond:.3g} "
                f"(at most {0.5 * MAX_CONDITION:g} wanted): move the wrist away from its joint limits first")
        order = _nearest_neighbour_order(Q[idx][chosen][:, WRIST])
        poses[:, sl] = Q[idx][chosen][order]
    return poses


def _nearest_neighbour_order(W: np.ndarray) -> list[int]:
    """Visit order starting at index 0, always to the nearest unvisited pose (largest joint offset)."""
    left = list(range(1, len(W)))
    order = [0]
    while left:
        d = [np.abs(W[j] - W[order[-1]]).max() for j in left]
        order.append(left.pop(int(np.argmin(d))))
    return order


def validate_poses(poses, q_start_rad: np.ndarray, pos_min_rad: np.ndarray, pos_max_rad: np.ndarray,
                   transfer=(0, 1)) -> np.ndarray:
    """The daemon's check of poses sent by a client: shape, count, finite, joint limits, and wrist-only
    motion of the transfer robots within MAX_WRIST_EXCURSION_RAD. Returns (n, 18) or raises WeldctlError."""
    try:
        P = np.asarray(poses, dtype=float)
    except (TypeError, ValueError) as exc:
        raise WeldctlError(f"calibrate: poses must be a list of 18-number lists ({exc})") from None
    if P.ndim != 2 or P.shape[1] != 18 or not POSES_MIN <= len(P) <= POSES_MAX:
        raise WeldctlError(f"calibrate: poses must be {POSES_MIN} to {POSES_MAX} lists of 18 joint values, "
                           f"got shape {P.shape}")
    if not np.isfinite(P).all():
        raise WeldctlError("calibrate: poses contain a non-finite value")
    bad = np.argwhere((P < pos_min_rad) | (P > pos_max_rad))
    if len(bad):
        k, j = bad[0]
        lim = pos_min_rad[j] if P[k, j] < pos_min_rad[j] else pos_max_rad[j]
        raise WeldctlError(f"calibrate: pose {k} axis {j} = {P[k, j]:.4f} rad beyond its limit {lim:.4f} rad")
    moving = np.zeros(18, bool)
    for i in transfer:
        moving[6 * i + 3:6 * i + 6] = True
    d = np.abs(P - q_start_rad[None])
    if (d[:, ~moving] > 1e-9).any():
        k, j = np.argwhere(d[:, ~moving] > 1e-9)[0]
        axis = np.flatnonzero(~moving)[j]
        raise WeldctlError(f"calibrate: pose {k} moves axis {axis} by {d[k, axis]:.4f} rad: only the transfer "
                           "robots' wrist joints (4-6) may move during a calibration")
    if (d > MAX_WRIST_EXCURSION_RAD).any():
        k, j = np.argwhere(d > MAX_WRIST_EXCURSION_RAD)[0]
        raise WeldctlError(f"calibrate: pose {k} moves axis {j} by {d[k, j]:.3f} rad, more than "
                           f"{MAX_WRIST_EXCURSION_RAD:.3f} rad")
    return P


MOVE, SETTLE, AVERAGE, RETURN, DONE = range(5)
PHASES = ("move", "settle", "average", "return", "done")


class CalibrationRun:
    """The in-cycle sequencer: for each pose, move (ruckig, all axes together), settle, average both sensors.

    `step` returns the 18-axis command for this cycle; `done` once back at the start. Averages use only fresh,
    accepted sensor samples; a pose whose average has too few samples is reported by `result`.
    """

    def __init__(self, poses: np.ndarray, q_start_rad: np.ndarray, vel_max, acc_max, jerk_max, period_s: float,
                 settle_s: float = SETTLE_S, average_s: float = AVERAGE_S, speed_fraction: float = SPEED_FRACTION):
        self.poses = np.array(poses, dtype=float)
        self.q_start = np.array(q_start_rad, dtype=float)
        f = float(speed_fraction)
        self.vel, self.acc, self.jerk = f * np.asarray(vel_max), f * np.asarray(acc_max), f * np.asarray(jerk_max)
        self.period_s = period_s
        self.settle_cycles = max(1, round(settle_s / period_s))
        self.average_cycles = max(1, round(average_s / period_s))
        n = len(self.poses)
        self.F_sum = np.zeros((2, n, 3))
        self.T_sum = np.zeros((2, n, 3))
        self.count = np.zeros((2, n), int)
        self.q_sum = np.zeros((n, 18))
        self.q_count = np.zeros(n, int)
        self.pose = 0
        self.phase = MOVE
        self.move: np.ndarray | None = None
        self.move_i = 0
        self.wait = 0
        self.q_cmd = self.q_start.copy()
        self.f_ref_n = np.full(2, np.nan)  # each sensor's force magnitude at the start (the load check's reference)

    @property
    def done(self) -> bool:
        return self.phase == DONE

    def progress(self) -> dict:
        return {"pose": self.pose, "poses": len(self.poses), "phase": PHASES[self.phase]}

    def step(self, q_fb_rad: np.ndarray, ft: np.ndarray, ft_fresh: np.ndarray) -> np.ndarray:
        """One cycle: the command to send. ft (2, 6) force-on-sensor readings, ft_fresh (2,) accepted this cycle."""
        for i in range(2):
            if ft_fresh[i] and self.f_ref_n[i] != self.f_ref_n[i]:
                self.f_ref_n[i] = np.sqrt(ft[i, 0] ** 2 + ft[i, 1] ** 2 + ft[i, 2] ** 2)
        if self.phase in (MOVE, RETURN):
            if self.move is None:
                goal = self.poses[self.pose] if self.phase == MOVE else self.q_start
                # ruckig plans the move in C++ (~0.1 ms) and it is read sample by sample: no cycle overruns.
                self.move = SampledMove(self.q_cmd, goal, self.vel, self.acc, self.jerk, self.period_s)
                self.move_i = 0
            self.move_i = min(self.move_i + 1, len(self.move) - 1)
            self.q_cmd[:] = self.move[self.move_i]
            if self.move_i == len(self.move) - 1:
                self.move = None
                if self.phase == RETURN:
                    self.phase = DONE
                else:
                    self.phase, self.wait = SETTLE, 0
        elif self.phase == SETTLE:
            self.wait += 1
            if self.wait >= self.settle_cycles:
                self.phase, self.wait = AVERAGE, 0
        elif self.phase == AVERAGE:
            k = self.pose
            for i in range(2):
                if ft_fresh[i]:
                    self.F_sum[i, k] += ft[i, :3]
                    self.T_sum[i, k] += ft[i, 3:]
                    self.count[i, k] += 1
            self.q_sum[k] += q_fb_rad
            self.q_count[k] += 1
            self.wait += 1
            if self.wait >= self.average_cycles:
                self.pose += 1
                self.phase = MOVE if self.pose < len(self.poses) else RETURN
        return self.q_cmd

    def result(self, kin) -> dict:
        """The averaged readings with each sensor's orientation in the world from the mean feedback at rest
        (msgpack-ready lists). Not real-time safe; call once done."""
        n = int(self.q_count.astype(bool).sum())
        q_mean = self.q_sum[:n] / np.maximum(1, self.q_count[:n])[:, None]
        sensors = []
        for i in range(2):
            c = np.maximum(1, self.count[i, :n])[:, None]
            R = [(kin.T_base_world[i, :3, :3] @ kin.models[i].fk_flange(q[6 * i:6 * i + 6])[:3, :3]).tolist()
                 for q in q_mean]
            sensors.append({"R_s_w": R, "F": (self.F_sum[i, :n] / c).tolist(), "T": (self.T_sum[i, :n] / c).tolist(),
                            "samples": self.count[i, :n].tolist()})
        return {"poses": n, "complete": self.phase == DONE, "sensors": sensors, "q_rest": q_mean.tolist()}


def fit(result: dict, max_residual_n: float = MAX_RESIDUAL_N, max_residual_nm: float = MAX_RESIDUAL_NM,
        min_samples: int = 10) -> tuple[GravityModel, GravityModel]:
    """Identify both sensors from a `CalibrationRun.result`; refuse (GravityCalibrationError naming the sensor,
    figure and limit) a run that is incomplete, under-sampled, ill-conditioned or fits worse than the limits."""
    if not result.get("complete"):
        raise GravityCalibrationError(f"calibration incomplete: {result.get('poses', 0)} poses recorded")
    models = []
    for i, s in enumerate(result["sensors"]):
        samples = np.asarray(s["samples"])
        if (samples < min_samples).any():
            k = int(np.argmin(samples))
            raise GravityCalibrationError(f"sensor {i + 1}: pose {k} averaged {samples[k]} samples, "
                                          f"at least {min_samples} needed (sensor silent?)")
        try:
            m = identify(np.asarray(s["R_s_w"]), np.asarray(s["F"]), np.asarray(s["T"]))
        except GravityCalibrationError as exc:
            raise GravityCalibrationError(f"sensor {i + 1}: {exc}") from None
        if m.residual_force_n_rms > max_residual_n:
            raise GravityCalibrationError(
                f"sensor {i + 1}: force residual {m.residual_force_n_rms:.3g} N RMS above the limit "
                f"{max_residual_n:g} N (is the workpiece still held, or the gripper loose?)")
        if m.residual_torque_nm_rms > max_residual_nm:
            raise GravityCalibrationError(
                f"sensor {i + 1}: torque residual {m.residual_torque_nm_rms:.3g} N m RMS above the limit "
                f"{max_residual_nm:g} N m (is the workpiece still held, or the gripper loose?)")
        if m.mass_kg < MIN_MASS_KG:
            raise GravityCalibrationError(f"sensor {i + 1}: identified load {m.mass_kg:.3g} kg below "
                                          f"{MIN_MASS_KG} kg: no gripper seen")
        models.append(m)
    return models[0], models[1]


def model_to_plain(m: GravityModel) -> dict:
    """One sensor's model as the calibration file and the daemon's `gravity` command carry it."""
    return {"F0": m.F0.tolist(), "T0": m.T0.tolist(), "G_w": m.G_w.tolist(), "mass_kg": m.mass_kg,
            "com_s": m.com_s.tolist(), "residual_force_n_rms": m.residual_force_n_rms,
            "residual_torque_nm_rms": m.residual_torque_nm_rms, "condition": m.condition}


def model_from_plain(s: dict, where: str) -> GravityModel:
    """The inverse of `model_to_plain`, with every field checked; raises WeldctlError naming `where`."""
    try:
        vec = {k: np.array(s[k], dtype=float) for k in ("F0", "T0", "G_w", "com_s")}
        scal = {k: float(s.get(k, d)) for k, d in (("mass_kg", None), ("residual_force_n_rms", 0.0),
                                                   ("residual_torque_nm_rms", 0.0), ("condition", 1.0))
                if k in s or d is not None}
    except (KeyError, TypeError, ValueError) as exc:
        raise WeldctlError(f"{where}: not a sensor calibration ({type(exc).__name__}: {exc})") from None
    if "mass_kg" not in scal:
        raise WeldctlError(f"{where}: not a sensor calibration (mass_kg missing)")
    for k, v in vec.items():
        if v.shape != (3,) or not np.isfinite(v).all():
            raise WeldctlError(f"{where}.{k}: must be 3 finite numbers, got {s[k]!r}")
    if not (0.0 <= scal["mass_kg"] < 100.0):
        raise WeldctlError(f"{where}.mass_kg = {scal['mass_kg']} must be in [0, 100) kg")
    return GravityModel(F0=vec["F0"], T0=vec["T0"], G_w=vec["G_w"], com_s=vec["com_s"], **scal)


def save_calibration(path, models, extra: dict | None = None) -> None:
    """The calibration file the daemon loads (`weldctl daemon --gravity FILE`): {"sensors": [model, model]}."""
    out = {"format": "weldctl-ft-calibration", "version": 1, **(extra or {}),
           "sensors": [model_to_plain(m) for m in models]}
    Path(path).write_text(json.dumps(out, indent=2) + "\n")


def load_calibration(path) -> tuple[GravityModel, GravityModel]:
    """Both sensors' models from a calibration file; ConfigError naming the file and field otherwise."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{path}: not a sensor calibration file ({' '.join(str(exc).split())})") from None
    if isinstance(data, dict) and data.get("format", CALIBRATION_FORMAT) != CALIBRATION_FORMAT:
        raise ConfigError(f"{path}: format {data['format']!r}, not a sensor calibration ({CALIBRATION_FORMAT!r})")
    if isinstance(data, dict) and data.get("version", 1) != 1:
        raise ConfigError(f"{path}: calibration version {data['version']!r}, this weldctl reads version 1: "
                          "run `weldctl calibrate-ft` again")
    return models_from_plain(data, str(path))


CALIBRATION_FORMAT = "weldctl-ft-calibration"


def models_from_plain(data, where: str) -> tuple[GravityModel, GravityModel]:
    """{"sensors": [two models]} from a file or the daemon's `gravity` command; ConfigError naming `where`."""
    sensors = data.get("sensors") if isinstance(data, dict) else None
    if not isinstance(sensors, list) or len(sensors) != 2 or not all(isinstance(s, dict) for s in sensors):
        raise ConfigError(f"{where}: not a sensor calibration: \"sensors\" must be a list of two maps")
    try:
        return tuple(model_from_plain(s, f"{where}: sensors[{i}]") for i, s in enumerate(sensors))
    except WeldctlError as exc:
        raise ConfigError(str(exc)) from None
