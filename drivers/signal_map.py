"""A signal map: which messages and signals of a drive's own DBC carry what the bench needs.

A map file (TOML, ``drivers/maps/*.toml`` or the user's own) names a DBC and, for the
command message (bench -> drive) and the status message (drive -> bench), the signals that
carry each quantity::

    dbc = "spreader-ecu.dbc"            # beside the map file
    ids = "j1939"                       # "node": [can] *_base_id + node_id; "dbc": as in the DBC
    [j1939]
    bench_address = 0xF9                # our source address; the drive's is [can] node_id
    [command]
    message = "ACT_CMD"
    voltage = "ACT_VoltReq"             # the set-point (V), or: current = "..." (A or mA) to a
    enable = "ACT_Enable"               #   drive that closes its own current loop
    clear_faults = "ACT_ClrFlt"
    counter = "ACT_AliveCnt"            # a rolling counter, modulo 2**(its bit length)
    checksum = {signal = "ACT_Crc", algorithm = "crc8-sae-j1850"}
    constants = {ACT_Mode = 5}
    [status]
    message = "ACT_STAT"
    position = "ACT_Pos"                # m, mm or um, from the DBC's unit (or [units])
    current = "ACT_Curr"                # A or mA
    state = {signal = "ACT_State", enabled = ["ACTIVE"], disabled = "STANDBY", fault = ["FAULT"]}
    fault_code = {signal = "ACT_FltCode", none = "NONE", codes = {OVERCURRENT = "overcurrent"}}
    # or fault bits: faults = {fault_overcurrent = "overcurrent", ...}
    counter = "ACT_AliveCnt"
    checksum = {signal = "ACT_Crc", algorithm = "crc8-sae-j1850"}

cantools applies each signal's scale and offset; the map converts the DBC's units into SI.
Everything is checked when the map is loaded (:func:`load_signal_map`), before a bus opens:
messages and signals that are not in the DBC, a quantity left unmapped, an unknown checksum
algorithm, a state or fault value that is not in the signal's value table, a checksum that is
not a whole byte. :meth:`SignalMap.check_ranges` refuses signals too narrow for the bench's
limits.
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cache, cached_property, lru_cache
from pathlib import Path
from typing import Any, Literal, cast

import can
import cantools
import cantools.database
import cantools.j1939

from drivers.base import Fault
from drivers.map_files import BESIDE, INLINE, MapError
from drivers.registry import Registry

# Checksums ----------------------------------------------------------------------------------

#: Checksum algorithms over the frame's other bytes: ``name -> function(bytes) -> int``.
CHECKSUMS: Registry[Callable[[bytes], int]] = Registry("checksum algorithm")


@CHECKSUMS.register("xor", "XOR of the frame's other bytes")
def xor_checksum(data: bytes) -> int:
    """XOR of ``data``'s bytes."""
    value = 0
    for b in data:
        value ^= b
    return value


@CHECKSUMS.register("sum8", "the sum of the frame's other bytes, modulo 256")
def sum8_checksum(data: bytes) -> int:
    """The sum of ``data``'s bytes modulo 256."""
    return sum(data) & 0xFF


@CHECKSUMS.register("crc8-sae-j1850", "CRC-8 SAE J1850 (poly 0x1D, init 0xFF, xorout 0xFF)")
def crc8_sae_j1850(data: bytes) -> int:
    """CRC-8/SAE-J1850 of ``data`` (the ``crc`` library's table; check value 0x4B)."""
    return _crc8(data)


@cache
def _crc8_calculator() -> Any:
    from crc import Calculator, Crc8

    return Calculator(Crc8.SAEJ1850.value, optimized=True)


def _crc8(data: bytes) -> int:
    return int(_crc8_calculator().checksum(data))


# Units ---------------------------------------------------------------------------------------

#: SI factor of each unit the bench converts, by quantity.
UNITS: dict[str, dict[str, float]] = {
    "position": {"m": 1.0, "mm": 1e-3, "um": 1e-6, "µm": 1e-6},
    "current": {"A": 1.0, "mA": 1e-3},
    "voltage": {"V": 1.0, "mV": 1e-3},
}


@dataclass(frozen=True)
class Checksum:
    """A checksum signal (a whole, byte-aligned byte) and the algorithm over the other bytes."""

    signal: str
    algorithm: str
    byte: int

    def compute(self, data: bytes) -> int:
        """The checksum of a frame ``data`` (its own byte left out)."""
        return CHECKSUMS.get(self.algorithm)(data[: self.byte] + data[self.byte + 1 :])


