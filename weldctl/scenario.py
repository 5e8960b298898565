"""Simulation scenarios: a timeline, disturbance profiles, calibration errors and cell overrides, from TOML."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from weldctl.config import Cell, load_cell, merge
from weldctl.errors import ConfigError
from weldctl.paths import SCENARIO_DIR
from weldctl.schema import Context, Spec, choice, num, parse, sub, text, vec

AXES = ("x", "y", "z", "rx", "ry", "rz")


@dataclass(frozen=True, kw_only=True)
class Timeline:
    hold_s: float = num(0.0, 10.0, default=0.2, unit="s")


@dataclass(frozen=True, kw_only=True)
class Disturbance:
    """One component of the world disturbance wrench; times count from the start of the weld."""

    axis: str = choice(*AXES)
    shape: str = choice("pulse", "sine", "step")
    amplitude_n: float = num(-100.0, 100.0, unit="N or N m")
    start_s: float = num(0.0, 3600.0, unit="s")
    duration_s: float = num(0.0, 3600.0, lo_open=True, unit="s")
    frequency_hz: float = num(0.0, 100.0, default=0.5, unit="Hz")

    def value(self, t_weld_s: float) -> float:
        u = (t_weld_s - self.start_s) / self.duration_s
        if not 0.0 <= u <= 1.0:
            return 0.0
        if self.shape == "pulse":
            return self.amplitude_n * 0.5 * (1.0 - math.cos(2 * math.pi * u))
        if self.shape == "sine":
            return self.amplitude_n * math.sin(2 * math.pi * self.frequency_hz * (t_weld_s - self.start_s))
        return self.amplitude_n

    def values(self, t_weld_s: np.ndarray) -> np.ndarray:
        """`value` over an array of times, as one numpy expression (the plant asks per substep)."""
        u = (t_weld_s - self.start_s) / self.duration_s
        inside = (u >= 0.0) & (u <= 1.0)
        if self.shape == "pulse":
            v = 0.5 * (1.0 - np.cos(2 * np.pi * u))
        elif self.shape == "sine":
            v = np.sin(2 * np.pi * self.frequency_hz * (t_weld_s - self.start_s))
        else:
            v = np.ones_like(u)
        return np.where(inside, self.amplitude_n * v, 0.0)


@dataclass(frozen=True, kw_only=True)
class CalibrationError:
    """Base pose errors (dx dy dz m, rx ry rz rad) in each robot's nominal base frame."""

    transfer1: tuple[float, ...] = vec(6, -0.1, 0.1, default=(0.0,) * 6)
    transfer2: tuple[float, ...] = vec(6, -0.1, 0.1, default=(0.0,) * 6)
    welder: tuple[float, ...] = vec(6, -0.1, 0.1, default=(0.0,) * 6)


@dataclass(frozen=True, kw_only=True)
class ScenarioFile:
    name: str = text()
    seed: int = num(0, 2**31 - 1, default=0)
    sensor_noise: bool = True
    timeline: Timeline = sub(Timeline)
    disturbance: tuple[Disturbance, ...] = field(default=(), metadata={"spec": Spec()})
    calibration_error: CalibrationError = sub(CalibrationError)


@dataclass(frozen=True)
class Scenario:
    spec: ScenarioFile
    cell: Cell
    path: Path

    def disturbance_world(self, t_weld_s: float) -> np.ndarray:
        w = np.zeros(6)
        for d in self.spec.disturbance:
            w[AXES.index(d.axis)] += d.value(t_weld_s)
        return w

    def disturbance_world_batch(self, t_weld_s: np.ndarray) -> np.ndarray:
        """(k, 6) world wrenches at the times (k,); equal to disturbance_world at each time."""
        t = np.asarray(t_weld_s, dtype=float)
        w = np.zeros((t.size, 6))
        for d in self.spec.disturbance:
            w[:, AXES.index(d.axis)] += d.values(t)
        return w

    @property
    def base_error(self) -> tuple[tuple[float, ...], ...]:
        c = self.spec.calibration_error
        return (c.transfer1, c.transfer2, c.welder)


def scenario_path(name_or_path: str) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def load_scenario(name_or_path: str = "paper", cell_path: str | Path | None = None,
                  control_mode: str | None = None, seed: int | None = None,
                  overrides: dict | None = None) -> Scenario:
    """Read a scenario; its [cell] table is merged over the cell file, then `overrides` (a nested dict, for
    tests and sweeps) over both; then both are validated."""
    path = scenario_path(name_or_path)
    try:
        table = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{path}: no such scenario (looked in {SCENARIO_DIR})") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except OSError as exc:  # a directory, no permission
        raise ConfigError(f"{path}: cannot read the scenario: {exc.strerror or exc}") from exc
    cell_over = table.pop("cell", {})
    if overrides:
        cell_over = merge(cell_over, overrides)
    if control_mode is not None:
        cell_over = merge(cell_over, {"control": {"mode": control_mode}})
    overrides = cell_over
    if seed is not None:
        table["seed"] = seed
    spec = parse(ScenarioFile, table, Context(path))
    cell = load_cell(cell_path, overrides=overrides)
    return Scenario(spec, cell, path)
