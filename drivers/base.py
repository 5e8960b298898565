"""Shared driver types: the samples drivers hand to the controller and the protocols backends implement."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from weldctl.drivers.cia402 import CW_ENABLE_OPERATION

# ---------------------------------------------------------------------------
# Force/torque sensors
# ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class WrenchSample:
    """One decoded force/torque record, in the sensor frame (force on the sensor).

    `t_s` is the receive time on the driver's injected monotonic clock, not a sensor time stamp;
    `seq` is the transport sequence (RDT sequence for UDP sensors), `ft_seq` the sensor's internal
    sample counter and `status` its raw status word (0 = OK).
    """

    t_s: float
    seq: int
    ft_seq: int
    status: int
    force_n: np.ndarray  # (3,) Fx Fy Fz in N
    torque_nm: np.ndarray  # (3,) Tx Ty Tz in N*m

    @property
    def ok(self) -> bool:
        """True when the sensor reported no fault in this record."""
        return self.status == 0

    def as_dict(self) -> dict:
        """Plain-value snapshot (numbers and lists) for telemetry, JSON and status output."""
        return {
            "t_s": float(self.t_s),
            "seq": int(self.seq),
            "ft_seq": int(self.ft_seq),
            "status": int(self.status),
            "force_n": [float(v) for v in self.force_n],
            "torque_nm": [float(v) for v in self.torque_nm],
        }


@runtime_checkable
class ForceSensor(Protocol):
    """A wrist force/torque sensor as the controller sees it."""

    def open(self) -> None:
        """Bring the sensor up and wait until data flows. May block; raises DriverError with the cause."""
        ...

    def read(self) -> WrenchSample | None:
        """Newest sample since the last call, or None if nothing new. Real-time safe: never blocks."""
        ...

    def close(self) -> None:
        """Stop the stream and release the transport. Idempotent; not real-time safe."""
        ...


# ---------------------------------------------------------------------------
# Servo drives (one robot's axes on one bus)
# ---------------------------------------------------------------------------


@dataclass(slots=True)
class AxisFeedback:
    """Feedback of one servo group, preallocated once and refilled in place by `ServoGroup.read()`.

    Arrays are (n,) over the group's axes. `state` holds `weldctl.drivers.cia402.DriveState` codes
    (-1 = unknown / no statusword yet); `age_cycles` counts sync cycles since each axis' feedback PDO
    last arrived (0 = fresh this cycle); `fault` is statusword bit 3; `last_emcy` is the last EMCY error
    code seen per axis (0 = none) and `emcy_count` how many EMCY frames arrived; `heartbeat_age_s` is
    the time since each drive's last heartbeat (inf = none yet) and `nmt_state` its last NMT state byte.
    """

    statusword: np.ndarray  # (n,) uint16
    state: np.ndarray  # (n,) int8, DriveState codes
    pos_fb_rad: np.ndarray  # (n,) float64, joint position in rad
    age_cycles: np.ndarray  # (n,) uint32
    fault: np.ndarray  # (n,) bool
    last_emcy: np.ndarray  # (n,) uint16
    emcy_count: np.ndarray  # (n,) uint32
    heartbeat_age_s: np.ndarray  # (n,) float64
    nmt_state: np.ndarray  # (n,) uint8

    @classmethod
    def empty(cls, n: int) -> AxisFeedback:
        """Allocate feedback for n axes: unknown state, stale (age saturated), no heartbeat yet."""
        return cls(
            statusword=np.zeros(n, dtype=np.uint16),
            state=np.full(n, -1, dtype=np.int8),
            pos_fb_rad=np.zeros(n, dtype=np.float64),
            age_cycles=np.full(n, np.iinfo(np.uint32).max, dtype=np.uint32),
            fault=np.zeros(n, dtype=bool),
            last_emcy=np.zeros(n, dtype=np.uint16),
            emcy_count=np.zeros(n, dtype=np.uint32),
            heartbeat_age_s=np.full(n, np.inf, dtype=np.float64),
            nmt_state=np.zeros(n, dtype=np.uint8),
        )

    def as_dict(self) -> dict:
        """Plain-value snapshot (numbers and lists) for telemetry, JSON and status output."""
        return {
            "statusword": [int(v) for v in self.statusword],
            "state": [int(v) for v in self.state],
            "pos_fb_rad": [float(v) for v in self.pos_fb_rad],
            "age_cycles": [int(v) for v in self.age_cycles],
            "fault": [bool(v) for v in self.fault],
            "last_emcy": [int(v) for v in self.last_emcy],
            "emcy_count": [int(v) for v in self.emcy_count],
            "heartbeat_age_s": [float(v) for v in self.heartbeat_age_s],
            "nmt_state": [int(v) for v in self.nmt_state],
        }


@dataclass(slots=True)
class AxisCommand:
    """Command of one servo group for the next sync: joint targets in rad and CiA 402 controlwords."""

    pos_cmd_rad: np.ndarray  # (n,) float64
    controlword: np.ndarray  # (n,) uint16

    @classmethod
    def zeros(cls, n: int, controlword: int = CW_ENABLE_OPERATION) -> AxisCommand:
        """Allocate a command for n axes: targets 0 rad, every controlword `controlword` (default: enable)."""
        return cls(pos_cmd_rad=np.zeros(n, dtype=np.float64),
                   controlword=np.full(n, controlword, dtype=np.uint16))


@runtime_checkable
class ServoGroup(Protocol):
    """One robot's axes on one bus (CANopen) or one segment (EtherCAT), as the controller sees them."""

    axis_names: tuple[str, ...]

    def open(self) -> None:
        """Bring comms up and configure the drives. Blocks; raises DriverError. After it read() works."""
        ...

    def enable(self) -> None:
        """Walk every drive to OPERATION ENABLED. Blocks; raises DriverError naming the stuck drive."""
        ...

    def read(self) -> AxisFeedback:
        """Ingest what arrived and return the (reused) feedback. Real-time safe: never blocks."""
        ...

    def write(self, cmd: AxisCommand) -> None:
        """Stage targets and controlwords for the next sync(). Real-time safe."""
        ...

    def send_pdos(self) -> None:
        """Send the staged commands now, ahead of sync(), which then sends only the SYNC. With several groups
        the controller sends every group's commands first and then the SYNCs back to back, so no bus's SYNC
        waits behind another bus's commands. Real-time safe. A transport whose commands and SYNC are one
        exchange (EtherCAT process data) does nothing here."""
        ...

    def sync(self) -> None:
        """Send every staged command not sent yet by send_pdos(), then the one SYNC of the cycle. Real-time
        safe."""
        ...

    def quick_stop(self) -> None:
        """Command quick stop on every axis from the next sync() on. Real-time safe."""
        ...

    def close(self) -> None:
        """Stop and release the transport. Idempotent; not real-time safe."""
        ...