@dataclass(frozen=True)
class StateMap:
    """The drive's state signal: the DBC values that mean enabled, disabled and fault."""

    signal: str
    enabled: tuple[int, ...]
    disabled: int
    fault: tuple[int, ...]


@dataclass(frozen=True)
class FaultCodes:
    """A fault-code signal: a DBC value per :class:`~drivers.base.Fault` bit, and the value of none."""

    signal: str
    none: int
    codes: dict[int, Fault]
    names: dict[int, str] = field(default_factory=dict)  # the DBC's name of each value


@dataclass(frozen=True)
class MessageMap:
    """One mapped message: its DBC message, the signal of each quantity (and their SI factors),
    counter, checksum and constant signals."""

    message: cantools.database.can.Message
    signals: dict[str, str]  # quantity -> signal
    factors: dict[str, float]  # quantity -> SI factor
    counter: str | None = None
    checksum: Checksum | None = None
    constants: dict[str, float] = field(default_factory=dict)

    @property
    def counter_modulus(self) -> int:
        """The counter's period: 2 to the counter signal's bit length."""
        assert self.counter is not None
        return _modulus(self.message, self.counter)

    # (Worked out once: a frame is encoded every period, in the loop's step or a notifier.)
    @cached_property
    def defaults(self) -> dict[str, float]:
        """Each signal's value before a frame sets it: 0 where its range allows, else its
        minimum; the constants; the checksum's 0."""
        values = {s.name: _zero(s) for s in self.message.signals}
        values.update(self.constants)
        if self.checksum is not None:
            values[self.checksum.signal] = 0
        return values

    @cached_property
    def bounds(self) -> dict[str, tuple[str, float, float, float]]:
        """``quantity -> (signal, SI factor, low, high)`` of the SI quantities, the range in DBC
        units (:func:`signal_range`)."""
        return {
            q: (self.signals[q], factor, *signal_range(self.message, self.signals[q]))
            for q, factor in self.factors.items()
        }


