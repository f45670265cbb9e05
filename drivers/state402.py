"""The CiA 402 drive state machine (IEC 61800-7-201, "PDS FSA"), as a drive runs it.

The bench as a master reads states with canopen's ``State402.SW_MASK`` and walks them with its
``TRANSITIONTABLE``; this module is the other side, the drive's: which state a controlword
leads to (:func:`next_state`) and the statusword each state reports (:func:`statusword`). The
emulator (:mod:`drivers.cia402_emulator`) runs it.

Controlword commands (bits 7, 3, 2, 1, 0; ``x`` is any)::

    shutdown                  0xxx x110   -> READY TO SWITCH ON         (2, 6, 8)
    switch on                 0xxx 0111   -> SWITCHED ON                (3, 5)
    switch on + enable op.    0xxx 1111   -> OPERATION ENABLED          (3 + 4, 4, 16)
    disable voltage           0xxx xx0x   -> SWITCH ON DISABLED         (7, 9, 10, 12)
    quick stop                0xxx x01x   -> QUICK STOP ACTIVE from OPERATION ENABLED (11),
                                             else SWITCH ON DISABLED (7, 10)
    fault reset               0 -> 1 on bit 7, in FAULT -> SWITCH ON DISABLED (15)

Transitions 0, 1 (start-up to SWITCH ON DISABLED), 13 (a fault: FAULT REACTION ACTIVE) and 14
(to FAULT) are the drive's own (:func:`fault_state`).
"""

from __future__ import annotations

NOT_READY = "NOT READY TO SWITCH ON"
SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
READY = "READY TO SWITCH ON"
SWITCHED_ON = "SWITCHED ON"
OPERATION_ENABLED = "OPERATION ENABLED"
QUICK_STOP = "QUICK STOP ACTIVE"
FAULT_REACTION = "FAULT REACTION ACTIVE"
FAULT = "FAULT"

#: Statusword bits 0-6 of each state (bit 4, voltage enabled, where the power stage is on).
STATUSWORD = {
    NOT_READY: 0x00,
    SWITCH_ON_DISABLED: 0x40,
    READY: 0x21,
    SWITCHED_ON: 0x33,
    OPERATION_ENABLED: 0x37,
    QUICK_STOP: 0x17,
    FAULT_REACTION: 0x1F,
    FAULT: 0x08,
}
#: Statusword bit 9: the drive is controlled over the network (the controlword applies).
REMOTE = 0x0200

#: The states in which the power stage drives the motor (torque may flow).
TORQUE_ON = frozenset({OPERATION_ENABLED, QUICK_STOP, FAULT_REACTION})


def statusword(state: str, warning: bool = False) -> int:
    """The statusword of ``state``, with the remote bit and optionally the warning bit (7)."""
    return STATUSWORD[state] | REMOTE | (0x80 if warning else 0)


def next_state(state: str, controlword: int, previous: int = 0) -> str:
    """The state ``controlword`` leads to from ``state`` (``previous``: the controlword before,
    for the fault reset's rising edge). A command the state does not take leaves it."""
    if state in (FAULT, FAULT_REACTION, NOT_READY):
        if state == FAULT and controlword & 0x80 and not previous & 0x80:
            return SWITCH_ON_DISABLED
        return state
    if controlword & 0x80:  # fault reset without a fault: no command
        return state
    if controlword & 0x02 == 0:  # disable voltage
        return SWITCH_ON_DISABLED
    if controlword & 0x04 == 0:  # quick stop
        return QUICK_STOP if state in (OPERATION_ENABLED, QUICK_STOP) else SWITCH_ON_DISABLED
    if state == QUICK_STOP:
        # Only enable operation leaves QUICK STOP ACTIVE towards operation (16).
        return OPERATION_ENABLED if controlword & 0x0F == 0x0F else state
    if controlword & 0x01 == 0:  # shutdown
        return READY
    if controlword & 0x08 == 0:  # switch on
        return SWITCHED_ON if state in (READY, SWITCHED_ON, OPERATION_ENABLED) else state
    # switch on + enable operation
    return OPERATION_ENABLED if state in (READY, SWITCHED_ON, OPERATION_ENABLED) else state


def fault_state(state: str) -> str:
    """Where a fault takes the drive: to FAULT (13 and 14 in one step; the reaction, torque
    off, is immediate here)."""
    return FAULT if state != FAULT else state
