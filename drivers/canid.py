"""CAN identifiers: the 11-bit id limit and the SocketCAN error-frame bits, in one place.

Values as in ``linux/can.h`` and ``linux/can/error.h``: an error frame is a ``can_id`` with
``CAN_ERR_FLAG`` set, whose low bits (``CAN_ERR_MASK``) are the error classes of
:class:`ErrorClass`. Every module that builds, reads, logs or names error frames or tells
11-bit from 29-bit ids takes these names from here.
"""

from __future__ import annotations

from enum import IntFlag

STANDARD_ID_MAX = 0x7FF          # largest 11-bit (standard, CAN_SFF_MASK) id; above it: 29-bit
CAN_ERR_FLAG = 0x20000000        # linux/can.h: this can_id is an error frame
CAN_ERR_MASK = 0x1FFFFFFF        # linux/can.h: the id / error-class bits


class ErrorClass(IntFlag):
    """Error classes in the id of a SocketCAN error frame (linux/can/error.h)."""

    TX_TIMEOUT = 0x001
    LOSTARB = 0x002
    CRTL = 0x004
    PROT = 0x008
    TRX = 0x010
    ACK = 0x020
    BUSOFF = 0x040
    BUSERROR = 0x080
    RESTARTED = 0x100


CAN_ERR_TX_TIMEOUT = int(ErrorClass.TX_TIMEOUT)   # TX failed (also how a failed send is recorded)
CAN_ERR_BUSOFF = int(ErrorClass.BUSOFF)           # the controller went bus-off


def error_class_names(error_id: int) -> str:
    """'BUSOFF|RESTARTED' for the class bits of an error frame's id; '0' when none is set."""
    return "|".join(c.name for c in ErrorClass if c.name and error_id & c.value) or "0"


def is_standard_id(arbitration_id: int) -> bool:
    """True for an 11-bit id (0..0x7FF)."""
    return 0 <= arbitration_id <= STANDARD_ID_MAX