@dataclass(frozen=True)
class SignalMap:
    """A drive's DBC and how the bench reads and writes it.

    Attributes
    ----------
    name : str
        The map file's stem.
    source : str
        The map file.
    database : cantools.database.can.Database
        The DBC.
    database_file : Path
        Its file.
    command, status : MessageMap
        The command (bench -> drive) and status (drive -> bench) messages.
    ids : {"node", "dbc", "j1939"}
        How frame IDs are made: ``[can] *_base_id + node_id``; the DBC's own; J1939 (priority
        and PGN from the DBC, addresses from ``[can] node_id`` and ``bench_address``).
    bench_address : int
        The bench's J1939 source address.
    state : StateMap or None
        The status's state signal (else an ``enabled`` bit).
    fault_code : FaultCodes or None
        The status's fault code (else fault bits, ``fault_bits``).
    fault_bits : dict of str to Fault
        Status signals that are one fault bit each.
    """

    name: str
    source: str
    database: cantools.database.can.Database
    database_file: Path
    command: MessageMap
    status: MessageMap
    ids: Literal["node", "dbc", "j1939"]
    bench_address: int = 0xF9
    state: StateMap | None = None
    fault_code: FaultCodes | None = None
    fault_bits: dict[str, Fault] = field(default_factory=dict)

    @property
    def setpoint(self) -> Literal["voltage", "current"]:
        """What the command sets: a voltage (V), or a current (A) to a drive's own current loop."""
        return "current" if "current" in self.command.signals else "voltage"

    # Identifiers ------------------------------------------------------------------------------
    def frame_id(self, which: Literal["command", "status"], node_id: int, base_id: int) -> int:
        """The ID of the command or status frame on the bus, for the drive at ``node_id``."""
        message = (self.command if which == "command" else self.status).message
        if self.ids == "node":
            return base_id + node_id
        if self.ids == "dbc":
            return int(message.frame_id)
        fid = cantools.j1939.frame_id_unpack(message.frame_id)
        source = self.bench_address if which == "command" else node_id
        specific = fid.pdu_specific
        if cantools.j1939.is_pdu_format_1(fid.pdu_format):  # addressed to the other end
            specific = node_id if which == "command" else self.bench_address
        return int(
            cantools.j1939.frame_id_pack(
                fid.priority, fid.reserved, fid.data_page, fid.pdu_format, specific, source
            )
        )

    @property
    def extended(self) -> bool:
        """Whether the frames have 29-bit IDs."""
        return self.ids == "j1939" or bool(self.command.message.is_extended_frame)

    def matches(self, which: Literal["command", "status"], msg: can.Message, frame_id: int) -> bool:
        """Whether ``msg`` is the mapped frame: its ID; for J1939, its PGN and source address."""
        if msg.is_extended_id != self.extended:
            return False
        if self.ids != "j1939":
            return bool(msg.arbitration_id == frame_id)
        return _same_j1939_source_and_pgn(msg.arbitration_id, frame_id)

    # Frames -----------------------------------------------------------------------------------
    def encode(
        self,
        part: MessageMap,
        quantities: dict[str, float],
        raw: dict[str, float],
        counter: int,
        frame_id: int,
    ) -> can.Message:
        """A frame of ``part``: SI ``quantities`` converted and limited to their signals' ranges,
        ``raw`` signal values, the constants, the counter (modulo its width) and the checksum."""
        values = dict(part.defaults)
        values.update(raw)
        for quantity, si in quantities.items():
            name, factor, low, high = part.bounds[quantity]
            values[name] = min(max(si / factor, low), high)
        if part.counter is not None:
            values[part.counter] = counter % part.counter_modulus
        data = bytearray(part.message.encode(values, strict=False))
        if part.checksum is not None:
            data[part.checksum.byte] = part.checksum.compute(bytes(data))
        return can.Message(arbitration_id=frame_id, data=bytes(data), is_extended_id=self.extended)

    def quantities(self, part: MessageMap, values: dict[str, float]) -> dict[str, float]:
        """The SI quantities of a decoded frame of ``part``."""
        return {q: float(values[s]) * part.factors[q] for q, s in part.signals.items()}

    def encode_command(
        self, value: float, enable: bool, clear_faults: bool, counter: int, frame_id: int
    ) -> can.Message:
        """A command frame: the set-point ``value`` (V, or A: :attr:`setpoint`)."""
        raw: dict[str, float] = {self.command.signals["enable"]: int(enable)}
        if "clear_faults" in self.command.signals:
            raw[self.command.signals["clear_faults"]] = int(clear_faults)
        return self.encode(self.command, {self.setpoint: value}, raw, counter, frame_id)

    def command_of(self, values: dict[str, float]) -> tuple[float, bool, bool]:
        """``(set-point V or A, enable, clear_faults)`` of a decoded command frame."""
        signals = self.command.signals
        # On is 1: a J1939 two-bit state's 2 (error) and 3 (not available) are not.
        clear = int(values[signals["clear_faults"]]) == 1 if "clear_faults" in signals else False
        value = float(values[signals[self.setpoint]]) * self.command.factors[self.setpoint]
        return value, int(values[signals["enable"]]) == 1, clear

    def encode_status(
        self,
        position: float,
        current: float,
        faults: Fault,
        enabled: bool,
        counter: int,
        command_counter: int,
        frame_id: int,
    ) -> can.Message:
        """A status frame (the emulator's)."""
        raw: dict[str, float] = {}
        active = faults.value  # (the bits as an int: a Flag's & costs a microsecond here)
        if self.state is not None:
            state = self.state
            raw[state.signal] = state.fault[0] if active & LATCHED.value else (
                state.enabled[0] if enabled else state.disabled
            )  # fmt: skip
        else:
            raw[self.status.signals["enabled"]] = int(enabled)
        if self.fault_code is not None:
            code = self.fault_code
            raw[code.signal] = next((v for v, bit in code.codes.items() if active & bit.value), code.none)
        for name, bit in self.fault_bits.items():
            raw[name] = int(bool(active & bit.value))
        echo = self.status.signals.get("command_counter")
        if echo is not None:
            raw[echo] = command_counter % _modulus(self.status.message, echo)
        quantities = {"position": position}
        if "current" in self.status.signals:
            quantities["current"] = current
        return self.encode(self.status, quantities, raw, counter, frame_id)

    def status_of(self, values: dict[str, float]) -> tuple[float, float | None, Fault, bool, int | None]:
        """``(position m, current A or None, faults, enabled, command counter or None)`` of a
        decoded status frame."""
        signals, factors = self.status.signals, self.status.factors
        position = float(values[signals["position"]]) * factors["position"]
        current = float(values[signals["current"]]) * factors["current"] if "current" in signals else None
        faults = Fault.NONE
        for name, bit in self.fault_bits.items():
            if values[name]:
                faults |= bit
        if self.fault_code is not None:
            faults |= self.fault_code.codes.get(int(values[self.fault_code.signal]), Fault.NONE)
        if self.state is not None:
            state = int(values[self.state.signal])
            enabled = state in self.state.enabled
            if state in self.state.fault:
                faults |= Fault.DRIVE_FAULT
        else:
            enabled = int(values[signals["enabled"]]) == 1
        echo = signals.get("command_counter")
        return position, current, faults, enabled, None if echo is None else int(values[echo])

    def fault_code_name(self, values: dict[str, float]) -> str:
        """The drive's own name of the fault code a decoded status carries (``""``: none, or no
        fault code mapped); a value without a name in the DBC is given as a number."""
        code = self.fault_code
        if code is None:
            return ""
        value = int(values[code.signal])
        return "" if value == code.none else code.names.get(value, str(value))

    def state_name(self, values: dict[str, float]) -> str:
        """The drive's state as the status gives it: the DBC's name of the state value, or
        ``enabled = 0/1``."""
        if self.state is None:
            return f"{self.status.signals['enabled']} = {int(values[self.status.signals['enabled']])}"
        value = int(values[self.state.signal])
        choices: dict[Any, Any] = self.status.message.get_signal_by_name(self.state.signal).choices or {}
        return str(choices.get(value, value))

    def command_address_hint(self) -> str:
        """What sets the address of the bench's commands, for a drive that ignores them."""
        if self.ids == "j1939":
            return f"is the map's bench_address ({self.bench_address:#04x}) right, and [can] node_id?"
        if self.ids == "dbc":
            return f"is {self.command.message.name}'s frame ID in the DBC the drive's?"
        return "are [can] node_id and command_base_id right?"

    def check_ranges(
        self, stroke: tuple[float, float], supply: float, clutch: float, max_current: float = math.inf
    ) -> None:
        """Refuse signals too narrow for the bench's limits: a voltage set-point for the supply,
        a current set-point for ``[drive] max_current``, the position for the stroke, the
        current for the clutch.

        Raises
        ------
        MapError
            One line naming the signal.
        """
        command = (
            (self.command, "current", (-max_current, max_current), "[drive] max_current")
            if self.setpoint == "current"
            else (self.command, "voltage", (-supply, supply), "the supply")
        )
        needs = [
            command,
            (self.status, "position", stroke, "the stroke"),
        ]
        if "current" in self.status.signals:
            needs.append((self.status, "current", (-clutch, clutch), "the clutch current"))
        for part, quantity, (low, high), what in needs:
            name = part.signals[quantity]
            lo, hi = (v * part.factors[quantity] for v in signal_range(part.message, name))
            if lo > low + 1e-12 or hi < high - 1e-12:
                raise MapError(
                    f"{self.source}: {name}: carries {lo:g} to {hi:g} ({_si(quantity)}), narrower than "
                    f"{what} ({low:g} to {high:g})"
                )


