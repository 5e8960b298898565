"""The paper's simulation figures (Figs. 9, 11, 12, 16, 17, 18, 19, 20) from telemetry records."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def _arr(records, key):
    return np.array([r[key] for r in records], dtype=float)


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def fig11_object(records, out: Path) -> Path:
    """Desired vs actual object trajectory under the disturbance."""
    t = _arr(records, "t")
    plan, act = _arr(records, "obj_pos_plan"), _arr(records, "obj_pos_actual")
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, k, name in zip(axes, (0, 1), ("x", "y"), strict=True):
        ax.plot(t, (plan[:, k] - plan[0, k]) * 1000, label="desired")
        ax.plot(t, (act[:, k] - plan[0, k]) * 1000, label="actual", alpha=0.8)
        ax.set_ylabel(f"object {name} - start (mm)")
        ax.legend()
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Fig. 11: desired and actual object trajectory under the disturbance")
    return _save(fig, out / "fig11_object_trajectory.png")


def fig12_internal(records, out: Path) -> Path:
    t = _arr(records, "t")
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, _arr(records, "h_int_des")[:, 2], label="desired", lw=2)
    ax.plot(t, _arr(records, "h_int")[:, 2], label="measured (sensors)", alpha=0.6)
    if all("h_int_true" in r for r in records):  # the plant's truth: lockstep runs (not the daemon's records)
        ax.plot(t, _arr(records, "h_int_true")[:, 2], label="actual (plant)", alpha=0.8)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("internal force along z_m (N)")
    ax.legend()
    ax.set_title("Fig. 12: internal force tracking")
    return _save(fig, out / "fig12_internal_force.png")


def _welding(records):
    """The records of the welding phase (the whole run if it never welded)."""
    w = [r for r in records if r.get("state") == "welding"]
    return w or records


def fig9_disturbance(records, out: Path) -> Path | None:
    """The disturbance wrench on the object (world frame) the plant applied; None if the records lack it."""
    if not all("disturbance" in r for r in records):
        return None
    t = _arr(records, "t")
    d = _arr(records, "disturbance")
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for k, name in enumerate("xyz"):
        ax.plot(t, d[:, k], label=f"F{name}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("disturbance force (N, world)")
    ax.legend()
    ax.set_title("Fig. 9: disturbance on the workpiece")
    return _save(fig, out / "fig9_disturbance.png")


def fig16_no_force_control(records, out: Path) -> Path:
    """Per transfer robot, the wrench it exerts on the workpiece (measured, frame m) with no force control."""
    t = _arr(records, "t")
    h = _arr(records, "h_meas")
    fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
    for i in range(2):
        for k, name in enumerate("xyz"):
            axes[0, i].plot(t, h[:, 6 * i + k], label=f"f{name}")
            axes[1, i].plot(t, h[:, 6 * i + 3 + k], label=f"n{name}")
        axes[0, i].set_title(f"transfer robot {i + 1}")
        axes[0, i].set_ylabel("force on the workpiece (N)")
        axes[1, i].set_ylabel("moment (N m)")
        axes[1, i].set_xlabel("time (s)")
        axes[0, i].legend()
        axes[1, i].legend()
    fig.suptitle("Fig. 16: each robot's wrench without force control (calibration error and disturbance)")
    return _save(fig, out / "fig16_no_force_control.png")


def fig17_constant_vs_adaptive(const, adapt, out: Path) -> Path:
    """Per transfer robot, its measured force along the press against the desired, constant vs adaptive,
    over the welding phase (the axis scaled to it, not to the engage ramp)."""
    fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True)
    for col, (recs, name) in enumerate(((const, "constant impedance"), (adapt, "adaptive impedance"))):
        w = _welding(recs)
        t = _arr(w, "t")
        h = _arr(w, "h_meas")
        des = _arr(w, "h_int_des")[:, 2]
        for i in range(2):
            sign = 1.0 if i == 0 else -1.0  # robot 2 pushes the other way along z_m
            ax = axes[i, col]
            ax.plot(t, sign * h[:, 6 * i + 2] - des, lw=0.8)
            ax.set_title(f"{name}, transfer robot {i + 1}")
            ax.set_ylabel("press force - desired (N)")
        axes[1, col].set_xlabel("time (s)")
    fig.suptitle("Fig. 17: press force error per robot while welding, constant vs adaptive")
    return _save(fig, out / "fig17_constant_vs_adaptive.png")


def fig18_paths(records, out: Path) -> Path:
    """The desired end-effector paths of the three robots and the workpiece centre, in the world."""
    w = _welding(records)
    tcp = _arr(w, "tcp_pos_plan")
    obj = _arr(w, "obj_pos_plan")
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection="3d")
    for i, name in enumerate(("transfer 1", "transfer 2", "welder")):
        ax.plot(tcp[:, i, 0], tcp[:, i, 1], tcp[:, i, 2], label=f"{name} TCP")
    ax.plot(obj[:, 0], obj[:, 1], obj[:, 2], "k--", label="workpiece centre")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend()
    ax.set_title("Fig. 18: desired end-effector and workpiece-centre paths")
    return _save(fig, out / "fig18_paths.png")


def fig19_20_deviation(records, out: Path) -> list[Path]:
    t = _arr(records, "t")
    act, plan = _arr(records, "tcp_pos_actual"), _arr(records, "tcp_pos_plan")
    dev = (act - plan) * 1000
    paths = []
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, i in zip(axes, (0, 1), strict=True):
        for k, name in enumerate("xyz"):
            ax.plot(t, dev[:, i, k], label=name)
        ax.set_ylabel(f"transfer {i + 1} TCP deviation (mm)")
        ax.legend()
    axes[-1].set_xlabel("time (s)")
    fig.suptitle("Fig. 19: trajectory deviation of the transfer robots (actual - planned)")
    paths.append(_save(fig, out / "fig19_transfer_deviation.png"))
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for k, name in enumerate("xyz"):
        a1.plot(t, dev[:, 2, k], label=name)
    a1.set_ylabel("torch deviation from plan (mm)")
    a1.legend()
    a2.plot(t, _arr(records, "torch_err_m") * 1000)
    a2.set_ylabel("torch tip to actual seam (mm)")
    a2.set_xlabel("time (s)")
    fig.suptitle("Fig. 20: trajectory deviation of the welding robot")
    paths.append(_save(fig, out / "fig20_welder_deviation.png"))
    return paths


def write_telemetry_plots(records, out_dir) -> list[Path]:
    """Every figure one run can give (Figs. 11, 12, 19, 20; Fig. 16 when the run had no force control)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [fig11_object(records, out), fig12_internal(records, out), *fig19_20_deviation(records, out)]
    if all("tcp_pos_plan" in r and "obj_pos_plan" in r for r in records):
        paths.append(fig18_paths(records, out))
    f9 = fig9_disturbance(records, out)
    if f9 is not None:
        paths.append(f9)
    return paths


def write_sim_plots(runs: dict, out_dir) -> list[Path]:
    """All figures from lockstep runs keyed by control mode."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    main = runs.get("adaptive") or next(iter(runs.values()))
    paths = write_telemetry_plots(main.records, out)
    if "none" in runs:
        paths.append(fig16_no_force_control(runs["none"].records, out))
    if "constant" in runs and "adaptive" in runs:
        paths.append(fig17_constant_vs_adaptive(runs["constant"].records, runs["adaptive"].records, out))
    return paths
