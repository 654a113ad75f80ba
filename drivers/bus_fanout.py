"""One receive demultiplexer per CAN bus: several drivers (protocols) on one python-can bus.

A python-can bus has one receive queue: a frame returned by ``recv`` is gone for everyone
else. Two drivers reading the same bus object (an ODrive and an AK motor on one bus) would each
take, and discard as unknown, frames meant for the other. :class:`BusFanout` owns the real bus
and hands out one :class:`FanoutView` per driver. A view is a python-can bus:

- ``send`` goes straight to the real bus;
- ``recv`` returns the next frame from the view's own queue. When that queue is empty and the
  view has already been served everything of the latest drain, the fan-out drains the real bus
  (non-blocking, at most :data:`MAX_FRAMES_PER_DRAIN` frames) and appends each frame to the
  queue of the view that claims it. With every driver polling once per cycle, the real bus is
  drained once per cycle.

Which view claims a frame follows kernel (SocketCAN) filtering: the view's python-can filters
(``can_id`` / ``can_mask``, 11-bit ids; ``set_filters`` or the ``filters`` argument of
:meth:`BusFanout.view`) select its data and remote frames, and error frames reach every view
(a bus-off faults every driver on the bus). The protocol modules say what is theirs:
``drivers.cansimple.rx_filters`` (node ``n``: ids ``n << 5 | cmd``) and ``drivers.mit.rx_filters``
(replies to the master id, echoes of the motors' own command ids). Two views may not claim one
id. A frame no view claims (an unknown id, an extended id) goes to the first view, so it is still
counted as unknown by a driver, as on a bus with one driver; :attr:`FanoutStats.unclaimed`
counts them too.

Routing is one lookup in a table of the 2048 standard ids, built when the filters change, and
the queues are ``collections.deque`` (block free-list, no allocation in steady state): nothing
is allocated per frame beyond python-can's own ``Message``. An exception from the real bus's
``recv`` (a datagram that is not a frame) propagates to the view whose ``recv`` drained, as it
would from the bus itself; the drain continues at that view's next ``recv``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any

import can

from drivers.bus_wrapper import ForwardingBus
from drivers.canid import STANDARD_ID_MAX
from drivers.errors import BusError

MAX_FRAMES_PER_DRAIN = 1024     # per drain of the real bus: a flooded bus cannot stall the loop
QUEUE_FRAMES = 4096             # per view; beyond this a view that is not read drops new frames
UNCLAIMED = -1


class FanoutStats:
    """Counters of one fan-out (updated in place)."""

    __slots__ = ("drains", "frames", "overflow", "unclaimed")

    def __init__(self) -> None:
        self.drains = 0         # drains of the real bus
        self.frames = 0         # frames taken from the real bus
        self.unclaimed = 0      # of those: claimed by no view's filters (given to the first view)
        self.overflow = 0       # frames dropped because the claiming view's queue was full


def filter_ids(filters: Sequence[Mapping[str, Any]] | None) -> list[int]:
    """The 11-bit ids a python-can filter list accepts (``id & mask == can_id & mask``);
    None accepts every id. BusError for an extended filter or an id/mask outside 11 bits."""
    if filters is None:
        return list(range(STANDARD_ID_MAX + 1))
    ids: set[int] = set()
    for f in filters:
        can_id, mask = int(f["can_id"]), int(f["can_mask"])
        if f.get("extended", False) or not 0 <= can_id <= STANDARD_ID_MAX or not 0 <= mask <= STANDARD_ID_MAX:
            raise BusError(f"bus fan-out filter {dict(f)!r}: expected an 11-bit can_id and can_mask "
                           f"(0..0x{STANDARD_ID_MAX:X}) and extended false")
        ids.update(i for i in range(STANDARD_ID_MAX + 1) if i & mask == can_id & mask)
    return sorted(ids)


class BusFanout:
    """The receive side of one real bus, shared out to :class:`FanoutView` s by filter."""

    def __init__(self, bus: can.BusABC, name: str = "") -> None:
        self.bus = bus
        self.name = name or str(getattr(bus, "channel_info", "bus"))
        self.views: list[FanoutView] = []
        self.stats = FanoutStats()
        self.epoch = 0                      # completed drains
        self._route = [UNCLAIMED] * (STANDARD_ID_MAX + 1)
        self._queues: list[deque[can.Message]] = []

    def view(self, name: str, filters: Sequence[Mapping[str, Any]] | None = None) -> FanoutView:
        """A new view of the bus receiving what ``filters`` accept (python-can filter dicts)."""
        v = FanoutView(self, len(self.views), name)
        self.views.append(v)
        self._queues.append(v.rx)
        if filters is not None:
            v.set_filters(filters)
        return v

    def _set_view_filters(self, index: int, filters: Sequence[Mapping[str, Any]] | None) -> None:
        ids = filter_ids(filters) if filters is not None else []
        for i in ids:
            owner = self._route[i]
            if owner not in (UNCLAIMED, index):
                raise BusError(f"CAN bus {self.name!r}: id 0x{i:03X} is claimed by both "
                               f"{self.views[owner].name!r} and {self.views[index].name!r}")
        route = self._route
        for i in range(len(route)):
            if route[i] == index:
                route[i] = UNCLAIMED
        for i in ids:
            route[i] = index

    def drain(self) -> None:
        """Move what the real bus holds (non-blocking, ≤ MAX_FRAMES_PER_DRAIN) into the views' queues.
        An exception from the bus's ``recv`` propagates; frames routed before it stay queued."""
        bus, route, queues, st = self.bus, self._route, self._queues, self.stats
        st.drains += 1
        n = 0
        while n < MAX_FRAMES_PER_DRAIN:
            msg = bus.recv(timeout=0)
            if msg is None:
                break
            n += 1
            if msg.is_error_frame:
                for q in queues:
                    if len(q) < QUEUE_FRAMES:
                        q.append(msg)
                    else:
                        st.overflow += 1
                continue
            arb = msg.arbitration_id
            k = UNCLAIMED if msg.is_extended_id or arb > STANDARD_ID_MAX or arb < 0 else route[arb]
            if k == UNCLAIMED:
                st.unclaimed += 1
                k = 0
            q = queues[k]
            if len(q) < QUEUE_FRAMES:
                q.append(msg)
            else:
                st.overflow += 1
        st.frames += n
        self.epoch += 1