#: Faults that latch in the drive (and show as its fault state).
LATCHED = Fault.WATCHDOG | Fault.OVERCURRENT


@lru_cache(maxsize=4096)
def _same_j1939_source_and_pgn(frame_id: int, mapped_id: int) -> bool:
    """Whether a 29-bit ID carries the mapped frame's PGN from its source address, worked out once
    per pair of IDs: cantools' J1939 helpers cost about 60 us a call here, and the receiver asks
    for every frame, in the notifier thread."""
    got = cantools.j1939.frame_id_unpack(frame_id)
    want = cantools.j1939.frame_id_unpack(mapped_id)
    pgn = cantools.j1939.pgn_from_frame_id
    return bool(got.source_address == want.source_address and pgn(frame_id) == pgn(mapped_id))


def _si(quantity: str) -> str:
    return {"position": "m", "current": "A", "voltage": "V"}[quantity]


def _zero(sig: Any) -> float:
    """A signal's value when nothing sets it: 0 if its range allows, else its minimum."""
    low = -math.inf if sig.minimum is None else float(sig.minimum)
    high = math.inf if sig.maximum is None else float(sig.maximum)
    return min(max(0.0, low), high)


@cache  # (a counter's modulus, asked for in every frame encoded)
def _modulus(message: cantools.database.can.Message, name: str) -> int:
    """2 to the bit length of the signal ``name``: the period of a counter carried in it."""
    return int(2 ** message.get_signal_by_name(name).length)


