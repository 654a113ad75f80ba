"""An in-process python-can bus for lockstep HIL: python-can's ``virtual`` semantics without its costs.

:class:`can.interfaces.virtual.VirtualBus` delivers a frame by ``copy.deepcopy`` into a locked
``queue.Queue`` per listener and stamps it with ``time.time()`` — about 15 µs per frame and
listener here, 8 torque frames per millisecond plus the drivers' replies. In lockstep nothing
runs concurrently, so a :class:`LockstepChannel` keeps its nodes in a list and a
:class:`LockstepBus` (a :class:`can.BusABC` backend) delivers what ``VirtualBus.send`` would —
a fresh :class:`can.Message` per other node with the sender's fields, its own ``bytearray`` of
the data (the sender may repack its message in place afterwards, as the firmware's drivers do),
``channel`` = the channel name, ``is_rx = True`` and a ``timestamp`` from the bus's clock
(default ``time.time``, as python-can; lockstep passes the simulated clock) — into a deque.
``recv`` never blocks: the lockstep world does not wait.

The channel also keeps ``traffic``: (arbitration id, data) of every frame sent on it, in order —
what one more node sniffing the channel would have received (:class:`hil.runners.lockstep.Sniffer`).
tests/test_lockstep_bus.py checks the frames against python-can's virtual bus field by field and
the lockstep runs frame for frame.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import can

_new_message = can.Message.__new__


class LockstepChannel:
    """One simulated CAN bus: its nodes and the traffic log."""

    __slots__ = ("name", "nodes", "traffic")

    def __init__(self, name: str) -> None:
        self.name = name
        self.nodes: list[LockstepBus] = []
        self.traffic: list[tuple[int, bytes]] = []   # (arbitration id, data) of every frame, in order

    def bus(self, clock: Callable[[], float] = time.time, record: bool = True) -> LockstepBus:
        """A new node on this channel (``record``: its sends go to ``traffic``)."""
        return LockstepBus(self, clock=clock, record=record)


class LockstepBus(can.BusABC):
    """A node on a :class:`LockstepChannel` (see the module docstring)."""

    def __init__(self, channel: LockstepChannel | str, clock: Callable[[], float] = time.time,
                 record: bool = True, **kwargs: object) -> None:
        self._channel = channel if isinstance(channel, LockstepChannel) else LockstepChannel(channel)
        self.channel_info = f"lockstep channel {self._channel.name}"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        self._rx: deque[can.Message] = deque()
        self._clock = clock
        self._record = record
        self._channel.nodes.append(self)

    @property
    def channel(self) -> LockstepChannel:
        return self._channel

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        ch = self._channel
        now = self._clock()
        name = ch.name
        arb, data = msg.arbitration_id, msg.data
        for node in ch.nodes:
            if node is self or node._is_shutdown:
                continue
            m = _new_message(can.Message)
            m.timestamp = now
            m.arbitration_id = arb
            m.is_extended_id = msg.is_extended_id
            m.is_remote_frame = msg.is_remote_frame
            m.is_error_frame = msg.is_error_frame
            m.channel = name
            m.dlc = msg.dlc
            m.data = bytearray(data)
            m.is_fd = msg.is_fd
            m.is_rx = True
            m.bitrate_switch = msg.bitrate_switch
            m.error_state_indicator = msg.error_state_indicator
            node._rx.append(m)
        if self._record:
            ch.traffic.append((arb, bytes(data)))

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next received frame (that passes the filters, if any are set) or None; never blocks."""
        rx = self._rx
        if self._filters is None:
            return rx.popleft() if rx else None
        while rx:
            m = rx.popleft()
            if self._matches_filters(m):
                return m
        return None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False

    def shutdown(self) -> None:
        if not self._is_shutdown:
            self._is_shutdown = True
            nodes = self._channel.nodes
            if self in nodes:
                nodes.remove(self)
        super().shutdown()


__all__ = ["LockstepBus", "LockstepChannel"]
