"""A CiA 402 servo drive emulator: the simulated actuator behind a PI current loop, served as a
CANopen node in cyclic synchronous torque mode by canopen's ``LocalNode`` and an EDS.

This is the other direction of HIL: a real CANopen master or PLC is tested against the
simulated actuator. ``LocalNode`` (canopen 2.4) serves SDO and holds the object dictionary;
this module does what it leaves to the application:

- NMT: reset node and communication restore the object dictionary and send the boot-up;
  start builds the PDO maps from the object dictionary as the master wrote them
  (``read(from_od=False)``); SDO is not answered while STOPPED;
- a mapping of an object the EDS does not allow in a PDO, or beyond 64 bits, is refused
  (SDO abort 0x06040041, 0x06040042), as is a mode of operation 6502 does not list;
- received RPDO data goes into the object dictionary at the next SYNC (synchronous RPDOs);
- each SYNC applies it, runs the state machine on the controlword (:mod:`drivers.state402`),
  steps the plant one period (or the whole periods since the last SYNC, by the SYNCs' stamps:
  a master that skipped SYNCs held its torque, and the actuator moved on in real time) and
  sends the TPDOs due;
- the heartbeat is produced from the emulator's own thread (NmtSlave's periodic task needs
  ``modify_data``, which python-can-remote breaks), only as 1017 says (none with 1017 = 0,
  and none right after the boot-up), and the master's is consumed (1016): on its loss EMCY
  0x8130 and the 6007 action;
- an overcurrent is EMCY 0x2310 and FAULT; a fault reset (controlword bit 7) clears it;
- exceptions in callbacks are kept and printed (canopen swallows them).
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import canopen
import numpy as np
from canopen.sdo import SdoAbortedError

from drivers import state402
from drivers.base import Fault
from drivers.can_protocol import BusGoneError, CanConfig, arrival, bus_gone, open_bus, watch_bus
from drivers.cia402 import CST, PDO_STRUCT, Cia402Config, StampingNetwork, load_eds, variable
from drivers.current_loop import DriveConfig
from drivers.plant import Limits, PlantParams
from drivers.simulated import SensorConfig, SimulatedDrive

#: EMCY codes the emulator sends (CiA 301 / 402).
EMCY_OVERCURRENT = 0x2310
EMCY_HEARTBEAT = 0x8130
#: Periods one SYNC may step the plant (a gap longer than this: the master stopped).
MAX_PERIODS_PER_SYNC = 100
#: NMT states (as in heartbeats).
INITIALISING, STOPPED, OPERATIONAL, PRE_OPERATIONAL = 0, 4, 5, 127


@dataclass
class EmulatorStats:
    syncs: int = 0
    tpdos_sent: int = 0
    rpdos_received: int = 0
    emcy_sent: int = 0
    heartbeat_losses: int = 0
    boots: int = 0


class Cia402Emulator:
    """Serve a simulated, current-commanded actuator as a CiA 402 node.

    Parameters
    ----------
    params, limits, sensor : PlantParams, Limits, SensorConfig
        The simulated actuator.
    can_config : CanConfig
        The bus and the node ID (``[can]``).
    config : Cia402Config
        Counts per metre (``[cia402]``).
    drive : DriveConfig
        The current loop (bandwidth, rate) of the emulated drive.
    eds : Path
        The EDS the node serves.
    dt : float
        The SYNC period assumed until the master writes 60C2 (s).
    x0 : (float, float, float)
        Initial true state (m, m/s, A).
    substeps : int
        Plant sub-steps around events.
    """

    def __init__(
        self,
        params: PlantParams,
        limits: Limits,
        sensor: SensorConfig,
        can_config: CanConfig,
        config: Cia402Config,
        drive: DriveConfig,
        eds: Path,
        dt: float,
        x0: tuple[float, float, float] = (0.0, 0.0, 0.0),
        substeps: int = 20,
    ) -> None:
        self.can_config = can_config
        self.node_id = can_config.node_id
        self.od = load_eds(eds, self.node_id)
        self.eds = eds
        self.counts_per_metre = config.counts_per_metre
        self._plant_args = (params, limits, sensor, substeps, dataclasses.replace(drive, interface="current"))
        self.dt = dt
        self.drive = self._make_drive(dt, x0)
        self.node: canopen.LocalNode | None = None
        self.network: canopen.Network | None = None
        self.nmt = INITIALISING
        self.state = state402.SWITCH_ON_DISABLED
        self.error_code = 0
        self.stats = EmulatorStats()
        self.errors: list[str] = []
        self.sync_handling: collections.deque[float] = collections.deque(maxlen=100_000)  # s
        self._lock = threading.RLock()
        self._pending: list[tuple[int, int, bytes]] = []
        self._cache: dict[tuple[int, int], int] = {}
        self._tpdo_frames: list[tuple[int, int, struct.Struct, list[tuple[int, int]]]] = []
        self._previous_controlword = 0
        self._sync_count = 0
        self._rpdo_maps: list[Any] = []
        self._heartbeat_period = 0.0
        self._heartbeat_due = 0.0
        self._consumer: tuple[int, float] | None = None  # (master node, timeout s)
        self._master_seen: float | None = None

    def _make_drive(self, dt: float, x0: tuple[float, float, float]) -> SimulatedDrive:
        params, limits, sensor, substeps, drive = self._plant_args
        self._k = 0
        sim = SimulatedDrive(params, limits, sensor, dt, lambda: self._k * dt, x0, substeps, drive, False)
        sim.open()
        return sim

    # Object dictionary ----------------------------------------------------------------
    def _raw(self, index: int, subindex: int = 0) -> int:
        """A value of the object dictionary as the master wrote it (or the EDS's default),
        cached until the next SDO write or RPDO (a SYNC reads a dozen: uncached, 10 us each)."""
        key = (index, subindex)
        value = self._cache.get(key)
        if value is None:
            assert self.node is not None
            obj = self.node._find_object(index, subindex)
            value = self._cache[key] = int(obj.decode_raw(self.node.get_data(index, subindex)))
        return value

    def _live(self, index: int, subindex: int, od: Any = None) -> int | None:
        """The drive's own values (read callback and TPDOs); ``None``: the dictionary's."""
        if index == 0x6041:
            return state402.statusword(self.state)
        if index == 0x6064:
            return round(self._position * self.counts_per_metre)
        if index == 0x606C:
            return round(self.drive.true_state()[1] * self.counts_per_metre)
        if index in (0x6077, 0x6078):
            return round(1000.0 * self._current / self._rated_current())
        if index == 0x6061:
            return self._raw(0x6060)
        if index == 0x603F:
            return self.error_code
        if index == 0x1001:
            return 0x02 if self.error_code >> 12 == 2 else (0x10 if self.error_code >> 12 == 8 else 0)
        return None

    _position = 0.0
    _current = 0.0

    def _value(self, index: int, subindex: int) -> int:
        live = self._live(index, subindex)
        return live if live is not None else self._raw(index, subindex)

    def _rated_current(self) -> float:
        return max(self._raw(0x6075), 1) / 1000.0 if 0x6075 in self.od else self._plant_args[4].rated_current

    # Callbacks (notifier thread) ------------------------------------------------------
    def _guard(self, callback: Callable[..., None]) -> Callable[..., None]:
        """``callback``, its exceptions kept and printed instead of swallowed by canopen."""

        def guarded(*args: Any, **kwargs: Any) -> None:
            try:
                callback(*args, **kwargs)
            except SdoAbortedError:
                raise
            except Exception as exc:
                text = f"{callback.__name__}: {type(exc).__name__}: {exc}"
                self.errors.append(text)
                if len(self.errors) <= 5:
                    print(f"cia402 emulator: {text}", file=sys.stderr)

        guarded.__name__ = callback.__name__
        return guarded

    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.nmt != STOPPED:  # CiA 301: no SDO while STOPPED
            assert self.node is not None
            self.node.sdo.on_request(can_id, data, timestamp)
            written, self._written = self._written, None
            if written is not None:
                self._cache.pop(written, None)

    _written: tuple[int, int] | None = None

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        """SDO writes, checked before the dictionary stores them."""
        self._cache.pop((index, subindex), None)
        self._written = (index, subindex)  # (stored after this returns: uncached again then)
        value = int(od.decode_raw(data)) if od.data_type in canopen.objectdictionary.INTEGER_TYPES else 0
        if 0x1600 <= index < 0x1800 or 0x1A00 <= index < 0x1C00:
            self._check_mapping(index, subindex, value)
        elif index == 0x6060:
            supported = self._raw(0x6502) if 0x6502 in self.od else 1 << (CST - 1)
            if value and (value < 1 or value > 32 or not supported & (1 << (value - 1))):
                raise SdoAbortedError(0x06090030)  # value range of parameter exceeded
        elif index == 0x1017:
            self._heartbeat_period = value / 1000.0
            self._heartbeat_due = time.monotonic()
        elif index == 0x1016 and subindex == 1:
            self._set_consumer(value)
        elif index == 0x6040:
            with self._lock:
                self._controlword(value)

    def _check_mapping(self, index: int, subindex: int, value: int) -> None:
        if subindex == 0:
            bits = 0
            for sub in range(1, value + 1):
                entry = self._raw(index, sub)
                bits += entry & 0xFF
            if bits > 64:
                raise SdoAbortedError(0x06040042)  # the PDO length is exceeded
            return
        target, target_sub = value >> 16, (value >> 8) & 0xFF
        if target == 0 and value & 0xFF == 0:
            return
        try:
            assert self.node is not None
            obj = self.node._find_object(target, target_sub)
        except SdoAbortedError:
            raise SdoAbortedError(0x06040041) from None  # the object cannot be mapped
        if not obj.pdo_mappable or len(obj) != value & 0xFF:
            raise SdoAbortedError(0x06040041)

    def _set_consumer(self, value: int) -> None:
        assert self.network is not None
        if self._consumer is not None:
            with contextlib.suppress(KeyError, ValueError):
                self.network.unsubscribe(0x700 + self._consumer[0], self._on_master_heartbeat)
        node, ms = (value >> 16) & 0x7F, value & 0xFFFF
        self._consumer = (node, ms / 1000.0) if node and ms else None
        self._master_seen = None  # the consumer starts with the first heartbeat (CiA 301)
        if self._consumer is not None:
            self.network.subscribe(0x700 + node, self._guard(self._on_master_heartbeat))

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self._master_seen = arrival(timestamp)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        command, target = data[0], data[1]
        if target not in (0, self.node_id):
            return
        with self._lock:
            if command == 0x01 and self.nmt in (PRE_OPERATIONAL, STOPPED):
                self._build_pdos()
                self.nmt = OPERATIONAL
            elif command == 0x02:
                self._leave_operational()
                self.nmt = STOPPED
            elif command == 0x80:
                self._leave_operational()
                self.nmt = PRE_OPERATIONAL
            elif command in (0x81, 0x82):
                self._leave_operational()
                self._boot(application=command == 0x81)
        # No heartbeat here: after a reset the boot-up alone (a heartbeat a moment later hid it
        # from canopen's wait_for_bootup), and heartbeats only as 1017 says.

    def _on_rpdo(self, pdo: Any) -> None:
        """An RPDO's data: into the dictionary at the next SYNC (or now, if asynchronous)."""
        if self.nmt != OPERATIONAL:
            return
        self.stats.rpdos_received += 1
        entries = [(var.index, var.subindex, bytes(var.get_data())) for var in pdo.map]
        with self._lock:
            if pdo.trans_type is not None and pdo.trans_type <= 240:
                self._pending.extend(entries)
            else:
                self._store(entries)

    def _store(self, entries: list[tuple[int, int, bytes]]) -> None:
        assert self.node is not None
        for index, subindex, raw in entries:
            self.node.data_store.setdefault(index, {})[subindex] = raw
            self._cache.pop((index, subindex), None)
            if index == 0x6040:
                self._controlword(int.from_bytes(raw, "little"))

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.nmt != OPERATIONAL:
            return
        started = time.perf_counter()
        with self._lock:
            self.stats.syncs += 1
            self._sync_count += 1
            if self.state == state402.QUICK_STOP and self._quick_stop_ends():
                # The stop (immediate here) took the last period; then, by 605A, disabled. Before
                # the new controlword: an enable operation must not take QUICK STOP back (16).
                self.state = state402.SWITCH_ON_DISABLED
            pending, self._pending = self._pending, []
            self._store(pending)
            self._apply_torque()
            # The actuator moves in real time: the periods since the last SYNC (one, from a
            # master in step; more after SYNCs it skipped, under the torque it held).
            self._k += self._periods_since_sync(timestamp)
            m = self.drive.read()
            self._position, self._current = m.position, m.current or 0.0
            if m.faults & Fault.OVERCURRENT and self.state != state402.FAULT:
                self._fault(EMCY_OVERCURRENT)
            frames = []
            for cob_id, every, layout, objects in self._tpdo_frames:
                if self._sync_count % every == 0:
                    values = [self._value(index, sub) for index, sub in objects]
                    frames.append((cob_id, layout.pack(*values)))
        assert self.network is not None
        for cob_id, frame in frames:
            with contextlib.suppress(can.CanError):
                self.network.send_message(cob_id, frame)
                self.stats.tpdos_sent += 1
        self.sync_handling.append(time.perf_counter() - started)

    def _periods_since_sync(self, stamp: float) -> int:
        """Whole periods between the last SYNC's stamp and this one's: at least 1, at most
        :data:`MAX_PERIODS_PER_SYNC` (a master that paused: the plant does not race ahead)."""
        last, self._last_sync = self._last_sync, stamp
        if not last or not stamp:
            return 1
        return min(max(1, round((stamp - last) / self.dt)), MAX_PERIODS_PER_SYNC)

    _last_sync = 0.0

    # The drive ------------------------------------------------------------------------
    def _controlword(self, controlword: int) -> None:
        before = self.state
        self.state = state402.next_state(self.state, controlword, self._previous_controlword)
        self._previous_controlword = controlword
        if before == state402.FAULT and self.state != state402.FAULT:
            self.error_code = 0
            self._emcy(0)  # error reset
        if self.state not in state402.TORQUE_ON:
            self.drive.disable()

    def _quick_stop_ends(self) -> bool:
        """605A 0-4: after the quick stop the drive goes to SWITCH ON DISABLED."""
        option = self._raw(0x605A) if 0x605A in self.od else 2
        return option <= 4

    def _apply_torque(self) -> None:
        """The torque of the period that ends at the next SYNC: CST's target in OPERATION
        ENABLED, none otherwise (brake)."""
        if self.state != state402.OPERATION_ENABLED or self._raw(0x6060) != CST:
            self.drive.disable()
            return
        rated = self._rated_current()
        limit = min(
            self._raw(0x6073) if 0x6073 in self.od else 1000, self._raw(0x6072) if 0x6072 in self.od else 1000
        )
        permille = max(-limit, min(limit, self._raw(0x6071)))
        if not self.drive.enabled:
            self.drive.enable()
        self.drive.command(permille * rated / 1000.0)

    def _fault(self, code: int) -> None:
        self.state = state402.fault_state(self.state)
        self.error_code = code
        self.drive.disable()
        self._emcy(code)

    def _abort_connection(self, code: int | None = None) -> None:
        """6007's action on a lost master (heartbeat: EMCY ``code``; or leaving OPERATIONAL
        with torque on)."""
        action = self._raw(0x6007) if 0x6007 in self.od else 1
        if self.state not in state402.TORQUE_ON or action == 0:
            if code is not None:
                self._emcy(code)
            return
        if action == 1:
            self._fault(code or EMCY_HEARTBEAT)
            return
        if code is not None:
            self._emcy(code)
        if action == 2:
            self.state = state402.SWITCH_ON_DISABLED
        elif action == 3:
            self.state = state402.QUICK_STOP
        self.drive.disable()

    def _leave_operational(self) -> None:
        if self.nmt == OPERATIONAL and self.state in state402.TORQUE_ON:
            self._abort_connection()
        self._pending = []

    def _emcy(self, code: int) -> None:
        assert self.node is not None
        register = self._live(0x1001, 0) or 0
        with contextlib.suppress(can.CanError):
            self.node.emcy.send(code, register)
            self.stats.emcy_sent += 1

    def _boot(self, application: bool) -> None:
        """Reset (node: the whole dictionary; communication: 1000-1FFF), boot-up, PRE-OP."""
        assert self.node is not None
        store = self.node.data_store
        self._cache.clear()
        for index in list(store):
            if application or index < 0x2000:
                del store[index]
        if application:
            self.state = state402.SWITCH_ON_DISABLED
            self.error_code = 0
            self.drive.disable()
        self._heartbeat_period = 0.0
        if self._consumer is not None:
            self._set_consumer(0)
        self._stop_pdos()
        self.nmt = INITIALISING
        assert self.network is not None
        with contextlib.suppress(can.CanError):
            self.network.send_message(0x700 + self.node_id, b"\x00")  # boot-up
        self.stats.boots += 1
        self.nmt = PRE_OPERATIONAL
        self._heartbeat_period = (self._raw(0x1017) / 1000.0) if 0x1017 in self.od else 0.0
        self._heartbeat_due = time.monotonic() + self._heartbeat_period
        if 0x1016 in self.od:
            self._set_consumer(self._raw(0x1016, 1))

    def _stop_pdos(self) -> None:
        assert self.network is not None
        for pdo in self._rpdo_maps:
            with contextlib.suppress(KeyError, ValueError):
                self.network.unsubscribe(pdo.cob_id, pdo.on_message)
        self._rpdo_maps, self._tpdo_frames = [], []

    def _build_pdos(self) -> None:
        """The PDO maps as the master wrote them (``read(from_od=False)`` reads the store)."""
        assert self.node is not None
        self._stop_pdos()
        self._last_sync = 0.0
        rpdo, tpdo = self.node.rpdo, self.node.tpdo
        rpdo.read(from_od=False)
        tpdo.read(from_od=False)
        assert rpdo.map is not None and tpdo.map is not None
        for pdo in rpdo.map.values():
            if pdo.enabled:
                pdo.callbacks = [self._guard(self._on_rpdo)]
                self._rpdo_maps.append(pdo)
        self._tpdo_frames = []
        for pdo in tpdo.map.values():
            if pdo.enabled and pdo.trans_type and pdo.trans_type <= 240 and pdo.cob_id is not None:
                layout = struct.Struct("<" + "".join(PDO_STRUCT[int(v.od.data_type or 0)] for v in pdo.map))
                objects = [(v.index, v.subindex) for v in pdo.map]
                self._tpdo_frames.append((pdo.cob_id, pdo.trans_type, layout, objects))
        for pdo in tpdo.map.values():  # (read() subscribed them: a TPDO is ours to send)
            if pdo.enabled:
                with contextlib.suppress(KeyError, ValueError):
                    assert self.network is not None
                    self.network.unsubscribe(pdo.cob_id, pdo.on_message)
        period = self._period()
        if abs(period - self.dt) > 1e-9:
            self.dt = period
            self.drive = self._make_drive(period, self.drive.true_state())

    def _period(self) -> float:
        """The SYNC period the master configured (60C2, else 1006), else the bench's."""
        if 0x60C2 in self.od:
            value, index = self._raw(0x60C2, 1), self._raw(0x60C2, 2)
            if value:
                return float(value * 10.0**index)
        if 0x1006 in self.od and self._raw(0x1006):
            return self._raw(0x1006) * 1e-6
        return self.dt

    # The serving thread ---------------------------------------------------------------
    def _send_heartbeat(self) -> None:
        assert self.network is not None
        with contextlib.suppress(can.CanError):
            self.network.send_message(0x700 + self.node_id, bytes((self.nmt,)))

    def serve(
        self,
        stop: threading.Event,
        duration: float | None = None,
        on_ready: Callable[[], None] | None = None,
    ) -> None:
        """Serve until ``stop`` is set (or ``duration`` s); SYNC, PDO, SDO and NMT are handled
        in the notifier thread, the heartbeats here."""
        bus = open_bus(self.can_config)
        network = self.network = StampingNetwork(bus)
        node = self.node = canopen.LocalNode(self.node_id, self.od)
        network.add_node(node)
        # canopen's own SDO and NMT handlers are replaced by gated ones; its heartbeat task off.
        network.unsubscribe(node.sdo.rx_cobid, node.sdo.on_request)
        network.subscribe(node.sdo.rx_cobid, self._guard(self._on_sdo))
        network.unsubscribe(0, node.nmt.on_command)
        network.subscribe(0, self._guard(self._on_nmt))
        node._write_callbacks.remove(node.nmt.on_write)
        node.add_write_callback(self._guard(self._on_write))
        node.add_read_callback(self._live)
        sync_id = (variable(self.od, 0x1005).default or 0x80) & 0x7FF if 0x1005 in self.od else 0x80
        network.subscribe(sync_id, self._guard(self._on_sync))
        network.connect()
        assert network.notifier is not None
        watch_bus(network.notifier)
        start = time.monotonic()
        try:
            with self._lock:
                self._boot(application=True)
            if on_ready is not None:
                on_ready()
            while not stop.wait(1e-3) and (duration is None or time.monotonic() - start < duration):
                gone = bus_gone(network.notifier)
                if gone is not None:
                    raise BusGoneError(f"the bus {self.can_config.bus} went away: {gone}")
                self._heartbeats()
        finally:
            with self._lock:
                self.drive.disable()
            network.disconnect()

    def _heartbeats(self) -> None:
        now = time.monotonic()
        if self._heartbeat_period and now >= self._heartbeat_due:
            self._heartbeat_due = max(self._heartbeat_due + self._heartbeat_period, now)
            self._send_heartbeat()
        consumer, seen = self._consumer, self._master_seen
        if consumer is not None and seen is not None and now - seen > consumer[1]:
            self._master_seen = None  # lost; the consumer re-arms with the next heartbeat
            self.stats.heartbeat_losses += 1
            with self._lock:
                self._abort_connection(EMCY_HEARTBEAT)

    def describe(self) -> str:
        """Its node and what it has done, in one line."""
        handling = ""
        if self.sync_handling:
            p50, p99 = np.percentile(np.asarray(self.sync_handling) * 1e6, [50, 99])
            handling = f" (handled in {p50:.0f}/{p99:.0f} us p50/p99)"
        return (
            f"CiA 402 node {self.node_id} (CST), EDS {self.eds.name}: SYNC {self.stats.syncs}{handling}, "
            f"TPDO {self.stats.tpdos_sent}, RPDO {self.stats.rpdos_received}, EMCY {self.stats.emcy_sent}, "
            f"heartbeat losses {self.stats.heartbeat_losses}"
        )