def signal_range(message: cantools.database.can.Message, name: str) -> tuple[float, float]:
    """A signal's ``[minimum, maximum]`` in DBC units: the DBC's, else what its bits hold."""
    sig = message.get_signal_by_name(name)
    bits = sig.length
    raw_low, raw_high = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if sig.is_signed else (0, 2**bits - 1)
    ends = sorted((raw_low * sig.scale + sig.offset, raw_high * sig.scale + sig.offset))
    low = ends[0] if sig.minimum is None else max(float(sig.minimum), ends[0])
    high = ends[1] if sig.maximum is None else min(float(sig.maximum), ends[1])
    return low, high


# Loading -------------------------------------------------------------------------------------


COMMAND_KEYS = ("message", "voltage", "current", "enable", "clear_faults", "counter", "checksum", "constants")
STATUS_KEYS = (
    "message", "position", "current", "enabled", "state", "fault_code", "faults", "counter",
    "command_counter", "checksum",
)  # fmt: skip


@cache
def load_signal_map(path: Path | str) -> SignalMap:
    """Read and check a map file and its DBC (cached: the drive, the emulator and the log reader
    share one).

    Raises
    ------
    MapError
        One line naming the file and the key.
    """
    if isinstance(path, str):
        if not path.startswith(INLINE):
            path = Path(path)
        else:
            doc = json.loads(path[len(INLINE) :])
            return parse_signal_map(doc, "[can.map]", Path(doc.pop(BESIDE)), "inline")
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise MapError(f"{path}: not a readable map file: {exc}") from None
    return parse_signal_map(doc, str(path), path.parent, path.stem)


def parse_signal_map(doc: dict[str, Any], where: str, beside: Path, name: str) -> SignalMap:
    """A map table (a map file's, or a bench file's ``[can.map]``) with its ``dbc`` relative to
    ``beside``, checked.

    Raises
    ------
    MapError
        One line naming ``where`` and the key.
    """
    _known(doc, ("dbc", "ids", "j1939", "command", "status", "units", "description"), where, "")
    dbc = _str(doc, "dbc", where, "")
    dbc_file = beside / dbc
    try:
        # Not strict: vendors' DBCs with overlapping signals load in their tools, and here too.
        db = cast(cantools.database.can.Database, cantools.database.load_file(dbc_file, strict=False))
    except FileNotFoundError:
        raise MapError(f"{where}: dbc: no file {dbc_file}") from None
    except Exception as exc:  # cantools raises many kinds of parse errors
        raise MapError(f"{where}: dbc: {dbc_file} is not a DBC cantools reads: {exc}") from None
    ids = doc.get("ids", "node")
    if ids not in ("node", "dbc", "j1939"):
        raise MapError(f'{where}: ids: must be "node", "dbc" or "j1939", got {ids!r}')
    units = doc.get("units", {})
    if not isinstance(units, dict):
        raise MapError(f"{where}: units: must be a table")
    _known(units, tuple(UNITS), where, "units.")  # (a quantity of its own was taken and ignored)
    j1939 = doc.get("j1939", {})
    _known(j1939, ("bench_address",), where, "j1939.")
    bench_address = j1939.get("bench_address", 0xF9)
    if isinstance(bench_address, bool) or not isinstance(bench_address, int) or not 0 <= bench_address <= 253:
        raise MapError(f"{where}: j1939.bench_address: must be a J1939 address 0-253, got {bench_address!r}")
    command_doc = _table(doc, "command", where)
    status_doc = _table(doc, "status", where)
    _known(command_doc, COMMAND_KEYS, where, "command.")
    _known(status_doc, STATUS_KEYS, where, "status.")
    if ("current" in command_doc) == ("voltage" in command_doc):
        raise MapError(
            f"{where}: command: map one set-point, voltage (V) or current (A, a drive with a current loop)"
        )
    setpoint = "current" if "current" in command_doc else "voltage"
    command = _message_map(db, command_doc, "command", (setpoint, "enable"), ("clear_faults",), units, where)
    status = _message_map(
        db, status_doc, "status", ("position",), ("current", "command_counter"), units, where
    )
    message = status.message
    state = None
    if "state" in status_doc:
        state = _state(message, status_doc["state"], where)
    elif "enabled" in status_doc:
        name = _signal(message, status_doc["enabled"], where, "status.enabled")
        status.signals["enabled"] = name
    else:
        raise MapError(f"{where}: status: map the drive's state (state = {{...}}) or its enabled bit")
    fault_code = _fault_code(message, status_doc["fault_code"], where) if "fault_code" in status_doc else None
    bits: dict[str, Fault] = {}
    faults = status_doc.get("faults", {})
    if not isinstance(faults, dict):
        raise MapError(f"{where}: status.faults: must be a table of signal = fault")
    for sig, fault in faults.items():
        key = f"status.faults.{sig}"
        bits[_signal(message, sig, where, key)] = _fault(fault, where, key)
    if ids == "j1939":
        for part in (command, status):
            if not part.message.is_extended_frame:
                raise MapError(f"{where}: {part.message.name}: a J1939 map needs 29-bit (extended) frames")
    return SignalMap(
        name=name,
        source=where,
        database=db,
        database_file=dbc_file,
        command=command,
        status=status,
        ids=ids,
        bench_address=bench_address,
        state=state,
        fault_code=fault_code,
        fault_bits=bits,
    )


