"""How a run ended: the records the bench fills in and the reports read."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class SafetyEvent:
    """A detected fault: when (s), what, why, and the reaction taken."""

    t: float
    kind: str
    cause: str
    reaction: str


@dataclass
class LoopResult:
    """How the run ended and what the loop counted.

    Attributes
    ----------
    steps : int
        Periods recorded.
    overruns : int
        Ticks that came one period or more late (each is skipped to the latest due tick).
    skipped_periods : int
        Periods skipped after late ticks (no row: the trace's ``t`` jumps; ``skipped`` says by
        how many).
    longest_stall_s : float
        The latest tick (s).
    reason : str
        ``"completed"``, ``"safe stop: ..."``, ``"interrupted by SIGINT"``, ``"drive fault: ..."``
        or ``"error: ..."``.
    faults : list of str
        Detected faults, one line each.
    wall_s : float
        Wall-clock time of the loop (s).
    planning_us : list of float
        Time of each (re-)plan (us).
    error : str or None
        The traceback of an unexpected exception.
    setup_error : str or None
        The drive could not be opened (unreachable, no first status): nothing ran.
    """

    steps: int = 0
    overruns: int = 0
    skipped_periods: int = 0
    longest_stall_s: float = 0.0
    reason: str = "completed"
    faults: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    planning_us: list[float] = field(default_factory=list)
    error: str | None = None
    setup_error: str | None = None
