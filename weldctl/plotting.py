"""The paper's simulation figures (Figs. 11, 12, 16, 17, 19, 20) from telemetry records."""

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


def fig16_no_force_control(records, out: Path) -> Path:
    t = _arr(records, "t")
    h = _arr(records, "h_int_true")
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for k, name in enumerate("xyz"):
        a1.plot(t, h[:, k], label=f"f{name}")
        a2.plot(t, h[:, 3 + k], label=f"n{name}")
    a1.set_ylabel("internal force (N)")
    a2.set_ylabel("internal moment (N m)")
    a2.set_xlabel("time (s)")
    a1.legend()
    a2.legend()
    fig.suptitle("Fig. 16: internal wrench without force control (calibration error and disturbance)")
    return _save(fig, out / "fig16_no_force_control.png")


def fig17_constant_vs_adaptive(const, adapt, out: Path) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), sharey=True)
    for ax, recs, name in ((axes[0], const, "constant impedance"), (axes[1], adapt, "adaptive impedance")):
        t = _arr(recs, "t")
        ax.plot(t, _arr(recs, "h_int_true")[:, 2] - _arr(recs, "h_int_des")[:, 2])
        ax.set_title(name)
        ax.set_xlabel("time (s)")
    axes[0].set_ylabel("internal force error (N)")
    fig.suptitle("Fig. 17: constant vs adaptive impedance, same scenario and seed")
    return _save(fig, out / "fig17_constant_vs_adaptive.png")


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
