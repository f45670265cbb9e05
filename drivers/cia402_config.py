"""``[cia402]`` of a bench file, and where its EDS is: apart from the drive
(:mod:`drivers.cia402`) so that parsing a bench file does not import canopen."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Annotated, ClassVar, Literal

from pydantic import Field

from drivers.units import FORBID_EXTRA, FieldError, count, quantity

#: The packaged EDS files by name.
PACKAGED_EDS = ("hil-actuator",)


def eds_path(name: str, beside: Path | None = None) -> Path:
    """A packaged EDS (``hil-actuator``) or a file (relative to ``beside``, a bench file's folder)."""
    if name in PACKAGED_EDS:
        return Path(str(resources.files("drivers").joinpath(f"eds/{name}.eds")))
    path = Path(name)
    if not path.is_absolute() and beside is not None:
        path = beside / path
    return path


@dataclass(frozen=True, slots=True)
class Cia402Config:
    """``[cia402]``: a CiA 402 drive on CANopen (the node ID is ``[can] node_id``).

    Attributes
    ----------
    eds : str
        The drive's EDS or DCF: a packaged one (``hil-actuator``, the emulator's) or a file (a
        bench file's relative path is resolved beside it).
    counts_per_metre : float
        Position counts (6064) per metre of stroke; velocity (606C) is counts per second.
    bench_node_id : int
        The bench's own node ID, for its heartbeat (the drive consumes it in 1016).
    heartbeat_period : float
        Heartbeat period of drive (1017) and bench (s).
    heartbeat_timeout : float
        A heartbeat missing this long is lost, each way (s).
    boot_timeout : float
        The wait for the boot-up message after the reset (s).
    sdo_timeout : float
        The wait for each SDO response (s).
    state_timeout : float
        The wait for each state of the start-up and stop (NMT, 6061, the statusword) (s).
    abort_action : {"none", "fault", "disable-voltage", "quick-stop"}
        What the drive does when the bench's heartbeat is lost (6007).
    reset_fault : bool
        A drive found in FAULT at start-up is reset (controlword bit 7); otherwise start-up
        stops there: a fault is reset only when asked for.
    """

    __pydantic_config__: ClassVar = FORBID_EXTRA

    eds: Annotated[str, Field(strict=True, min_length=1)] = "hil-actuator"
    counts_per_metre: Annotated[float, quantity("1/m", gt=0, le=1e12)] = 1e6
    bench_node_id: Annotated[int, count(ge=1, le=127)] = 127
    heartbeat_period: Annotated[float, quantity("s", ge=0.001, le=10.0)] = 0.05
    heartbeat_timeout: Annotated[float, quantity("s", ge=0.002, le=60.0)] = 0.25
    boot_timeout: Annotated[float, quantity("s", gt=0, le=60.0)] = 2.0
    sdo_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.5
    state_timeout: Annotated[float, quantity("s", gt=0, le=10.0)] = 0.5
    abort_action: Literal["none", "fault", "disable-voltage", "quick-stop"] = "quick-stop"
    reset_fault: Annotated[bool, Field(strict=True)] = False

    def __post_init__(self) -> None:
        if self.heartbeat_timeout <= self.heartbeat_period:
            raise FieldError("heartbeat_timeout", "must be longer than heartbeat_period")