class FanoutView(ForwardingBus):
    """One driver's view of a :class:`BusFanout`: its own receive queue, sends to the real bus.

    Owns nothing: :meth:`shutdown` leaves the real bus open (its opener shuts it down)."""

    def __init__(self, fanout: BusFanout, index: int, name: str) -> None:
        super().__init__(fanout.bus, f"{name} on {fanout.name}")
        self.fanout = fanout
        self.index = index
        self.name = name
        self.rx: deque[can.Message] = deque()
        self._served = 0            # the fan-out's epoch this view has been read to the end of

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """The next frame for this view, or None (never blocks: ``timeout`` is not waited)."""
        rx = self.rx
        if rx:
            return rx.popleft()
        fan = self.fanout
        if self._served < fan.epoch:        # the end of what the latest drain brought
            self._served = fan.epoch
            return None
        fan.drain()                         # a new cycle for this view
        if rx:
            return rx.popleft()
        self._served = fan.epoch
        return None

    def set_filters(self, filters: Sequence[Any] | None = None) -> None:
        """Which 11-bit ids this view receives (python-can filter dicts). None: no id of its own
        (it still gets error frames, and unclaimed frames when it is the first view)."""
        fan = getattr(self, "fanout", None)
        if fan is not None:
            fan._set_view_filters(self.index, filters)

    def shutdown(self) -> None:
        self._is_shutdown = True
