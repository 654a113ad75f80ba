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
