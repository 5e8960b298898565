"""CiA 402 logic: statusword decode for every table row, controlword walks, fault-reset edge, scaling."""

import numpy as np
import pytest

from weldctl.drivers.cia402 import (
    STATUSWORD_OF_STATE,
    DriveState,
    apply_commanded_transition,
    counts_to_rad,
    decode_state,
    next_controlword,
    rad_to_counts,
)

# (state, mask, value) straight from docs/PROTOCOLS.md section 2.1.
TABLE = [
    (DriveState.NOT_READY_TO_SWITCH_ON, 0x4F, 0x00),
    (DriveState.SWITCH_ON_DISABLED, 0x4F, 0x40),
    (DriveState.READY_TO_SWITCH_ON, 0x6F, 0x21),
    (DriveState.SWITCHED_ON, 0x6F, 0x23),
    (DriveState.OPERATION_ENABLED, 0x6F, 0x27),
    (DriveState.QUICK_STOP_ACTIVE, 0x6F, 0x07),
    (DriveState.FAULT_REACTION_ACTIVE, 0x4F, 0x0F),
    (DriveState.FAULT, 0x4F, 0x08),
]


@pytest.mark.parametrize("state,mask,value", TABLE)
def test_decode_every_row_with_dont_care_bits(state, mask, value):
    assert decode_state(value) is state
    # Every combination of the bits outside the mask (low byte + bits 8..15 samples) keeps the state.
    free = ~mask & 0xFF
    for extra in range(256):
        if extra & ~free:
            continue
        for high in (0x0000, 0x0200, 0x1600, 0xFF00):
            assert decode_state(value | extra | high) is state


def test_decode_undecodable_is_unknown():
    assert decode_state(0x01) is DriveState.UNKNOWN
    assert decode_state(0x03) is DriveState.UNKNOWN
    assert decode_state(0x4F) is DriveState.UNKNOWN


def test_statusword_of_state_decodes_back():
    for state, sw in STATUSWORD_OF_STATE.items():
        assert decode_state(sw) is state


def _model_step(state, cw, last_cw, fault_cleared=True):
    """A minimal independent drive model: commanded transitions, automatic ones, fault reset edge."""
    if state is DriveState.FAULT:
        if cw & 0x80 and not last_cw & 0x80 and fault_cleared:
            return DriveState.SWITCH_ON_DISABLED
        return state
    if state is DriveState.FAULT_REACTION_ACTIVE:
        return DriveState.FAULT
    if state is DriveState.NOT_READY_TO_SWITCH_ON:
        return DriveState.SWITCH_ON_DISABLED
    return apply_commanded_transition(state, cw)


@pytest.mark.parametrize("start", [s for s in DriveState if s is not DriveState.UNKNOWN])
@pytest.mark.parametrize("last_cw", [0x00, 0x80, 0x0F])
def test_walk_from_every_state_reaches_operation_enabled(start, last_cw):
    state, prev = start, last_cw
    seq = []
    for _ in range(8):
        if state is DriveState.OPERATION_ENABLED:
            break
        cw = next_controlword(state, DriveState.OPERATION_ENABLED, prev)
        seq.append(cw)
        state, prev = _model_step(state, cw, prev), cw
    assert state is DriveState.OPERATION_ENABLED, (start, seq)
    assert next_controlword(state) == 0x0F


def test_exact_walks():
    def walk(start, last=0):
        state, prev, seq = start, last, []
        while state is not DriveState.OPERATION_ENABLED:
            cw = next_controlword(state, DriveState.OPERATION_ENABLED, prev)
            seq.append(cw)
            state, prev = _model_step(state, cw, prev), cw
        return seq

    assert walk(DriveState.SWITCH_ON_DISABLED) == [0x06, 0x07, 0x0F]
    assert walk(DriveState.READY_TO_SWITCH_ON) == [0x07, 0x0F]
    assert walk(DriveState.SWITCHED_ON) == [0x0F]
    assert walk(DriveState.QUICK_STOP_ACTIVE) == [0x00, 0x06, 0x07, 0x0F]
    assert walk(DriveState.FAULT, last=0x00) == [0x80, 0x06, 0x07, 0x0F]
    assert walk(DriveState.FAULT, last=0x80) == [0x00, 0x80, 0x06, 0x07, 0x0F]
    assert walk(DriveState.FAULT_REACTION_ACTIVE) == [0x00, 0x80, 0x06, 0x07, 0x0F]


def test_fault_reset_needs_rising_edge():
    assert next_controlword(DriveState.FAULT, last_controlword=0x00) == 0x80
    assert next_controlword(DriveState.FAULT, last_controlword=0x80) == 0x00
    assert next_controlword(DriveState.FAULT, last_controlword=0x8F) == 0x00
    # A fault that does not clear keeps alternating 0x00 / 0x80, each 0x80 a fresh edge.
    state, prev, seq = DriveState.FAULT, 0x80, []
    for _ in range(6):
        cw = next_controlword(state, DriveState.OPERATION_ENABLED, prev)
        seq.append(cw)
        state, prev = _model_step(state, cw, prev, fault_cleared=False), cw
    assert seq == [0x00, 0x80] * 3


def test_walk_to_other_targets():
    assert next_controlword(DriveState.OPERATION_ENABLED, DriveState.SWITCH_ON_DISABLED) == 0x00
    assert next_controlword(DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE) == 0x02
    assert next_controlword(DriveState.OPERATION_ENABLED, DriveState.SWITCHED_ON) == 0x07
    assert next_controlword(DriveState.SWITCH_ON_DISABLED, DriveState.SWITCH_ON_DISABLED) == 0x00
    assert next_controlword(DriveState.SWITCH_ON_DISABLED, DriveState.QUICK_STOP_ACTIVE) == 0x06
    with pytest.raises(ValueError):
        next_controlword(DriveState.SWITCH_ON_DISABLED, DriveState.FAULT_REACTION_ACTIVE)


def test_counts_rad_round_trip_and_clip():
    cpr = np.array([10000.0, -5000.0, 2**20 / (2 * np.pi)])
    off = np.array([100.0, 0.0, -7.0])
    rad = np.array([0.5, -1.25, 3.0])
    counts = rad_to_counts(rad, cpr, off)
    assert counts.tolist() == [5100, 6250, round(3.0 * 2**20 / (2 * np.pi) - 7.0)]
    back = counts_to_rad(counts, cpr, off)
    assert np.allclose(back, rad, atol=1.0 / np.abs(cpr))
    out = np.zeros(3, dtype=np.int64)
    rad_to_counts(np.array([1e9, -1e9, 0.0]), cpr, off, out=out)
    assert out.tolist() == [2**31 - 1, 2**31 - 1, -7]
    buf = np.zeros(3)
    assert counts_to_rad(counts, cpr, off, out=buf) is buf
