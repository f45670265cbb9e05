"""A CANopen CiA 402 servo drive in cyclic synchronous torque mode (CST), on canopen.

The bench is the CANopen master. It takes from the bench file only the node ID and bitrate
(``[can]``), the drive's EDS or DCF, the counts per metre (``[cia402]``), the rated current
and the limits (``[drive]``, ``[limits]``); everything else is configured over SDO, so a drive
fresh from its box works. Start-up (:meth:`Cia402Drive.open`):

1. reset communication (NMT 0x82) and wait for the boot-up message;
2. check the identity (1018 against the EDS's ``[DeviceInfo]``) and that 6502 offers CST;
3. in PRE-OPERATIONAL, map RPDO1 = 6040, 6071 and TPDO1 = 6041, 6064, 6078 (TPDO2 = 606C,
   6077, 6061, those the EDS has), all synchronous (transmission type 1); other PDOs off;
4. 6060 = 10 (read back in 6061: canopen's ``op_mode`` setter only logs a failure), the
   limits 6072/6073/6075/6076, heartbeats both ways (1017; 1016 for the bench's), the abort
   connection option 6007, the cycle 60C2 and 1006, the SYNC counter 1019;
5. OPERATIONAL, then the controlword 0x06 -> 0x07 (``open``) and 0x0F (``enable``), each
   state confirmed from the statusword within ``state_timeout`` (canopen's
   ``State402.TRANSITIONTABLE`` and ``SW_MASK``).

A step that fails raises :class:`StartupError`: one line naming the step and the object.

Each period the loop's ``read`` sends SYNC (with a counter) and waits for TPDO1 until
``dt - spin_s`` after it (when the loop spins for its next tick); ``command`` sends RPDO1
(controlword and target torque, per mille of the rated torque). A TPDO that comes after that
deadline is not thrown away: the next ``read`` takes it, at the time of the SYNC it answers
(the loop predicts across its lag), and counts it as late; only a real absence for
``[can] status_timeout`` stops the run. The SYNC -> TPDO latencies count every TPDO, late ones
included. canopen's ``BaseNode402`` is
not used: its controlword setter does not transmit a synchronous RPDO, and SDO must never run
in the notifier's callbacks.

Supervision: the bench produces a heartbeat (its own thread; python-can-remote's periodic
task cannot be modified) and consumes the drive's with a timeout; missing TPDOs are counted
and, for ``[can] status_timeout``, stop the run; an EMCY becomes a :class:`Fault` bit and an
event; a drive in FAULT trips the supervisor. Stopping: torque 0, disable operation (0x07),
disable voltage (0x00), PRE-OPERATIONAL, the bench's heartbeat announced off (1016.1 = 0).

Every exchange has a deadline: an SDO is tried once (canopen's ``MAX_RETRIES = 1``; 0 would
retry for ever) within ``sdo_timeout``, each state within ``state_timeout``, and a stop waits
for each TPDO no longer than ``status_timeout``. A drive that answered and then went silent (a
power cut, an emergency stop, a cable pulled) raises :class:`~drivers.base.DriveLostError`
("the drive stopped answering at t = ... s"); its stop then sends torque 0, disable and
PRE-OPERATIONAL once, unconfirmed, and asks nothing more of it.
"""

from __future__ import annotations

import collections
import contextlib
import math
import struct
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NamedTuple

import can
import canopen
from canopen.objectdictionary import ODVariable
from canopen.profiles.p402 import State402
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from drivers import state402
from drivers.base import (
    DRIVES,
    CommandInterface,
    DriveBase,
    DriveConnectionError,
    DriveError,
    DriveHandle,
    DriveKind,
    DriveLostError,
    DriveSetup,
    DriveTimeoutError,
    Fault,
    Measurement,
    TimeSource,
    lost_message,
)
from drivers.can_protocol import (
    NOTIFIER_TIMEOUT,
    CanConfig,
    CanLog,
    arrival,
    bus_gone,
    frame_bits,
    latency_figures,
    open_bus,
    parse_bus_spec,
    send_frame,
    serving,
    shutdown_bus,
    watch_bus,
)
from drivers.cia402_config import Cia402Config, eds_path
from drivers.current_loop import DriveConfig
from drivers.plant import Limits

#: Modes of operation (6060): cyclic synchronous torque.
CST = 10
#: 6007 abort connection option codes.
ABORT_ACTIONS = {"none": 0, "fault": 1, "disable-voltage": 2, "quick-stop": 3}
#: EMCY error code classes (CiA 301 table 21) -> the bench's fault bits.
EMCY_CLASSES = {0x2: Fault.OVERCURRENT, 0x3: Fault.UNDERVOLTAGE, 0x8: Fault.WATCHDOG}
#: The mapping the bench writes: (PDO, objects); optional objects are mapped where they fit.
RPDO_OBJECTS = (0x6040, 0x6071)
TPDO_OBJECTS = (0x6041, 0x6064, 0x6078)
TPDO2_OBJECTS = (0x606C, 0x6077, 0x6061)
#: The largest position 6064 (INTEGER32) holds, in counts.
POSITION_COUNTS_MAX = 2**31 - 1
#: The SDO answer a stop waits for at most (s): a drive that answers does so in milliseconds.
STOP_SDO_TIMEOUT = 0.25
#: Late TPDOs in a row after which a read takes the late answer waiting without waiting for its own.
LATE_STREAK = 3
#: The SYNCs remembered to match a late TPDO with the SYNC it answers.
SYNC_HISTORY = 16
#: struct formats of the CiA 301 data types a PDO may map whole (BOOLEAN, INTEGER8-32, UNSIGNED8-32).
PDO_STRUCT = {0x2: "b", 0x3: "h", 0x4: "i", 0x5: "B", 0x6: "H", 0x7: "I", 0x1: "?"}


