"""EtherCAT (CoE) CiA 402 CSP master for one robot's axes on one segment, through pysoem, behind ServoGroup.

Mirrors `CanopenServoGroup`: same constructor shape, same feedback fields, same methods and error style,
so the daemon switches transports by configuration alone. The CiA 402 logic (state decode, controlword
walk, count scaling) is shared from `weldctl.drivers.cia402`.

pysoem facts relied on (pysoem 1.1.13, src/pysoem/pysoem.pyx and its docstrings):
- `Master.open(ifname)` raises ConnectionError when the NIC is missing or raw sockets are not allowed;
  `config_init()` returns the number of slaves (-1 none) and fills `Master.slaves` (CdefSlave, `.man` =
  vendor id, `.id` = product code, `.name` from the SII); `config_map()` calls each slave's
  `config_func(slave_index)` (0-based) in the PREOP -> SAFEOP transition, re-raises an exception raised
  there, then (automatic state change) requests SAFEOP; `config_dc()` returns whether DC slaves exist.
- `CdefSlave.sdo_write(index, subindex, data: bytes)` raises SdoError (`.abort_code`, `.desc`),
  MailboxError, PacketError or WkcError; `dc_sync(act, sync0_cycle_time_ns, sync0_shift_time_ns=0)`.
- `Master.state` / `CdefSlave.state` hold the state read by `read_state()` / `state_check()`, or a
  request sent by `write_state()`; OR STATE_ACK (0x10) into a request acknowledges STATE_ERROR (0x10).
  `state_check(expected, timeout_us)` blocks; `al_status` is the AL status code; `is_lost`,
  `recover(timeout)` (>0 ok) and `reconfig(timeout)` serve slave recovery.
- `send_processdata()` is non-blocking; `receive_processdata(timeout_us)` returns the working counter
  (SOEM's EC_NOFRAME = -1 when nothing came back); `expected_wkc` = 2 * outputsWKC + inputsWKC.
- `CdefSlave.output = bytes` memcpy's into the IO map without a length check (so the size is checked
  once at open); `.input` returns a copy of the slave's input bytes.
DC is set up before the SAFEOP request: `config_dc()` after `config_init()` and `dc_sync()` in the
PREOP -> SAFEOP hook, as drives refuse SAFEOP/OP with AL status 0x0030 otherwise (SOEM issues #142, #520).
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable, Sequence

import numpy as np

from weldctl.drivers.base import AxisCommand, AxisFeedback
from weldctl.drivers.cia402 import (
    CW_DISABLE_VOLTAGE,
    CW_QUICK_STOP,
    MODE_CSP,
    decode_state,
    rad_to_counts,
)
from weldctl.drivers.cia402_group import Cia402Group
from weldctl.errors import ConfigError, DriverError

# Application-layer states (ETG.1000.6 AL control/status; the values pysoem exports).
NONE_STATE = 0x00
INIT_STATE = 0x01
PREOP_STATE = 0x02
BOOT_STATE = 0x03
SAFEOP_STATE = 0x04
OP_STATE = 0x08
STATE_ACK = 0x10
STATE_ERROR = 0x10
AL_STATE_MASK = 0x0F  # the application-layer state in a slave's state byte; STATE_ERROR sits above it
EC_NOFRAME = -1

_STATE_NAMES = {NONE_STATE: "NONE", INIT_STATE: "INIT", PREOP_STATE: "PREOP", BOOT_STATE: "BOOT",
                SAFEOP_STATE: "SAFEOP", OP_STATE: "OP"}
# AL status codes met in servo commissioning (ETG.1000.6 table 11; texts as SOEM's ec_ALstatuscode2string).
AL_STATUS_TEXT = {0x0000: "No error", 0x0001: "Unspecified error", 0x0011: "Invalid requested state change",
                  0x0012: "Unknown requested state", 0x0016: "Invalid mailbox configuration",
                  0x001A: "Synchronization error", 0x001B: "Sync manager watchdog",
                  0x001D: "Invalid output configuration", 0x001E: "Invalid input configuration",
                  0x002C: "Fatal sync error", 0x002D: "No sync error", 0x0030: "Invalid DC SYNC configuration",
                  0x0032: "PLL error", 0x0035: "DC invalid sync cycle time", 0x0036: "DC invalid sync0 cycle time"}
# CANopen NMT byte with the same meaning as the AL state, so `AxisFeedback.nmt_state` reads alike on both
# transports: OP = operational (PDOs flow), SAFEOP/PREOP = pre-operational, the rest = stopped.
_NMT_OF_AL = {OP_STATE: 0x05, SAFEOP_STATE: 0x7F, PREOP_STATE: 0x7F}
_NMT_STOPPED = 0x04

# Lean CSP process image per slave, the same objects as the CAN RPDO1/TPDO1 (docs/PROTOCOLS.md section 2.3);
# CoE process data are little-endian.
RXPDO_INDEX = 0x1600
TXPDO_INDEX = 0x1A00
RXPDO_ENTRIES = (0x60400010, 0x607A0020)  # controlword U16, target position I32
TXPDO_ENTRIES = (0x60410010, 0x60640020)  # statusword U16, position actual value I32
_RXPDO_FMT = struct.Struct("<Hi")
_TXPDO_FMT = struct.Struct("<Hi")
WKC_FAULT_CYCLES = 3  # this many bad working counters in a row latch a communication fault
_AGE_MAX = np.iinfo(np.uint32).max


def describe_al_state(state: int) -> str:
    """'SAFEOP', 'SAFEOP+ERROR', ... for a state byte as pysoem reports it. Pure."""
    name = _STATE_NAMES.get(state & AL_STATE_MASK, f"0x{state & AL_STATE_MASK:02X}")
    return name + ("+ERROR" if state & STATE_ERROR else "")


def al_status_text(code: int) -> str:
    """'0x001B Sync manager watchdog' for an AL status code. Pure."""
    return f"0x{code:04X} {AL_STATUS_TEXT.get(code, 'unknown AL status code')}"


def csp_setup_sdos(period_s: float) -> list[tuple[int, int, bytes]]:
    """The CoE SDO writes of one slave in PREOP, in order: PDO mapping and SM2/SM3 assignment (counts cleared
    first, as entries change only while sub 0 is 0), CSP mode, interpolation period, stop options. Pure."""
    period_ms = period_s * 1e3
    if abs(period_ms - round(period_ms)) > 1e-9 or not 1 <= round(period_ms) <= 255:
        raise ConfigError(f"ethercat: period {period_s} s is not a whole number of ms in 1..255 (0x60C2 = (ms, -3))")
    u8, u16, u32 = (lambda v: struct.pack("<B", v)), (lambda v: struct.pack("<H", v)), (lambda v: struct.pack("<I", v))
    sdos = [(0x1C12, 0, u8(0)), (0x1C13, 0, u8(0))]
    for pdo, entries in ((RXPDO_INDEX, RXPDO_ENTRIES), (TXPDO_INDEX, TXPDO_ENTRIES)):
        sdos.append((pdo, 0, u8(0)))
        sdos.extend((pdo, s, u32(e)) for s, e in enumerate(entries, start=1))
        sdos.append((pdo, 0, u8(len(entries))))
    sdos += [(0x1C12, 1, u16(RXPDO_INDEX)), (0x1C12, 0, u8(1)), (0x1C13, 1, u16(TXPDO_INDEX)), (0x1C13, 0, u8(1)),
             (0x6060, 0, struct.pack("<b", MODE_CSP)),
             (0x60C2, 1, u8(round(period_ms))), (0x60C2, 2, struct.pack("<b", -3)),
             (0x6007, 0, struct.pack("<h", 3)),  # abort connection (leaving OP): quick stop
             (0x605A, 0, struct.pack("<h", 2))]  # quick stop ramp, then switch on disabled
    return sdos


class EthercatServoGroup(Cia402Group):
    """CSP master for one robot's CiA 402 drives on one EtherCAT segment (NIC `ifname`) via pysoem.

    `node_ids` are the slaves' 1-based positions on the segment; `counts_per_rad` (n,) and
    `offset_counts` (n,) scale joint rad to encoder counts. `expected_vendor` / `expected_product` (one
    int for all, or one per slave, None = not checked) are compared with the SII identity at open.
    `master` injects a pysoem-like master (tests: `weldctl.sim.ethercat_fake.FakeMaster`); otherwise
    `open()` imports pysoem and opens the NIC, which needs CAP_NET_RAW. `clock`/`sleep` pace setup loops.
    """

    def __init__(self, ifname: str, node_ids: Sequence[int], counts_per_rad, period_s: float = 0.005,
                 expected_vendor: int | Sequence[int] | None = None,
                 expected_product: int | Sequence[int] | None = None, master=None, offset_counts=None,
                 axis_names: Sequence[str] | None = None, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep, state_timeout_s: float = 2.0,
                 rx_timeout_us: int = 1000, sync0_shift_ns: int = 0, require_dc: bool = True,
                 wkc_fault_cycles: int = WKC_FAULT_CYCLES):
        self.channel = str(ifname)
        self.interface = "pysoem"
        self.node_ids = tuple(int(n) for n in node_ids)
        n = len(self.node_ids)
        if n == 0 or len(set(self.node_ids)) != n or not all(1 <= p <= 65535 for p in self.node_ids):
            raise ConfigError(f"ethercat {self.channel}: slave positions {self.node_ids} must be distinct, from 1")
        self.counts_per_rad = np.asarray(counts_per_rad, dtype=np.float64).reshape(n)
        if not np.all(np.abs(self.counts_per_rad) > 0):
            raise ConfigError(f"ethercat {self.channel}: counts_per_rad {self.counts_per_rad} must be non-zero")
        self.offset_counts = (np.zeros(n) if offset_counts is None
                              else np.asarray(offset_counts, dtype=np.float64).reshape(n))
        self.axis_names = (tuple(axis_names) if axis_names is not None
                           else tuple(f"slave{p}" for p in self.node_ids))
        self.period_s = float(period_s)
        self._sdos = csp_setup_sdos(self.period_s)
        self.expected_vendor = self._per_slave(expected_vendor, "expected_vendor")
        self.expected_product = self._per_slave(expected_product, "expected_product")
        self.clock, self.sleep = clock, sleep
        self.state_timeout_s = float(state_timeout_s)
        self.rx_timeout_us = int(rx_timeout_us)
        self.sync0_shift_ns = int(sync0_shift_ns)
        self.require_dc = require_dc
        self.wkc_fault_cycles = int(wkc_fault_cycles)

        self._master = master
        self._own_master = master is None
        self._nic_open = False
        self._slaves: list = []
        self._opened = False
        self._enabled = False
        self._closed = False
        self._quick_stop = False
        self._outstanding = False
        self.expected_wkc = 0
        self.last_wkc = 0
        self.fb = AxisFeedback.empty(n)
        self.al_state = np.zeros(n, dtype=np.uint8)  # last AL state byte per slave (with the error bit)
        self.al_status = np.zeros(n, dtype=np.uint16)
        self.comm_fault: str | None = None  # latched first cause, cleared by recover()
        self._wkc_streak = 0
        self._last_good_t = -np.inf
        self._pos_counts = np.zeros(n, dtype=np.int64)
        self._cmd_counts = np.zeros(n, dtype=np.int64)
        self._last_cw = np.zeros(n, dtype=np.uint16)
        self._out_bufs = [bytearray(_RXPDO_FMT.size) for _ in range(n)]
        self.counters = {"cycles": 0, "wkc_errors": 0, "no_frame": 0, "rx_malformed": 0, "tx_errors": 0,
                         "state_errors": 0, "recoveries": 0}

    def _per_slave(self, value, name: str) -> tuple[int | None, ...]:
        n = len(self.node_ids)
        if value is None or isinstance(value, int):
            return (value,) * n
        values = tuple(None if v is None else int(v) for v in value)
        if len(values) != n:
            raise ConfigError(f"ethercat {self.channel}: {name} has {len(values)} entries for {n} slaves")
        return values

    def _who(self, i: int) -> str:
        return f"slave {self.node_ids[i]} ({self.axis_names[i]})"

    # ------------------------------------------------------------------ setup
    def open(self) -> None:
        """Open the NIC, scan, check identities, configure CSP by SDO, map, DC, SAFEOP -> OP. Blocks; not RT-safe.

        Raises DriverError naming the NIC, the slave and (for state timeouts) the state it is stuck in.
        After open() read() works and the drives are in OP with controlword 0x00 and targets at the actual
        positions; write() is refused until enable().
        """
        if self._opened:
            return
        if self._closed:
            raise DriverError(f"ethercat {self.channel}: servo group already closed")
        if self._master is None:
            try:
                import pysoem
            except ImportError as e:
                raise DriverError(f"ethercat {self.channel}: pysoem is not installed "
                                  "(pip install '.[ethercat]')") from e
            self._master = pysoem.Master()
        try:
            self._master.open(self.channel)
        except (ConnectionError, OSError) as e:
            raise DriverError(f"ethercat {self.channel}: cannot open NIC: {e} "
                              "(raw sockets need CAP_NET_RAW or root)") from e
        self._nic_open = True
        try:
            self._configure()
        except DriverError:
            self._release_master()
            raise
        except Exception as e:  # noqa: BLE001 - any pysoem failure during setup becomes a DriverError
            self._release_master()
            raise DriverError(f"ethercat {self.channel}: setup failed: {_describe_exc(e)}") from e
        self._opened = True
        self.sync()
        self.read()

    def _configure(self) -> None:
        m = self._master
        found = m.config_init()
        if found is None or found <= 0:
            raise DriverError(f"ethercat {self.channel}: no slaves found on the segment")
        slaves = list(m.slaves)
        missing = [p for p in self.node_ids if p > len(slaves)]
        if missing:
            raise DriverError(f"ethercat {self.channel}: {len(slaves)} slaves found, configured slave "
                              f"position(s) {missing} absent")
        self._slaves = [slaves[p - 1] for p in self.node_ids]
        self._check_identity()
        has_dc = bool(m.config_dc())
        if self.require_dc and not has_dc:
            raise DriverError(f"ethercat {self.channel}: no slave supports distributed clocks; CSP needs SYNC0")
        for i, s in enumerate(self._slaves):
            s.config_func = self._make_config_func(i)
            if hasattr(s, "add_emergency_callback"):
                s.add_emergency_callback(self._make_emcy_callback(i))
        try:
            m.config_map()
        except DriverError:
            raise
        except Exception as e:  # noqa: BLE001 - ConfigMapError and friends, described below
            raise DriverError(f"ethercat {self.channel}: config_map failed: {_describe_exc(e)}") from e
        for i, s in enumerate(self._slaves):
            n_out, n_in = len(s.output), len(s.input)
            if n_out != _RXPDO_FMT.size or n_in != _TXPDO_FMT.size:
                raise DriverError(
                    f"ethercat {self.channel}: {self._who(i)} maps {n_out} output / {n_in} input bytes, expected "
                    f"{_RXPDO_FMT.size} / {_TXPDO_FMT.size} (0x6040+0x607A / 0x6041+0x6064)")
        self.expected_wkc = int(m.expected_wkc)
        self._wait_state(SAFEOP_STATE, exchange=False)
        self._exchange_setup()  # SAFEOP: inputs valid, outputs ignored; learn the actual positions
        for i in range(len(self._slaves)):
            self._stage(i, CW_DISABLE_VOLTAGE, int(self._pos_counts[i]))
        m.state = OP_STATE
        m.write_state()
        self._wait_state(OP_STATE, exchange=True)

    def _check_identity(self) -> None:
        bad = []
        for i, s in enumerate(self._slaves):
            ev, ep = self.expected_vendor[i], self.expected_product[i]
            man, pid = int(s.man), int(s.id)
            if (ev is not None and man != ev) or (ep is not None and pid != ep):
                want = " ".join(f"{k} 0x{v:08X}" for k, v in (("vendor", ev), ("product", ep)) if v is not None)
                bad.append(f"{self._who(i)} {getattr(s, 'name', '')!r} is vendor 0x{man:08X} product "
                           f"0x{pid:08X}, config expects {want}")
        if bad:
            raise DriverError(f"ethercat {self.channel}: wrong device: " + "; ".join(bad))

    def _make_config_func(self, i: int) -> Callable[[int], None]:
        def config_func(slave_index: int) -> None:
            # pysoem passes the 0-based slave position; the hook runs in PREOP -> SAFEOP (also on reconfig).
            s = self._slaves[i]
            where = ""
            try:
                for index, sub, data in self._sdos:
                    where = f"SDO write 0x{index:04X}:{sub:02X}"
                    s.sdo_write(index, sub, data)
                where = "dc_sync"
                s.dc_sync(True, round(self.period_s * 1e9), self.sync0_shift_ns)
            except Exception as e:  # noqa: BLE001 - SdoError/MailboxError/WkcError: name slave and object
                raise DriverError(f"ethercat {self.channel}: {self._who(i)}: {where} failed: "
                                  f"{_describe_exc(e)}") from e

        return config_func

    def _make_emcy_callback(self, i: int) -> Callable[[object], None]:
        def on_emcy(emcy) -> None:
            self.fb.last_emcy[i] = int(getattr(emcy, "error_code", 0)) & 0xFFFF
            self.fb.emcy_count[i] += 1

        return on_emcy

    def _wait_state(self, target: int, exchange: bool) -> None:
        """Wait for every slave to report `target`, exchanging process data if asked (SM watchdogs want it)."""
        m = self._master
        deadline = self.clock() + self.state_timeout_s
        next_t = self.clock()
        while True:
            if exchange:
                self._exchange_setup()
            left_us = max(0, int((deadline - self.clock()) * 1e6))
            if m.state_check(target, min(50_000, left_us)) == target:
                m.read_state()
                if all(int(s.state) == target for s in self._slaves):
                    self._refresh_states()
                    return
            if self.clock() > deadline:
                m.read_state()
                self._refresh_states()
                stuck = [f"{self._who(i)} stuck in {describe_al_state(int(s.state))} "
                         f"(AL status {al_status_text(int(s.al_status))})"
                         for i, s in enumerate(self._slaves) if int(s.state) != target]
                raise DriverError(f"ethercat {self.channel}: {describe_al_state(target)} not reached within "
                                  f"{self.state_timeout_s:g} s: " + "; ".join(stuck or ["state check timed out"]))
            next_t += self.period_s
            self.sleep(max(0.0, next_t - self.clock()))

    def _exchange_setup(self) -> None:
        """One send/receive outside the RT cycle; inputs are taken whenever some slave answered (SAFEOP too)."""
        m = self._master
        for i, s in enumerate(self._slaves):
            s.output = bytes(self._out_bufs[i])
        m.send_processdata()
        wkc = m.receive_processdata(max(self.rx_timeout_us, 2000))
        if wkc is not None and wkc > 0:
            self._decode_inputs(self.clock())

    def _refresh_states(self) -> None:
        for i, s in enumerate(self._slaves):
            st = int(s.state)
            self.al_state[i] = st
            self.al_status[i] = int(getattr(s, "al_status", 0))
            self.fb.nmt_state[i] = _NMT_OF_AL.get(st & AL_STATE_MASK, _NMT_STOPPED)

    def _release_master(self) -> None:
        if self._nic_open and self._own_master:
            try:
                self._master.close()
            except Exception:  # noqa: BLE001 - best effort on the way out
                self.counters["tx_errors"] += 1
        self._nic_open = False

    # enable, enable_step, disable_step, fault_reset, stuck_description: drivers/cia402_group.py
    LABEL = "ethercat"
    NO_FEEDBACK = "no valid inputs"

    def _check_enable_allowed(self) -> None:
        if self.comm_fault is not None:
            raise DriverError(f"ethercat {self.channel}: enable refused, communication fault latched: "
                              f"{self.comm_fault}; call recover() first")

    # ------------------------------------------------------------------ cycle
    def read(self) -> AxisFeedback:
        """Collect the frame sent by the last sync(), check its working counter, return the (reused) feedback.

        RT-safe: the frame went out one cycle earlier, so `receive_processdata` finds it at once (it waits
        at most `rx_timeout_us`). A working counter other than `expected_wkc` holds the last inputs and is
        counted; `wkc_fault_cycles` in a row latch `comm_fault` and flag `fault` on every axis.
        """
        m = self._master
        if not self._outstanding or m is None:
            return self.fb
        self._outstanding = False
        now = self.clock()
        try:
            wkc = m.receive_processdata(self.rx_timeout_us)
        except Exception:  # noqa: BLE001 - a transport failure must not escape the cycle; counted
            wkc = EC_NOFRAME
        self.last_wkc = wkc
        if wkc == self.expected_wkc:
            self._wkc_streak = 0
            self._decode_inputs(now)
        else:
            self.counters["no_frame" if wkc == EC_NOFRAME else "wkc_errors"] += 1
            self._wkc_streak += 1
            if self._wkc_streak >= self.wkc_fault_cycles:
                self._latch(f"working counter {wkc} instead of {self.expected_wkc} for "
                            f"{self._wkc_streak} cycles in a row")
        self.fb.heartbeat_age_s.fill(now - self._last_good_t)
        if self.comm_fault is not None:
            self.fb.fault.fill(True)
        return self.fb

    def _decode_inputs(self, now: float) -> None:
        fb = self.fb
        for i, s in enumerate(self._slaves):
            data = s.input
            if len(data) != _TXPDO_FMT.size:
                self.counters["rx_malformed"] += 1
                continue
            sw, pos = _TXPDO_FMT.unpack(data)
            fb.statusword[i] = sw
            fb.state[i] = decode_state(sw)
            fb.fault[i] = bool(sw & 0x08) or self.comm_fault is not None
            self._pos_counts[i] = pos
            fb.pos_fb_rad[i] = (pos - self.offset_counts[i]) / self.counts_per_rad[i]
            fb.age_cycles[i] = 0
        self._last_good_t = now

    def _latch(self, cause: str) -> None:
        if self.comm_fault is None:
            self.comm_fault = cause  # first cause wins

    def write(self, cmd: AxisCommand) -> None:
        """Stage position targets (rad -> counts) and controlwords for the next sync(). RT-safe.

        Refused (DriverError) before enable(). After quick_stop() every controlword is forced to 0x02.
        """
        if not self._enabled:
            raise DriverError(f"ethercat {self.channel}: write refused, servo group not enabled")
        rad_to_counts(cmd.pos_cmd_rad, self.counts_per_rad, self.offset_counts, out=self._cmd_counts)
        for i in range(len(self.node_ids)):
            cw = CW_QUICK_STOP if self._quick_stop else int(cmd.controlword[i])
            self._stage(i, cw, int(self._cmd_counts[i]))

    def _stage(self, i: int, controlword: int, target_counts: int) -> None:
        _RXPDO_FMT.pack_into(self._out_bufs[i], 0, controlword & 0xFFFF, target_counts)
        self._last_cw[i] = controlword

    def send_pdos(self) -> None:
        """Nothing: the outputs travel in sync()'s one process-data frame, which every slave latches on its
        distributed clock. RT-safe."""

    def sync(self) -> None:
        """Copy every staged output into the process image and send the one frame of the cycle. RT-safe.

        Non-blocking (`send_processdata`); the answer is collected by the next read(). A failing send is
        counted in counters['tx_errors'], not raised: the working counter reports the consequence.
        """
        m = self._master
        if m is None or not self._nic_open or not self._slaves:
            return
        try:
            for i, s in enumerate(self._slaves):
                s.output = bytes(self._out_bufs[i])  # pysoem's setter takes bytes, not bytearray
            m.send_processdata()
            self._outstanding = True
        except Exception:  # noqa: BLE001 - counted, see docstring
            self.counters["tx_errors"] += 1
        age = self.fb.age_cycles
        np.add(age, 1, out=age, where=age < _AGE_MAX)
        self.counters["cycles"] += 1

    def quick_stop(self) -> None:
        """Force controlword 0x02 (quick stop) on every axis from the next sync() on. RT-safe.

        Lasts until enable(); the targets staged last stay in the process image.
        """
        self._quick_stop = True
        for i, buf in enumerate(self._out_bufs):
            _, target = _RXPDO_FMT.unpack_from(buf, 0)
            self._stage(i, CW_QUICK_STOP, target)

    # ------------------------------------------------------------------ state check and recovery (not RT)
    def check_state(self) -> list[str]:
        """Read every slave's AL state and drain EMCYs from the mailboxes. Not RT-safe (blocking reads).

        Call from a housekeeping task outside the cycle, e.g. every 100 ms. Returns one line per slave not
        in OP (naming slave, state and AL status) and latches a communication fault if there is any.
        """
        self._require_open()
        m = self._master
        m.read_state()
        self._refresh_states()
        problems = [f"{self._who(i)} dropped out of OP: {describe_al_state(int(self.al_state[i]))} "
                    f"(AL status {al_status_text(int(self.al_status[i]))})"
                    for i in range(len(self._slaves)) if int(self.al_state[i]) != OP_STATE]
        for s in self._slaves:
            if not hasattr(s, "mbx_receive"):
                continue
            for _ in range(8):
                try:
                    if s.mbx_receive() <= 0:
                        break
                except Exception:  # noqa: BLE001 - a mailbox hiccup is not a state problem; counted
                    self.counters["rx_malformed"] += 1
                    break
        if problems:
            self.counters["state_errors"] += 1
            self._latch("; ".join(problems))
            self.fb.fault.fill(True)
        return problems

    def recover(self, timeout_s: float = 2.0) -> None:
        """Bring every slave back to OP and clear the latched communication fault. Blocks; not RT-safe.

        Per slave, as SOEM's ecatcheck does: SAFEOP+ERROR is acknowledged, SAFEOP is requested to OP,
        a lower state is reconfigured (config_func runs again), a lost slave is recovered. Process data keep
        flowing with quick stop (0x02) on every axis meanwhile; afterwards the drives need enable() again.
        Raises DriverError naming the slaves still not in OP.
        """
        self._require_open()
        m = self._master
        self._enabled = False
        self.quick_stop()
        deadline = self.clock() + timeout_s
        next_t = self.clock()
        while True:
            m.read_state()
            all_op = True
            for s in self._slaves:
                st = int(s.state)
                if st == OP_STATE:
                    continue
                all_op = False
                if getattr(s, "is_lost", False) or st == NONE_STATE:
                    s.is_lost = not s.recover(500) > 0
                elif st == SAFEOP_STATE | STATE_ERROR:
                    s.state = SAFEOP_STATE | STATE_ACK
                    s.write_state()
                elif st == SAFEOP_STATE:
                    s.state = OP_STATE
                    s.write_state()
                else:
                    s.reconfig(500)
            self._refresh_states()
            if all_op:
                break
            self._exchange_setup()
            if self.clock() > deadline:
                stuck = [f"{self._who(i)} stuck in {describe_al_state(int(s.state))} "
                         f"(AL status {al_status_text(int(s.al_status))})"
                         for i, s in enumerate(self._slaves) if int(s.state) != OP_STATE]
                raise DriverError(f"ethercat {self.channel}: recovery timed out after {timeout_s:g} s: "
                                  + "; ".join(stuck))
            next_t += self.period_s
            self.sleep(max(0.0, next_t - self.clock()))
        self.comm_fault = None
        self._wkc_streak = 0
        self.counters["recoveries"] += 1
        self.sync()
        self.read()

    def fileno(self) -> int:
        """-1: an EtherCAT master (pysoem) exposes no descriptor to select() on; its process data exchange is
        one blocking send/receive in sync(). Same interface as the CANopen group's."""
        return -1

    def close(self) -> None:
        """Request INIT on every slave (leaving OP makes the drives apply 0x6007, quick stop) and close the NIC
        if this group opened it. Idempotent; not RT-safe."""
        if self._closed:
            return
        self._closed = True
        self._enabled = False
        m = self._master
        if m is not None and self._nic_open:
            try:
                m.state = INIT_STATE
                m.write_state()
            except Exception:  # noqa: BLE001 - best effort on the way out
                self.counters["tx_errors"] += 1
        self._release_master()
        self._outstanding = False
        self._opened = False


def _describe_exc(e: BaseException) -> str:
    """A pysoem exception in words: SDO abort code and text, mailbox error, working counter, or str(e)."""
    if hasattr(e, "abort_code"):
        return f"SDO abort 0x{int(e.abort_code):08X} ({getattr(e, 'desc', '')})"
    if hasattr(e, "error_list"):
        return "; ".join(_describe_exc(x) for x in e.error_list) or type(e).__name__
    if hasattr(e, "wkc") and not str(e):
        return f"no answer (working counter {e.wkc})"
    if hasattr(e, "error_code") and hasattr(e, "desc"):
        return f"mailbox error {e.error_code} ({e.desc})"
    return f"{type(e).__name__}: {e}"
