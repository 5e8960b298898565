"""Transport-independent CiA 402 drive logic: statusword decode, controlword walk, count<->radian scaling."""

from __future__ import annotations

from collections import deque
from enum import IntEnum

import numpy as np

# Controlword commands (CiA 402, docs/PROTOCOLS.md section 2.1); bit 7 is fault reset (rising edge), bit 8 halt.
CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_DISABLE_OPERATION = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80
CW_HALT = 0x100
# The bits of a controlword that select the state-machine command (0-3; 7 and 8 are handled apart).
CW_COMMAND_MASK = 0x0F

# Statusword bits.
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5  # 0 = quick stop active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_CSP_FOLLOWS_TARGET = 1 << 12
SW_CSP_FOLLOWING_ERROR = 1 << 13

MODE_CSP = 8


class DriveState(IntEnum):
    """CiA 402 power state machine states; UNKNOWN = no statusword yet or an undecodable one."""

    UNKNOWN = -1
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# (state, mask, value): the decode table of docs/PROTOCOLS.md section 2.1; the patterns are mutually exclusive.
STATE_DECODE_TABLE: tuple[tuple[DriveState, int, int], ...] = (
    (DriveState.NOT_READY_TO_SWITCH_ON, 0x4F, 0x00),
    (DriveState.SWITCH_ON_DISABLED, 0x4F, 0x40),
    (DriveState.READY_TO_SWITCH_ON, 0x6F, 0x21),
    (DriveState.SWITCHED_ON, 0x6F, 0x23),
    (DriveState.OPERATION_ENABLED, 0x6F, 0x27),
    (DriveState.QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (DriveState.FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (DriveState.FAULT, 0x4F, 0x08),
)

# The statusword low byte a drive reports in each state (bit 5 set except in quick stop, bit 4 with power).
STATUSWORD_OF_STATE: dict[DriveState, int] = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x00,
    DriveState.SWITCH_ON_DISABLED: 0x40 | SW_QUICK_STOP,
    DriveState.READY_TO_SWITCH_ON: 0x21,
    DriveState.SWITCHED_ON: 0x23 | SW_VOLTAGE_ENABLED,
    DriveState.OPERATION_ENABLED: 0x27 | SW_VOLTAGE_ENABLED,
    DriveState.QUICK_STOP_ACTIVE: 0x07 | SW_VOLTAGE_ENABLED,
    DriveState.FAULT_REACTION_ACTIVE: 0x0F | SW_VOLTAGE_ENABLED,
    DriveState.FAULT: 0x08,
}

# Commanded transitions of the power state machine (CiA 402 transitions 2-12, 16); the automatic
# ones (0, 1, 12 after the ramp, 13, 14) and fault reset (15) are handled apart.
COMMANDED_TRANSITIONS: dict[tuple[DriveState, int], DriveState] = {
    (DriveState.SWITCH_ON_DISABLED, CW_SHUTDOWN): DriveState.READY_TO_SWITCH_ON,  # 2
    (DriveState.READY_TO_SWITCH_ON, CW_SWITCH_ON): DriveState.SWITCHED_ON,  # 3
    (DriveState.SWITCHED_ON, CW_ENABLE_OPERATION): DriveState.OPERATION_ENABLED,  # 4
    (DriveState.OPERATION_ENABLED, CW_DISABLE_OPERATION): DriveState.SWITCHED_ON,  # 5
    (DriveState.SWITCHED_ON, CW_SHUTDOWN): DriveState.READY_TO_SWITCH_ON,  # 6
    (DriveState.READY_TO_SWITCH_ON, CW_DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,  # 7
    (DriveState.OPERATION_ENABLED, CW_SHUTDOWN): DriveState.READY_TO_SWITCH_ON,  # 8
    (DriveState.OPERATION_ENABLED, CW_DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,  # 9
    (DriveState.SWITCHED_ON, CW_DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,  # 10
    (DriveState.OPERATION_ENABLED, CW_QUICK_STOP): DriveState.QUICK_STOP_ACTIVE,  # 11
    (DriveState.QUICK_STOP_ACTIVE, CW_DISABLE_VOLTAGE): DriveState.SWITCH_ON_DISABLED,  # 12
}


def decode_state(statusword: int) -> DriveState:
    """Decode the power state from a statusword (0x6041) by the mask/value table. Pure, RT-safe."""
    for state, mask, value in STATE_DECODE_TABLE:
        if statusword & mask == value:
            return state
    return DriveState.UNKNOWN


def controlword_command(controlword: int) -> int | None:
    """Reduce a controlword to the command it encodes (CiA 402 bit patterns), ignoring bit 7 and bit 8.

    Returns one of CW_DISABLE_VOLTAGE, CW_QUICK_STOP, CW_SHUTDOWN, CW_SWITCH_ON, CW_ENABLE_OPERATION.
    Pure, RT-safe.
    """
    cw = controlword & CW_COMMAND_MASK
    if cw & 0x02 == 0:  # 0xxx xx0x: disable voltage wins over everything else
        return CW_DISABLE_VOLTAGE
    if cw & 0x06 == 0x02:  # 0xxx x01x
        return CW_QUICK_STOP
    if cw & 0x07 == 0x06:  # 0xxx x110
        return CW_SHUTDOWN
    if cw == CW_SWITCH_ON:
        return CW_SWITCH_ON
    if cw == CW_ENABLE_OPERATION:
        return CW_ENABLE_OPERATION
    return None


def apply_commanded_transition(state: DriveState, controlword: int) -> DriveState:
    """The state a commanded transition leads to from `state`, or `state` if none applies. Pure, RT-safe.

    A drive in READY TO SWITCH ON that receives "switch on + enable operation" (0x0F) goes to
    SWITCHED ON first (transition 3); the next evaluation then takes transition 4.
    """
    cmd = controlword_command(controlword)
    if cmd is None:
        return state
    if state is DriveState.READY_TO_SWITCH_ON and cmd == CW_ENABLE_OPERATION:
        return DriveState.SWITCHED_ON
    if cmd == CW_QUICK_STOP and state in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
        return DriveState.SWITCH_ON_DISABLED  # transitions 7 and 10 also take quick stop
    return COMMANDED_TRANSITIONS.get((state, cmd), state)


def _shortest_command_path() -> dict[tuple[DriveState, DriveState], int]:
    """First controlword of the shortest commanded path between every pair of states (BFS)."""
    first: dict[tuple[DriveState, DriveState], int] = {}
    states = [s for s in DriveState if s is not DriveState.UNKNOWN]
    for start in states:
        seen = {start}
        queue: deque[tuple[DriveState, int]] = deque()
        for (src, cw), dst in COMMANDED_TRANSITIONS.items():
            if src is start and dst not in seen:
                seen.add(dst)
                first[(start, dst)] = cw
                queue.append((dst, cw))
        while queue:
            node, cw0 = queue.popleft()
            for (src, _cw), dst in COMMANDED_TRANSITIONS.items():
                if src is node and dst not in seen:
                    seen.add(dst)
                    first[(start, dst)] = cw0
                    queue.append((dst, cw0))
    return first


_FIRST_COMMAND = _shortest_command_path()


def next_controlword(state: DriveState, target: DriveState = DriveState.OPERATION_ENABLED,
                     last_controlword: int = 0) -> int:
    """The controlword to send now to walk a drive from `state` towards `target`. Pure, RT-safe.

    FAULT: fault reset needs a rising edge of bit 7, so if the last controlword already had bit 7 set
    the answer is 0x00 first, then 0x80. FAULT REACTION ACTIVE and NOT READY TO SWITCH ON leave by
    themselves: the answer is 0x00 (which also prepares the fault-reset edge). From QUICK STOP ACTIVE
    the walk goes through SWITCH ON DISABLED (transition 12), as transition 16 exists only for the
    quick stop option codes 5..8. Once in `target`, the command that holds it is returned.
    """
    if state is DriveState.FAULT:
        if target is DriveState.FAULT:
            return CW_DISABLE_VOLTAGE
        return CW_DISABLE_VOLTAGE if last_controlword & CW_FAULT_RESET else CW_FAULT_RESET
    if state in (DriveState.FAULT_REACTION_ACTIVE, DriveState.NOT_READY_TO_SWITCH_ON, DriveState.UNKNOWN):
        return CW_DISABLE_VOLTAGE
    if state is target:
        return _HOLD_COMMAND.get(target, CW_DISABLE_VOLTAGE)
    try:
        return _FIRST_COMMAND[(state, target)]
    except KeyError:
        raise ValueError(f"no commanded path from {state.name} to {target.name}") from None


_HOLD_COMMAND = {
    DriveState.SWITCH_ON_DISABLED: CW_DISABLE_VOLTAGE,
    DriveState.READY_TO_SWITCH_ON: CW_SHUTDOWN,
    DriveState.SWITCHED_ON: CW_SWITCH_ON,
    DriveState.OPERATION_ENABLED: CW_ENABLE_OPERATION,
    DriveState.QUICK_STOP_ACTIVE: CW_QUICK_STOP,
}


def counts_to_rad(pos_counts, counts_per_rad, offset_counts=0, out=None) -> np.ndarray:
    """Joint position in rad from encoder counts: (counts - offset) / counts_per_rad. RT-safe with `out`.
    """
    counts = np.asarray(pos_counts, dtype=np.float64)
    if out is None:
        return (counts - offset_counts) / counts_per_rad
    np.subtract(counts, offset_counts, out=out)
    np.divide(out, counts_per_rad, out=out)
    return out


INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1


def rad_to_counts(pos_rad, counts_per_rad, offset_counts=0, out=None) -> np.ndarray:
    """Encoder counts (int64 holding int32 range) from rad: round(rad * counts_per_rad + offset), clipped.

    Clipping to the I32 range of 0x607A keeps a wild command from wrapping around. Pure, RT-safe with `out`.
    """
    counts = np.rint(np.asarray(pos_rad, dtype=np.float64) * counts_per_rad + offset_counts)
    np.clip(counts, INT32_MIN, INT32_MAX, out=counts)
    if out is None:
        return counts.astype(np.int64)
    out[...] = counts
    return out