def load_eds(path: Path, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of an EDS or DCF, checked for what a CST drive needs.

    Raises
    ------
    ValueError
        One line: the file cannot be read, is not an EDS, or lacks a mandatory object.
    """
    if not path.is_file():
        raise ValueError(f"{path}: no such EDS or DCF file")
    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as exc:  # configparser, int() of a value, a missing section: all bad input
        why = " ".join(str(exc).split())  # (configparser's messages span lines)
        raise ValueError(f"{path}: not a readable EDS or DCF ({type(exc).__name__}: {why})") from None
    missing = [f"{i:04X}" for i in (*RPDO_OBJECTS, *TPDO_OBJECTS, 0x6060, 0x1400, 0x1600, 0x1800, 0x1A00)
               if i not in od]  # fmt: skip
    if missing:
        raise ValueError(f"{path}: no object {', '.join(missing)}: not a CiA 402 drive the bench can map")
    for index in (*RPDO_OBJECTS, *TPDO_OBJECTS):
        obj = od[index]
        if not isinstance(obj, ODVariable) or int(obj.data_type or 0) not in PDO_STRUCT:
            raise ValueError(f"{path}: {index:04X} is not a numeric variable")
    for var in _variables(od):
        # canopen keeps a DefaultValue it cannot read as a number as None (its text in
        # default_raw): the emulator served it, the master wrote mappings from it.
        raw = getattr(var, "default_raw", None)
        if var.data_type in canopen.objectdictionary.INTEGER_TYPES and var.default is None and raw:
            raise ValueError(
                f"{path}: {var.index:04X}.{var.subindex} DefaultValue {raw!r} is not a number of its type"
            )
    return od


def _variables(od: canopen.ObjectDictionary) -> Iterator[ODVariable]:
    """Every variable of ``od``, records' and arrays' sub-entries included."""
    for obj in od.values():
        if isinstance(obj, ODVariable):
            yield obj
        else:
            yield from (sub for sub in obj.values() if isinstance(sub, ODVariable))


class StartupError(DriveError):
    """A start-up step failed; the message names the step and the object."""


class Sync(NamedTuple):
    """A SYNC the bench sent: when, on the wall clock, the monotonic clock and the loop's (s)."""

    wall: float
    monotonic: float
    t: float


class Tpdo(NamedTuple):
    """A TPDO1 received: the SYNC it answers, when it came (monotonic s), its bytes, and its
    number in the order received."""

    sync: Sync
    received: float
    data: bytes
    serial: int


def _state_of(statusword: int) -> str:
    """The CiA 402 state a statusword reports (canopen's ``State402.SW_MASK``)."""
    for name, (mask, value) in State402.SW_MASK.items():
        if statusword & mask == value:
            return name
    return "UNKNOWN"


def time_period_code(dt: float) -> tuple[int, int]:
    """60C2's ``(value, index)`` for a period ``dt`` (s): ``value * 10**index`` s, value <= 255."""
    for index in range(0, -7, -1):  # the coarsest unit that holds it whole
        value = dt / 10.0**index
        if 1 <= round(value) <= 255 and abs(value - round(value)) < 1e-6 * value:
            return round(value), index
    return min(255, round(dt / 1e-3)), -3


def variable(od: canopen.ObjectDictionary, index: int, subindex: int = 0) -> ODVariable:
    """The variable ``index.subindex`` of ``od`` (a record's or array's sub-entry if it is one).

    :raises KeyError: not in ``od``, or not a variable.
    """
    obj = od[index]
    if not isinstance(obj, ODVariable):
        obj = obj[subindex]
    if not isinstance(obj, ODVariable):
        raise KeyError(f"{index:04X}.{subindex} is not a variable")
    return obj


def _packer(od: canopen.ObjectDictionary, indices: tuple[int, ...]) -> struct.Struct:
    return struct.Struct("<" + "".join(PDO_STRUCT[int(variable(od, i).data_type or 0)] for i in indices))


class StampingNetwork(canopen.Network):
    """canopen's network, stamping what it sends (:func:`~drivers.can_protocol.send_frame`) and
    logging it (received frames are logged by a listener)."""

    NOTIFIER_CYCLE = NOTIFIER_TIMEOUT

    def __init__(self, bus: can.BusABC, log: Callable[[can.Message, bool], None] | None = None) -> None:
        super().__init__(bus)
        self._log = log

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        msg = can.Message(is_extended_id=can_id > 0x7FF, arbitration_id=can_id, data=data,
                          is_remote_frame=remote)  # fmt: skip
        bus = self.bus
        if bus is None:
            raise can.CanError("not connected")
        with self.send_lock:
            send_frame(bus, msg)
        if self._log is not None:
            self._log(msg, False)

    def disconnect(self) -> None:
        """canopen's disconnect, for a bus whose far end may be gone (:func:`shutdown_bus`)."""
        for node in self.nodes.values():
            if hasattr(node, "pdo"):
                with contextlib.suppress(Exception):
                    node.pdo.stop()
        if self.notifier is not None:
            self.notifier.stop(self.NOTIFIER_SHUTDOWN_TIMEOUT)
        if self.bus is not None:
            shutdown_bus(self.bus)
        self.bus = None


class Cia402Drive(DriveBase):
    """A CiA 402 drive in CST on a python-can bus, through canopen.

    Parameters
    ----------
    can_config : CanConfig
        Bus, node ID, bitrate and the status timeout (``[can]``).
    config : Cia402Config
        ``[cia402]``.
    drive : DriveConfig
        Rated current and torque, and the current limit (``[drive]``).
    dt : float
        The control period (s): the SYNC period.
    now : TimeSource
        The loop's clock (s).
    eds : Path
        The drive's EDS or DCF.
    log_path : Path or None
        Where to write the CAN log (``.asc``).
    spin_s : float
        The loop's busy-wait before each tick (s): the TPDO deadline is ``dt - spin_s``
        after the SYNC, when the loop must be done with the period.
    """

    name = "cia402"
    interface = CommandInterface.CURRENT

    def __init__(
        self,
        can_config: CanConfig,
        config: Cia402Config,
        drive: DriveConfig,
        dt: float,
        now: TimeSource,
        eds: Path,
        log_path: Path | None = None,
        spin_s: float = 0.0,
    ) -> None:
        super().__init__()
        self.can_config = can_config
        self.config = config
        self.drive_config = drive
        self.dt = dt
        self.node_id = can_config.node_id
        if self.node_id > 127:
            raise StartupError(f"[can] node_id {self.node_id}: a CANopen node ID is 1 to 127")
        if self.node_id == config.bench_node_id:
            raise StartupError(f"[cia402] bench_node_id {config.bench_node_id} is the drive's node ID too")
        try:
            self.od = load_eds(eds, self.node_id)
        except ValueError as exc:
            raise StartupError(f"[cia402] eds: {exc}") from None
        self._now = now
        self._log_path = log_path
        # The TPDO may come until the loop starts spinning for the next tick.
        self._deadline = max(dt - spin_s, 0.25 * dt)
        self._network: StampingNetwork | None = None
        self._node: canopen.RemoteNode | None = None
        self._can_log: CanLog | None = None
        self._tpdo = threading.Event()
        self._status: Tpdo | None = None  # the latest TPDO1
        self._syncs: collections.deque[Sync] = collections.deque(maxlen=SYNC_HISTORY)
        self._cyclic = False  # the loop's periods have begun: a TPDO after the deadline is late
        self._booted = False  # the drive has answered once: silence from now on is a loss
        self._answered_at: float | None = None  # the last answer of any kind (monotonic s)
        self._lost: str | None = None  # why the drive counts as gone (then the stop asks nothing)
        self._mode_display: int | None = None  # 6061, where TPDO2 carries it
        self._mode_at: int | None = None  # its place in TPDO2
        self._extra_objects: tuple[int, ...] = ()
        self._extra_unpack = struct.Struct("<")
        self._rpdo_id = 0
        self._rpdo_pack = _packer(self.od, RPDO_OBJECTS)
        self._tpdo_unpack = _packer(self.od, TPDO_OBJECTS)
        self._sync_counter = 0
        self._sync_counted = False
        self._sync_sent = 0.0
        self._enabled = False
        self._bootup = threading.Event()
        self._heartbeat_at: float | None = None
        self._heartbeat_state = -1
        self._heartbeat_supervised = True
        self._heartbeat_stop = threading.Event()
        self._heartbeat_thread: threading.Thread | None = None
        self._emcy: list[tuple[float, int, int]] = []  # (t, code, register); code 0 = reset
        self._emcy_bits = 0
        self._latest: Measurement | None = None
        self._last_fresh = -math.inf  # the monotonic time of the SYNC the latest sample answers
        self._taken = 0  # the serial of the TPDO1 taken last
        self._late_streak = 0  # TPDO1s in a row that came after their deadline
        self._missed_at_take = 0  # tpdo_missed when the latest sample was taken
        self._unanswered_since: float | None = None  # the first SYNC since the last TPDO1 came
        self._scale_position = 1.0 / config.counts_per_metre
        self._scale_current = drive.rated_current / 1000.0
        self._limit_permille = round(1000.0 * drive.max_current / drive.rated_current)
        self._peak_permille = round(1000.0 * drive.drive_peak_current / drive.rated_current)
        self.latencies: list[float] = []  # SYNC -> TPDO1 (s), every TPDO1 (late ones too)
        self.tpdo_missed = 0  # periods without a new sample by the deadline
        self.tpdo_late = 0  # TPDO1 that came after the deadline of their period (then used)
        self.tpdo_received = 0
        self._sync_wall = 0.0
        self.syncs_sent = 0
        self.events: list[tuple[float, str]] = []
        self.notes: list[str] = []
        self.bus_errors: list[str] = []

    # Start-up ------------------------------------------------------------------------
    def _open(self) -> None:
        try:
            bus = open_bus(self.can_config)
        except can.CanError as exc:
            raise DriveConnectionError(str(exc)) from None
        network = self._network = StampingNetwork(bus, self._log)
        if self._log_path is not None:
            self._can_log = CanLog(self._log_path)
            network.listeners.append(self._can_log)  # type: ignore[arg-type]
        node = self._node = canopen.RemoteNode(self.node_id, self.od)
        node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout
        node.sdo.MAX_RETRIES = 1  # one try (canopen 2.4: 0 retries for ever)
        network.add_node(node)
        node.nmt.add_heartbeat_callback(self._on_heartbeat)
        node.emcy.add_callback(self._on_emcy)
        try:
            network.connect()
            assert network.notifier is not None
            watch_bus(network.notifier)
            self._start_heartbeat()
            self._start_up(node)
        except BaseException:
            self._close()
            raise

    def _start_up(self, node: canopen.RemoteNode) -> None:
        cfg = self.config
        self._bootup.clear()
        node.nmt.send_command(0x82)  # reset communication
        if not self._bootup.wait(cfg.boot_timeout):
            assert self._network is not None
            scanner = self._network.scanner
            scanner.reset()
            scanner.search()  # who is there: an SDO request to every node ID
            time.sleep(min(0.5, cfg.sdo_timeout))
            found = sorted(n for n in scanner.nodes if n not in (self.node_id, cfg.bench_node_id))
            hint = (
                f"; node {', '.join(map(str, found))} answered instead: is [can] node_id right?"
                if found
                else ""
            )
            raise StartupError(
                f"start-up, reset communication: no boot-up from node {self.node_id} "
                f"(COB-ID {0x700 + self.node_id:#x}) within {cfg.boot_timeout:g} s{hint}"
            )
        self._booted = True
        self._check_identity()
        node.nmt.state = "PRE-OPERATIONAL"
        self._map_pdos(node)
        self._configure()
        node.nmt.state = "OPERATIONAL"
        if 0x1017 in self.od:
            self._wait_heartbeat_state(5, "OPERATIONAL")
        else:  # no heartbeat to watch: its TPDOs are the drive's sign of life
            self._heartbeat_at = None
            self._heartbeat_state = -1
            self._heartbeat_supervised = False
        state = self._exchange_state()
        if state in (state402.FAULT, state402.FAULT_REACTION):
            code = self._sdo_read(0x603F, 0, "error code") if 0x603F in self.od else None
            detail = f" (603F = {code:#06x})" if code is not None else ""
            if not cfg.reset_fault:
                raise StartupError(
                    f"start-up: the drive is in FAULT{detail}; a fault is reset only when asked "
                    "for: [cia402] reset_fault = true"
                )
            self.events.append((self._now(), f"fault reset at start-up{detail}"))
            self._cycle(0x00, 0)
            self._walk(0x80, (state402.SWITCH_ON_DISABLED,), "fault reset")
        self._walk(0x06, (state402.READY,), "shutdown")
        self._walk(0x07, (state402.SWITCHED_ON,), "switch on")

    def _sdo_read(self, index: int, subindex: int, what: str) -> int:
        assert self._node is not None
        try:
            sdo = self._node.sdo[index]
            var = sdo[subindex] if subindex or not isinstance(self.od[index], ODVariable) else sdo
            return int(var.raw)
        except SdoAbortedError as exc:
            raise StartupError(f"start-up, {what}: reading {index:04X}.{subindex}: SDO abort {exc}") from None
        except SdoCommunicationError as exc:
            raise self._silent(f"start-up, {what}: reading {index:04X}.{subindex}: {exc}") from None

    def _sdo_write(self, index: int, subindex: int, value: int, what: str) -> None:
        assert self._node is not None
        try:
            sdo = self._node.sdo[index]
            var = sdo[subindex] if subindex or not isinstance(self.od[index], ODVariable) else sdo
            var.raw = value
        except SdoAbortedError as exc:
            raise StartupError(
                f"start-up, {what}: the drive refused {index:04X}.{subindex} = {value}: SDO abort {exc}"
            ) from None
        except SdoCommunicationError as exc:
            raise self._silent(f"start-up, {what}: writing {index:04X}.{subindex}: {exc}") from None
        except (ValueError, struct.error, OverflowError) as exc:
            raise StartupError(f"start-up, {what}: {index:04X}.{subindex} = {value}: {exc}") from None

    def _silent(self, what: str) -> DriveError:
        """The error for a drive that did not answer during ``what``: lost, if it had answered
        before and sent no heartbeat during the wait either (a power cut: a failed run); else a
        start-up step the drive will not do (one line, bad set-up)."""
        beat = self._heartbeat_at
        # (a drive that is there beats while it keeps an SDO waiting: 1017 is shorter than it)
        beating = beat is not None and time.monotonic() - beat < self.config.sdo_timeout
        if self._booted and not beating:
            return self._lose(what)
        return StartupError(what)

    def _answering(self) -> bool:
        """Whether the drive still counts as there (a step of the stop may have found it gone)."""
        return self._lost is None

    def _lose(self, detail: str) -> DriveLostError:
        """The drive counts as gone from now on (the stop asks nothing of it): the error."""
        answered = self._answered_at if self._answered_at is not None else time.monotonic()
        t = self._now() - (time.monotonic() - answered) if self._cyclic else None
        self._lost = lost_message(t, detail)
        return DriveLostError(self._lost)

    def _check_identity(self) -> None:
        info = self.od.device_information
        for sub, name, expected in (
            (1, "vendor-ID", info.vendor_number),
            (2, "product code", info.product_number),
        ):
            actual = self._sdo_read(0x1018, sub, "identity")
            if expected and actual != expected:  # (0 or absent: the EDS does not say)
                raise StartupError(
                    f"start-up, identity: 1018.{sub} {name} is {actual:#010x}, the EDS says "
                    f"{expected:#010x}: another device, or the wrong EDS"
                )
        if 0x6502 in self.od:
            modes = self._sdo_read(0x6502, 0, "supported drive modes")
            if not modes & (1 << (CST - 1)):
                raise StartupError(
                    f"start-up, modes: 6502 supported drive modes {modes:#010x} lacks cyclic "
                    "synchronous torque (bit 9)"
                )
        else:
            self.notes.append("6502 is not in the EDS: CST support assumed")

    def _map_pdos(self, node: canopen.RemoteNode) -> None:
        extra = tuple(i for i in TPDO2_OBJECTS if i in self.od and variable(self.od, i).pdo_mappable)
        if 0x1801 not in self.od or 0x1A01 not in self.od:
            extra = ()
        self._extra_objects = extra
        self._extra_unpack = _packer(self.od, extra)
        self._mode_at = extra.index(0x6061) if 0x6061 in extra else None
        plan = [(node.rpdo[1], RPDO_OBJECTS, "RPDO1"), (node.tpdo[1], TPDO_OBJECTS, "TPDO1")]
        if extra:
            plan.append((node.tpdo[2], extra, "TPDO2"))
        for (pdo, objects, label), predefined in zip(plan, (0x200, 0x180, 0x280), strict=False):
            try:
                with contextlib.suppress(TypeError, KeyError):  # (an EDS without its defaults)
                    pdo.read(from_od=True)  # COB-ID and layout from the EDS, then ours
                if pdo.cob_id is None:  # the predefined connection set
                    pdo.cob_id = predefined + self.node_id
                pdo.clear()
                for index in objects:
                    pdo.add_variable(index)
                pdo.trans_type = 1
                pdo.enabled = True
                pdo.save()
            except SdoAbortedError as exc:
                names = ", ".join(f"{i:04X}" for i in objects)
                raise StartupError(
                    f"start-up, PDO mapping: the drive refused {label} = {names}: SDO abort {exc}"
                ) from None
            except SdoCommunicationError as exc:
                raise self._silent(f"start-up, PDO mapping {label}: {exc}") from None
        used = {0x1400, 0x1800} | ({0x1801} if extra else set())
        for base in (0x1400, 0x1800):
            for index in range(base, base + 0x200):
                if index in self.od and index not in used:
                    cob = variable(self.od, index, 1)
                    if cob.default is not None and not cob.default & 0x80000000:
                        # Off: they would load the bus; a drive that refuses keeps them.
                        self._try_write(index, 1, (cob.default | 0x80000000) & 0xFFFFFFFF, "unused PDO")
        self._rpdo_id = node.rpdo[1].cob_id
        node.tpdo[1].add_callback(self._on_status)
        if extra:
            node.tpdo[2].add_callback(self._on_extra)

    def _configure(self) -> None:
        """Step 4. Mode, limits and heartbeats are required where the EDS has them (a refusal
        stops the start-up); the rated current, torque, period, SYNC counter and abort action are
        best effort (a refusal is noted, the drive keeps its own; currents are scaled by the
        6075 it reads back)."""
        cfg, drive = self.config, self.drive_config
        self._sdo_write(0x6060, 0, CST, "mode")
        deadline = time.monotonic() + cfg.state_timeout
        while (mode := self._sdo_read(0x6061, 0, "mode")) != CST:
            if time.monotonic() > deadline:
                raise StartupError(
                    f"start-up, mode: 6061 shows mode {mode} {cfg.state_timeout:g} s after 6060 = {CST} "
                    "(cyclic synchronous torque): the drive does not take it"
                )
            time.sleep(0.01)
        if 0x6075 in self.od:
            # The unit of 6071/6073/6078 is the drive's 6075, whatever it took: read it back.
            self._try_write(0x6075, 0, round(drive.rated_current * 1000.0), "rated current (mA)")
            rated = self._sdo_read(0x6075, 0, "rated current (mA)") / 1000.0
            if rated <= 0:
                raise StartupError(f"start-up, rated current: 6075 reads {rated * 1e3:g} mA")
            if abs(rated - drive.rated_current) > 1e-3 * drive.rated_current:
                self.notes.append(f"6075 reads {rated:g} A, not [drive] rated_current: scaled by the drive's")
            self._scale_current = rated / 1000.0
            self._limit_permille = round(1000.0 * drive.max_current / rated)
            self._peak_permille = round(1000.0 * drive.drive_peak_current / rated)
        else:
            self.notes.append("6075 (rated current) is not in the EDS: [drive] rated_current assumed")
        if self._peak_permille > 0xFFFF:
            raise StartupError(
                f"start-up, peak current: {drive.drive_peak_current:g} A is beyond 6073's range "
                f"({0xFFFF} per mille of the drive's rated current)"
            )
        consumer = (cfg.bench_node_id << 16) | round(cfg.heartbeat_timeout * 1000.0)
        required = [
            # The drive's peak, above what the bench commands: a saturated command is not its trip.
            (0x6073, 0, self._peak_permille, "max current"),
            (0x6072, 0, self._peak_permille, "max torque"),
            (0x1017, 0, round(cfg.heartbeat_period * 1000.0), "producer heartbeat"),
            (0x1016, 1, consumer, "consumer heartbeat"),
        ]
        for index, sub, value, what in required:
            if index in self.od:
                self._sdo_write(index, sub, value, what)
            else:
                self.notes.append(f"{index:04X} ({what}) is not in the EDS: not written")
        value, exponent = time_period_code(self.dt)
        period_us = round(self.dt * 1e6)
        self._try_write(0x6076, 0, round(drive.rated_torque * 1000.0), "rated torque (mN m)")
        self._try_write(0x6007, 0, ABORT_ACTIONS[cfg.abort_action], "abort connection option")
        self._try_write(0x60C2, 1, value, "interpolation period")
        self._try_write(0x60C2, 2, exponent, "interpolation period")
        # 1019 may change only while 1006 is 0 (CiA 301): the counter first, then the period.
        self._try_write(0x1006, 0, 0, "communication cycle period (us)")
        self._sync_counted = self._try_write(0x1019, 0, 240, "SYNC counter overflow")
        self._try_write(0x1006, 0, period_us, "communication cycle period (us)")
        if 0x1005 in self.od:
            sync_id = self._sdo_read(0x1005, 0, "SYNC COB-ID") & 0x7FF
            assert self._network is not None
            self._network.sync.cob_id = sync_id

    def _try_write(self, index: int, subindex: int, value: int, what: str) -> bool:
        """A best-effort write: ``False``, and a note, if the EDS lacks it or the drive refuses."""
        if index not in self.od:
            if not any(note.startswith(f"{index:04X}") for note in self.notes):
                self.notes.append(f"{index:04X} ({what}) is not in the EDS: not written")
            return False
        try:
            self._sdo_write(index, subindex, value, what)
        except StartupError as exc:
            self.notes.append(f"{index:04X}.{subindex} ({what}) left as the drive has it: {exc}")
            return False
        return True

    def _wait_heartbeat_state(self, state: int, name: str) -> None:
        deadline = time.monotonic() + max(self.config.state_timeout, 2 * self.config.heartbeat_timeout)
        while self._heartbeat_state != state:
            if time.monotonic() > deadline:
                raise StartupError(
                    f"start-up, NMT: node {self.node_id} did not report {name} by heartbeat "
                    f"(1017 = {round(self.config.heartbeat_period * 1000)} ms)"
                )
            time.sleep(0.002)

    def _exchange_state(self) -> str:
        """One SYNC with the last command; the state the statusword reports."""
        self._cycle(0x00 if not self._enabled else 0x0F, 0)
        return _state_of(self._statusword())

    def _statusword(self) -> int:
        status = self._status
        return self._tpdo_unpack.unpack_from(status[2])[0] if status is not None else 0

    def _walk(self, controlword: int, targets: tuple[str, ...], step: str, stopping: bool = False) -> None:
        """Send ``controlword`` each SYNC until the statusword shows one of ``targets``.

        A drive that answers no SYNC for ``status_timeout`` while stopping (``state_timeout``
        while starting) is lost: :class:`~drivers.base.DriveLostError`.
        """
        deadline = time.monotonic() + self.config.state_timeout
        wait = self.can_config.status_timeout if stopping else self.config.state_timeout
        while True:
            got = self._cycle(controlword, 0, wait)
            if not got and (stopping or self._booted):
                raise self._lose(
                    f"{step}: no TPDO1 from node {self.node_id} within {wait * 1e3:.0f} ms of a SYNC"
                )
            state = _state_of(self._statusword())
            if got and state in targets:
                return
            if time.monotonic() > deadline:
                raise StartupError(
                    f"start-up, {step}: controlword {controlword:#06x} did not bring {targets[0]} within "
                    f"{self.config.state_timeout:g} s (statusword {self._statusword():#06x}: {state})"
                )
            time.sleep(self.dt)

    def _cycle(self, controlword: int, torque: int, wait: float | None = None) -> bool:
        """RPDO1, SYNC, and the wait for TPDO1 (up to ``wait``, default ``state_timeout``)."""
        self._send_rpdo(controlword, torque)
        self._sync()
        got = self._tpdo.wait(self.config.state_timeout if wait is None else wait)
        if got and self._status is not None:
            self._take(self._status)  # (a first read that misses its deadline has this one)
        return got

    def _take(self, status: Tpdo) -> None:
        """A TPDO1 as the latest measurement, sampled at the SYNC it answers (CiA 301: a
        synchronous TPDO samples at its SYNC), on the loop's clock."""
        statusword, counts, permille = self._tpdo_unpack.unpack_from(status.data)
        self._last_fresh = status.sync.monotonic
        self._taken = status.serial
        self._missed_at_take = self.tpdo_missed
        age = max(0.0, time.monotonic() - status.sync.monotonic)
        t = status.sync.t
        last = self._latest
        if last is not None and t <= last.t:  # (two answers put on one SYNC: a sender without stamps)
            t = last.t + 1e-6
        self._latest = Measurement(
            t, counts * self._scale_position, permille * self._scale_current, self._faults(statusword), age
        )

    # Each period ------------------------------------------------------------------------
    def _sync(self) -> None:
        assert self._network is not None
        self._tpdo.clear()
        if self._sync_counted:
            self._sync_counter = self._sync_counter % 240 + 1
            data = bytes((self._sync_counter,))
        else:
            data = b""
        self._sync_sent = time.monotonic()
        if self._unanswered_since is None:
            self._unanswered_since = self._sync_sent
        self._sync_wall = time.time()  # (frames carry wall-clock stamps)
        self._syncs.append(Sync(self._sync_wall, self._sync_sent, self._now()))
        try:
            self._network.send_message(self._network.sync.cob_id, data)
        except can.CanError as exc:
            self.bus_errors.append(str(exc))
            raise DriveConnectionError(f"bus error sending SYNC: {exc}") from None
        self.syncs_sent += 1

    def _send_rpdo(self, controlword: int, torque: int) -> None:
        assert self._network is not None
        try:
            self._network.send_message(self._rpdo_id, self._rpdo_pack.pack(controlword, torque))
        except can.CanError as exc:
            self.bus_errors.append(str(exc))
            raise DriveConnectionError(f"bus error sending RPDO1: {exc}") from None

    def read(self) -> Measurement:
        if not self._ready:
            raise self._not_ready("read")
        self._cyclic = self._cyclic or self._enabled  # (the loop's periods: after the enable)
        gone = bus_gone(self._network.notifier if self._network is not None else None)
        if gone is not None:
            raise DriveConnectionError(f"the bus {self.can_config.bus} went away: {gone}")
        self._sync()
        now = time.monotonic()
        status = self._status
        # A drive whose answers have all come late lately will not answer this SYNC in time
        # either: the late answer waiting now is the newest there will be (waiting for the
        # deadline would only take the period's time).
        waiting_late = status is not None and status.serial > self._taken
        if not (waiting_late and self._late_streak >= LATE_STREAK):
            self._tpdo.wait(self._deadline)
            status = self._status
        # The newest answer: this SYNC's, or a late one to an earlier SYNC, used at its own time.
        if status is not None and status.serial > self._taken:
            self._take(status)
            if status.sync.monotonic < self._sync_sent:
                self.tpdo_missed += 1
        else:
            self.tpdo_missed += 1
        self._supervise(now)
        if self._latest is None:
            raise DriveTimeoutError(f"no TPDO1 from node {self.node_id}")
        latest = self._latest
        # t stays the sample's (set in _take): a TPDO missed repeats the sample, and the
        # supervisor tells a repeat by its time.
        age = time.monotonic() - self._last_fresh
        return latest._replace(age=age, faults=latest.faults | self._emcy_fault())

    def _supervise(self, now: float) -> None:
        """Stale status and the drive's heartbeat; raises to stop the run."""
        # Counted from the first SYNC since the last TPDO1 came (late or not), not from the
        # last fresh one: a synchronous drive owes nothing while the bench sends no SYNC (a
        # stall of the bench's own, a pause between periods), and a late reply is an answer.
        since = self._unanswered_since
        waiting = now - since if since is not None else 0.0
        if waiting > self.can_config.status_timeout:
            raise self._lose(
                f"TPDO timeout: no TPDO1 from node {self.node_id} for {waiting * 1e3:.1f} ms of "
                f"SYNCs ({self.tpdo_missed - self._missed_at_take} periods without a new sample)"
            )
        beat = self._heartbeat_at
        if self._heartbeat_supervised and beat is not None and now - beat > self.config.heartbeat_timeout:
            raise self._lose(
                f"heartbeat lost: none from node {self.node_id} for {(now - beat) * 1e3:.0f} ms "
                f"(timeout {self.config.heartbeat_timeout * 1e3:g} ms)"
            )
        if self._heartbeat_supervised and self._heartbeat_state not in (5, -1):
            raise DriveError(
                f"node {self.node_id} left OPERATIONAL (heartbeat state {self._heartbeat_state})"
            )

    def _faults(self, statusword: int) -> Fault:
        state = _state_of(statusword)
        if state in (state402.FAULT, state402.FAULT_REACTION):
            return Fault.DRIVE_FAULT
        if self._enabled and state != state402.OPERATION_ENABLED:
            return Fault.DRIVE_FAULT  # the drive left operation by itself (quick stop, 6007)
        if self._mode_display not in (None, CST):
            return Fault.DRIVE_FAULT  # the drive left cyclic synchronous torque (TPDO2's 6061)
        return Fault.NONE

    def _emcy_fault(self) -> Fault:
        return Fault(self._emcy_bits) if self._emcy_bits else Fault.NONE

    def command(self, current: float) -> None:
        if not self._ready:
            raise self._not_ready("command")
        permille = round(current / self._scale_current) if math.isfinite(current) else 0
        limit = self._limit_permille
        permille = min(max(permille, -limit), limit) if self._enabled else 0
        self._send_rpdo(0x0F if self._enabled else 0x07, permille)

    def _enable(self) -> None:
        self._walk(0x0F, (state402.OPERATION_ENABLED,), "enable operation")
        self._enabled = True

    def _disable(self) -> None:
        self._enabled = False
        if self._lost is not None:  # said once, unconfirmed: nobody answers
            with contextlib.suppress(DriveError):
                self._cycle(0x07, 0, 0.0)
            return
        with contextlib.suppress(DriveError):  # a drive already out of operation stays so
            off = (state402.SWITCHED_ON, state402.SWITCH_ON_DISABLED, state402.FAULT)
            self._walk(0x07, off, "disable operation", stopping=True)

    def _close(self) -> None:
        network, node = self._network, self._node
        if network is not None and node is not None and network.bus is not None:
            self._stop_drive(node)
        self._heartbeat_stop.set()
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(2.0)
            self._heartbeat_thread = None
        if network is not None:
            with contextlib.suppress(Exception):
                network.disconnect()
            self._network = None
        if self._can_log is not None:
            self._can_log.stop()
            self._can_log = None

    def _stop_drive(self, node: canopen.RemoteNode) -> None:
        """Disable voltage, the error code, PRE-OPERATIONAL and 1016.1 = 0; to a lost drive
        only the frames, once: each step within its deadline, each runs if one before failed."""
        if self._lost is not None or self._status is None:
            with contextlib.suppress(Exception):
                self._cycle(0x00, 0, 0.0)
            with contextlib.suppress(Exception):
                node.nmt.send_command(0x80)
            return
        with contextlib.suppress(Exception):
            self._walk(0x00, (state402.SWITCH_ON_DISABLED, state402.FAULT), "disable voltage", stopping=True)
        node.sdo.RESPONSE_TIMEOUT = min(self.config.sdo_timeout, STOP_SDO_TIMEOUT)
        with contextlib.suppress(Exception):
            if self._answering() and self._emcy_bits and 0x603F in self.od:
                code = int(node.sdo[0x603F].raw)
                self.events.append((self._now(), f"603F error code {code:#06x} at stop"))
        with contextlib.suppress(Exception):
            node.nmt.send_command(0x80)  # PRE-OPERATIONAL (NMT is unconfirmed)
        with contextlib.suppress(Exception):
            if self._answering() and 0x1016 in self.od and self._heartbeat_at is not None:
                node.sdo[0x1016][1].raw = 0  # the bench's heartbeat stops now: not a loss

    # The bench's heartbeat --------------------------------------------------------------
    def _start_heartbeat(self) -> None:
        self._heartbeat_stop.clear()
        thread = threading.Thread(target=self._heartbeat_producer, name="cia402-heartbeat", daemon=True)
        self._heartbeat_thread = thread
        thread.start()

    def _heartbeat_producer(self) -> None:
        period = self.config.heartbeat_period
        cob = 0x700 + self.config.bench_node_id
        while not self._heartbeat_stop.wait(period):
            network = self._network
            if network is None or network.bus is None:
                return
            try:
                network.send_message(cob, b"\x05")  # the master is OPERATIONAL
            except Exception as exc:  # a thread's exception would vanish: keep it
                self.bus_errors.append(f"heartbeat: {exc}")

    # Notifier thread --------------------------------------------------------------------
    def _on_status(self, pdo: Any) -> None:
        received = time.monotonic()
        syncs = list(self._syncs)  # (one copy under the GIL: the loop appends meanwhile)
        if not syncs:
            return  # not an answer to a SYNC of ours
        sync = answered_sync(syncs, pdo.timestamp or 0.0)
        newest = sync is syncs[-1]
        self.tpdo_received += 1
        self._status = Tpdo(sync, received, bytes(pdo.data), self.tpdo_received)
        self._answered_at = received
        self._unanswered_since = None  # (late or not, the drive answers)
        if self._cyclic:
            self.latencies.append(received - sync.monotonic)  # until the bench has it
            if not newest or received - sync.monotonic > self._deadline:
                self.tpdo_late += 1
                self._late_streak += 1
            else:
                self._late_streak = 0
        if newest:
            self._tpdo.set()

    def _on_extra(self, pdo: Any) -> None:
        if self._mode_at is not None:
            self._mode_display = self._extra_unpack.unpack_from(bytes(pdo.data))[self._mode_at]

    def _on_heartbeat(self, state: int) -> None:
        assert self._node is not None
        self._heartbeat_at = self._answered_at = arrival(self._node.nmt.timestamp or 0.0)
        self._heartbeat_state = 127 if state == 0 else state
        if state == 0:
            self._bootup.set()

    def _on_emcy(self, error: Any) -> None:
        code, register = int(error.code), int(error.register)
        self._emcy.append((self._now(), code, register))
        if code == 0:
            self._emcy_bits = 0
            self.events.append((self._now(), "EMCY 0x0000: error reset"))
            return
        bits = EMCY_CLASSES.get(code >> 12, Fault.DRIVE_FAULT) | Fault.DRIVE_FAULT
        self._emcy_bits |= bits.value
        self.events.append(
            (
                self._now(),
                f"EMCY {code:#06x} ({error.get_desc() or 'no description'}), register {register:#04x}",
            )
        )

    def _log(self, msg: can.Message, rx: bool) -> None:
        log = self._can_log
        if log is not None:
            log.write(msg, rx)

    # Figures ----------------------------------------------------------------------------
    def can_metrics(self) -> dict[str, Any]:
        return {
            "bus": self.can_config.bus,
            "protocol": "CANopen CiA 402 (CST)",
            "node_id": self.node_id,
            "syncs_sent": self.syncs_sent,
            "tpdo_missed": self.tpdo_missed,
            "tpdo_late": self.tpdo_late,
            # SYNCs never answered (the last one's answer may still have been under way)
            "tpdo_lost": max(0, self.syncs_sent - self.tpdo_received - 1),
            "sync_to_tpdo_us": latency_figures(self.latencies),
            "emcy": [{"t_s": t, "code": code, "register": reg} for t, code, reg in self._emcy],
            "events": [{"t_s": t, "text": text} for t, text in self.events],
            "notes": self.notes,
            "bus_errors": self.bus_errors[:10],
            "bus_load": cia402_bus_load(self.can_config, 1.0 / self.dt, len(self._extra_objects) > 0),
        }


def answered_sync(syncs: list[Sync], stamp: float) -> Sync:
    """The SYNC a TPDO stamped ``stamp`` (wall clock, s) answers: the last one sent before it
    went on the bus (``syncs`` oldest first); the newest where the sender does not stamp."""
    if not stamp or abs(time.time() - stamp) >= 1.0:
        return syncs[-1]
    return next((sync for sync in reversed(syncs) if sync.wall <= stamp), syncs[0])


def cia402_bus_load(config: CanConfig, rate_hz: float, tpdo2: bool) -> dict[str, float]:
    """Bus load (%) of SYNC (1 byte), RPDO1 (4), TPDO1 (8) and TPDO2 (7) at the loop's rate."""
    sizes = [1, 4, 8] + ([7] if tpdo2 else [])
    best = sum(frame_bits(n)[0] for n in sizes) * rate_hz
    worst = sum(frame_bits(n)[1] for n in sizes) * rate_hz
    return {
        "frames_per_s": len(sizes) * rate_hz,
        "load_percent_min": 100.0 * best / config.bitrate,
        "load_percent_worst": 100.0 * worst / config.bitrate,
    }


@contextmanager
def _start(setup: DriveSetup) -> Iterator[DriveHandle]:
    """The CiA 402 drive on ``setup.can.bus``; on a ``virtual`` bus the emulator runs in a
    thread of this process and its simulated plant is the handle's plant."""
    from drivers.cia402_emulator import Cia402Emulator

    config = setup.cia402 or Cia402Config()
    drive_config = setup.drive or DriveConfig()
    path = eds_path(config.eds)
    interface, _ = parse_bus_spec(setup.can.bus)
    log = setup.log_dir / "can.asc" if setup.log_dir is not None else None
    drive = Cia402Drive(setup.can, config, drive_config, setup.dt, setup.now, path, log, setup.spin_s)
    with contextlib.ExitStack() as stack:
        plant = None
        if interface == "virtual":
            emulator = Cia402Emulator(
                setup.params, setup.limits, setup.sensor, setup.can, config, drive_config, path,
                setup.dt, setup.x0, setup.substeps,
            )  # fmt: skip
            plant = emulator.drive
            stack.enter_context(serving(emulator, "cia402-emulator"))
        yield DriveHandle(drive, plant)


def _check(can_config: CanConfig, limits: Limits, _drive: object, config: Cia402Config | None) -> None:
    """Before a bus opens: the node ID and the stroke in 6064's 32 bits (``ValueError``). (The
    EDS was read and checked with the bench file.)"""
    config = config or Cia402Config()
    if can_config.node_id > 127:
        raise ValueError(f"[can] node_id {can_config.node_id}: a CANopen node ID is 1 to 127")
    end = max(abs(limits.stroke_min), abs(limits.stroke_max))
    if config.counts_per_metre * end > POSITION_COUNTS_MAX:
        raise ValueError(
            f"[cia402] counts_per_metre {config.counts_per_metre:g}: the stroke's end at {end:g} m is "
            f"{config.counts_per_metre * end:.4g} counts, beyond 6064's 32 bits ({POSITION_COUNTS_MAX:,})"
        )


DRIVES.register(
    "cia402", "a CANopen CiA 402 servo drive in cyclic synchronous torque mode (canopen), in real time"
)(DriveKind(_start, realtime=True, uses_bus=True, check=_check))