def _known(doc: dict[str, Any], keys: tuple[str, ...], where: str, prefix: str) -> None:
    for key in doc:
        if key not in keys:
            raise MapError(f"{where}: {prefix}{key}: unknown key (known: {', '.join(keys)})")


def _table(doc: dict[str, Any], key: str, where: str) -> dict[str, Any]:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise MapError(f"{where}: {key}: a map needs a [{key}] table")
    return value


def _str(doc: dict[str, Any], key: str, where: str, prefix: str) -> str:
    value = doc.get(key)
    if not isinstance(value, str) or not value:
        raise MapError(f"{where}: {prefix}{key}: is required (a name)")
    return value


def _signal(message: cantools.database.can.Message, name: Any, where: str, key: str) -> str:
    if not isinstance(name, str):
        raise MapError(f"{where}: {key}: must be a signal name")
    if name not in {s.name for s in message.signals}:
        known = ", ".join(s.name for s in message.signals)
        raise MapError(f"{where}: {key}: no signal {name!r} in {message.name} (it has {known})")
    return name


def _fault(name: Any, where: str, key: str) -> Fault:
    names = [f.name.lower() for f in Fault if f and f.name]
    canonical = name.replace(" ", "_").upper() if isinstance(name, str) else ""
    if canonical not in Fault.__members__ or canonical == "NONE":  # ("NONE" mapped a fault to nothing)
        raise MapError(f"{where}: {key}: {name!r} is not a fault (one of {', '.join(names)})")
    return Fault[name.replace(" ", "_").upper()]


def _value(message: cantools.database.can.Message, signal: str, name: Any, where: str, key: str) -> int:
    """A value of a signal's value table, by its name."""
    sig = message.get_signal_by_name(signal)
    choices = {str(v): int(k) for k, v in (sig.choices or {}).items()}
    if not isinstance(name, str) or name not in choices:
        known = ", ".join(choices) or "none: the signal has no value table"
        raise MapError(f"{where}: {key}: {name!r} is not a value of {signal} (its values: {known})")
    return choices[name]


def _state(message: cantools.database.can.Message, spec: Any, where: str) -> StateMap:
    if not isinstance(spec, dict):
        raise MapError(f"{where}: status.state: must be {{signal, enabled, disabled, fault}}")
    _known(spec, ("signal", "enabled", "disabled", "fault"), where, "status.state.")
    signal = _signal(message, spec.get("signal"), where, "status.state.signal")

    def values(key: str) -> tuple[int, ...]:
        names = spec.get(key, [])
        names = [names] if isinstance(names, str) else names
        if not isinstance(names, list) or not names:
            raise MapError(f"{where}: status.state.{key}: name one value or more of {signal}")
        return tuple(_value(message, signal, n, where, f"status.state.{key}") for n in names)

    disabled = values("disabled")
    return StateMap(signal, values("enabled"), disabled[0], values("fault"))


