"""The receive side every simulated CAN peer shares: drain the bus, count what is garbage.

A real drive ignores what it cannot decode; so do the simulators. ``recv`` raising (a datagram on a
udp_multicast port that is not a python-can frame) and a frame the peer's protocol rejects are both
counted in ``rx_garbage`` with the last reason in ``last_error``; neither stops the drain, but at most
:data:`MAX_RECV_ERRORS` failing ``recv`` calls are taken per call so a broken socket cannot spin.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from drivers.errors import ProtocolError

MAX_RECV_ERRORS = 64     # undecodable datagrams handled per drain before the rest waits


class PeerRx:
    """Mixin: ``self.bus``, ``self.rx_garbage``, ``self.last_error`` and a ``handle(msg, now_ns)``."""

    bus: can.BusABC
    rx_garbage: int
    last_error: str

    def drain(self, now_ns: int, handle: Callable[[can.Message, int], None]) -> int:
        """Hand every queued frame to ``handle``; the number of frames received."""
        n = 0
        errors = 0
        while True:
            try:
                msg = self.bus.recv(timeout=0)
            except Exception as exc:
                self.rx_garbage += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                errors += 1
                if errors >= MAX_RECV_ERRORS:
                    break
                continue
            if msg is None:
                break
            n += 1
            try:
                handle(msg, now_ns)
            except ProtocolError as exc:
                self.rx_garbage += 1
                self.last_error = str(exc)
        return n
