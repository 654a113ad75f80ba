"""Is real SocketCAN with vcan0 and vcan1 here? (tests marked ``socketcan`` need it).

Outside the VM of ``make vcan-test`` this build machine has no AF_CAN: those tests skip with
:data:`SKIP_REASON`. ``AGRO_REQUIRE_SOCKETCAN=1`` (set by tests/vm/vcan-test.sh) turns that
skip into a failure, so a broken VM cannot pass by skipping everything.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path

VCAN = ("vcan0", "vcan1")


def af_can_error() -> str:
    """'' when an AF_CAN raw socket opens, else why not."""
    try:
        socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except (OSError, AttributeError) as exc:
        return f"AF_CAN socket: {exc}"
    return ""


def missing() -> str:
    """'' when SocketCAN and vcan0 + vcan1 are usable, else one line saying what is missing."""
    err = af_can_error()
    if err:
        return err
    absent = [n for n in VCAN if not Path(f"/sys/class/net/{n}").exists()]
    return f"no {' / '.join(absent)} interface" if absent else ""


def required() -> bool:
    return os.environ.get("AGRO_REQUIRE_SOCKETCAN") == "1"


def skip_reason(why: str) -> str:
    return f"needs SocketCAN with vcan0 and vcan1 ({why}); run `make vcan-test`"


SENTINEL_ID = 0x7FF          # node 63 cmd 31 in CANSimple: passes none of the drivers' filters
SO_RCVBUFFORCE = 33


class Barrier:
    """Wait until every frame sent on ``channel`` so far has reached every socket of it.

    vcan hands a sent frame to the receive path, which may run later (softirq / ksoftirqd under
    load). :meth:`wait` sends a numbered sentinel frame from a socket whose kernel filter passes
    only sentinels and that receives its own frames, and reads until that sentinel comes back:
    frames are delivered to all sockets in order (``make vcan-test`` pins pytest to one CPU, so
    all sends share one backlog), so everything sent before it has been delivered.
    """

    def __init__(self, channel: str = "vcan0") -> None:
        import can

        self._can = can
        self.bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=True,
                           can_filters=[{"can_id": SENTINEL_ID, "can_mask": 0x7FF, "extended": False}])
        self.count = 0

    def wait(self, timeout_s: float = 120.0) -> None:
        import time

        self.count += 1
        tag = self.count.to_bytes(8, "big")
        self.bus.send(self._can.Message(arbitration_id=SENTINEL_ID, is_extended_id=False, data=tag))
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.bus.recv(timeout=1.0)
            if m is not None and bytes(m.data) == tag:
                return
        raise AssertionError(f"barrier frame {self.count} not seen within {timeout_s} s")

    def close(self) -> None:
        self.bus.shutdown()