def _fault_code(message: cantools.database.can.Message, spec: Any, where: str) -> FaultCodes:
    if not isinstance(spec, dict):
        raise MapError(f"{where}: status.fault_code: must be {{signal, none, codes}}")
    _known(spec, ("signal", "none", "codes"), where, "status.fault_code.")
    signal = _signal(message, spec.get("signal"), where, "status.fault_code.signal")
    none = _value(message, signal, spec.get("none"), where, "status.fault_code.none")
    codes = spec.get("codes")
    if not isinstance(codes, dict) or not codes:
        raise MapError(f"{where}: status.fault_code.codes: a table of {signal} value = fault")
    sig = message.get_signal_by_name(signal)
    names = {int(k): str(v) for k, v in (sig.choices or {}).items()}
    return FaultCodes(
        signal,
        none,
        names=names,
        codes={
            _value(message, signal, value, where, f"status.fault_code.codes.{value}"): _fault(
                fault, where, f"status.fault_code.codes.{value}"
            )
            for value, fault in codes.items()
        },
    )


def _message_map(
    db: cantools.database.can.Database,
    doc: dict[str, Any],
    part: str,
    required: tuple[str, ...],
    optional: tuple[str, ...],
    units: dict[str, Any],
    where: str,
) -> MessageMap:
    name = _str(doc, "message", where, f"{part}.")
    try:
        message = db.get_message_by_name(name)
    except KeyError:
        known = ", ".join(m.name for m in db.messages)
        raise MapError(f"{where}: {part}.message: no message {name!r} in the DBC (it has {known})") from None
    signals: dict[str, str] = {}
    for quantity in required + optional:
        if quantity not in doc:
            if quantity in required:
                raise MapError(f"{where}: {part}.{quantity}: the bench needs it mapped (a signal of {name})")
            continue
        signals[quantity] = _signal(message, doc[quantity], where, f"{part}.{quantity}")
    factors = {}
    for quantity, sig in signals.items():
        if quantity not in UNITS:
            continue
        unit = units.get(quantity, message.get_signal_by_name(sig).unit or "")
        factor = UNITS[quantity].get(str(unit).strip())
        if factor is None:
            raise MapError(
                f"{where}: {part}.{quantity}: unit {unit!r} of {sig} is not one the bench converts "
                f'({", ".join(UNITS[quantity])}); state it in [units] ({quantity} = "...")'
            )
        factors[quantity] = factor
    counter = _signal(message, doc["counter"], where, f"{part}.counter") if "counter" in doc else None
    checksum = None
    if "checksum" in doc:
        spec = doc["checksum"]
        if not isinstance(spec, dict):
            raise MapError(f"{where}: {part}.checksum: must be {{signal, algorithm}}")
        _known(spec, ("signal", "algorithm"), where, f"{part}.checksum.")
        sig_name = _signal(message, spec.get("signal"), where, f"{part}.checksum.signal")
        algorithm = spec.get("algorithm")
        if algorithm not in CHECKSUMS:
            known = ", ".join(CHECKSUMS.names())
            raise MapError(f"{where}: {part}.checksum.algorithm: {algorithm!r} is not one of {known}")
        field_ = message.get_signal_by_name(sig_name)
        # A Motorola (big-endian) signal starts at its most significant bit.
        offset = 7 if field_.byte_order == "big_endian" else 0
        if field_.length != 8 or (field_.start - offset) % 8:
            raise MapError(f"{where}: {part}.checksum.signal: {sig_name} must be one whole, aligned byte")
        checksum = Checksum(sig_name, str(algorithm), field_.start // 8)
    constants = doc.get("constants", {})
    if not isinstance(constants, dict):
        raise MapError(f"{where}: {part}.constants: must be a table of signal = value")
    for sig_name, value in constants.items():
        key = f"{part}.constants.{sig_name}"
        _signal(message, sig_name, where, key)
        if isinstance(value, str):
            constants[sig_name] = _value(message, sig_name, value, where, key)
        elif isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise MapError(f"{where}: {key}: must be a finite number or a value name, got {value!r}")
        else:  # (out of its bits, it was refused by cantools mid-run: an OverflowError, exit 1)
            low, high = signal_range(message, sig_name)
            if not low <= value <= high:
                raise MapError(f"{where}: {key}: {value!r} is outside the signal's range [{low:g}, {high:g}]")
    return MessageMap(message, signals, factors, counter, checksum, dict(constants))
