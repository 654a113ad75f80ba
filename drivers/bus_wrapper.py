"""A python-can bus that forwards everything to another bus.

The base of every bus decorator in the project — the recorder's tap, the HIL's fault
injector and frame counter, the bench's latency probe. A subclass overrides ``send``
and/or ``recv`` and calls the wrapped bus through ``self._bus``; everything else (state,
filters, protocol, fileno, backend-specific attributes) is the wrapped bus's.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import can


class ForwardingBus(can.BusABC):
    """``bus`` unchanged; subclasses tap, count or fault its frames."""

    def __init__(self, bus: can.BusABC, channel_info: str) -> None:
        # BusABC.__init__ is not called: it would install filters on this object, and
        # filtering belongs to the wrapped bus.
        self._bus = bus
        self.channel_info = channel_info
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False

    @property
    def wrapped(self) -> can.BusABC:
        """The bus being forwarded to."""
        return self._bus

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        return self._bus.recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def set_filters(self, filters: Sequence[Any] | None = None) -> None:
        inner = getattr(self, "_bus", None)
        if inner is not None:
            inner.set_filters(filters)

    @property
    def state(self) -> can.BusState:
        return self._bus.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._bus.state = new_state

    @property
    def protocol(self) -> can.CanProtocol:
        return self._bus.protocol

    def flush_tx_buffer(self) -> None:
        self._bus.flush_tx_buffer()

    def fileno(self) -> int:
        return self._bus.fileno()

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._is_shutdown = True
        self._bus.shutdown()

    def __del__(self) -> None:
        # The wrapper owns nothing: whoever opened the wrapped bus shuts it down (and
        # python-can warns about *that* bus if it leaks), so no "not shut down" warning here.
        return None

    def __getattr__(self, item: str) -> Any:
        # Anything backend-specific (e.g. a simulator's helper) is the wrapped bus's.
        if item == "_bus":
            raise AttributeError(item)
        return getattr(self._bus, item)
