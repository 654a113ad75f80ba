"""The fast CAN receive path: one drain per bus per cycle, straight from the backend's socket.

python-can's generic ``BusABC.recv`` costs, per frame, a ``select``, a ``recvmsg`` with ancillary
data, a timestamp decode and a new :class:`can.Message` (and for ``udp_multicast`` a msgpack dict
turned into keyword arguments and checked). At 8 nodes × 200 frames/s that was most of the 1 kHz
step. Here python-can still opens and configures the bus (and tools still use it), but the
firmware's receive reads the bus's own socket:

- SocketCAN (:class:`SocketcanReader`): ``recv_into`` with ``MSG_DONTWAIT`` in a loop into a
  preallocated buffer, one ``struct can_frame`` / ``canfd_frame`` slot per frame, header parsed with
  a precompiled ``struct`` (:func:`parse_socketcan`); the loop ends at the kernel's EAGAIN (the
  one ``BlockingIOError`` per drain is how a non-blocking read says "queue empty"). The kernel
  filters (:mod:`drivers.can_filters`) already keep other ids out.
- ``udp_multicast`` (:class:`UdpMulticastReader`): the same loop on the backend's UDP socket, each
  datagram ``msgpack``-unpacked (python-can 4.6.1 ``can/interfaces/udp_multicast/utils.py``: a map
  of the ``can.Message`` constructor's keyword arguments, ``data`` as bin) and checked exactly as
  ``Message(check=True)`` would (:func:`parse_udp_multicast`). That backend has no kernel filter, so
  the parser drops frames whose id no driver claims before anything else is built (counted in
  :attr:`DrainStats.filtered`); error frames always pass, as SocketCAN's error filter lets them.
- any other interface (``virtual`` in lockstep) keeps the generic ``recv`` path of the drivers.

A received frame is a :class:`RxFrame`: a preallocated slot with :class:`can.Message`'s field
names (what the drivers' ``_handle`` reads), whose ``data`` is a preallocated ``memoryview`` into
the receive buffer, valid until the next drain. Nothing is allocated per frame beyond what the
decode itself returns (msgpack's dict for udp_multicast).

:class:`RxDrain` is one bus: :meth:`RxDrain.drain` reads up to :data:`MAX_FRAMES_PER_DRAIN`
frames, hands them to the flight-log capture (one fixed-size record each into the recorder's
preallocated ring, time-stamped once per drain with the firmware clock), then routes each to the
driver whose filters claim its id (error frames to every driver; an unclaimed frame to the first
driver, counted as unknown there, as :mod:`drivers.bus_fanout` does).
"""

from __future__ import annotations

import socket
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import can

from drivers.bus_wrapper import ForwardingBus
from drivers.can_wire import (
    CAN_MTU,
    CANFD_MTU,
    FD_MAX_LEN,
    UNCLAIMED,
    RxFrame,
    decode_udp,
    message_tuple,
    parse_socketcan,
    slot_views,
)
from drivers.canid import CAN_ERR_FLAG, STANDARD_ID_MAX
from drivers.errors import ProtocolError

__all__ = ["CANFD_MTU", "CAN_MTU", "FD_MAX_LEN", "MAX_FRAMES_PER_DRAIN", "DrainStats", "IoMeter", "RxDrain",
           "RxFrame", "SocketcanReader", "UdpMulticastReader", "decode_udp", "fast_reader", "message_tuple",
           "parse_socketcan", "recording_tap", "slot_views"]

MAX_FRAMES_PER_DRAIN = 512      # per bus per cycle: a flooded bus cannot stall the loop
MAX_RECV_ERRORS_PER_DRAIN = 32  # receive failures per drain before it waits for the next cycle
UDP_MAX_DATAGRAM = 4096         # python-can's GeneralPurposeUdpMulticastBus.max_buffer


class FrameSink(Protocol):
    """What a drain hands frames to (:class:`drivers.can_driver.CanAxesDriver`)."""

    def take_frame(self, msg: RxFrame, now_ns: int) -> None: ...

    def note_receive_error(self, what: str, exc: Exception) -> None: ...


class FrameRecorder(Protocol):
    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None: ...


class IoMeter:
    """Time (ns) the flight-log capture took, summed by every tap that shares this meter (the drains,
    :class:`drivers.tap.RecordingBus` sends, the MAVLink tap); the step reads it before and after
    each of its parts to report the capture apart."""

    __slots__ = ("capture_ns",)

    def __init__(self) -> None:
        self.capture_ns = 0


# ----------------------------------------------------------------- readers ---
class DrainStats:
    """Counters of one bus's drain (updated in place)."""

    __slots__ = ("drains", "errors", "filtered", "frames", "last_error", "last_frames")

    def __init__(self) -> None:
        self.drains = 0
        self.frames = 0          # frames handed to the drivers
        self.last_frames = 0     # of the latest drain
        self.filtered = 0        # udp_multicast: dropped by the id filter (no kernel filter there)
        self.errors = 0          # datagrams that are not frames, failed reads
        self.last_error = ""


class SocketcanReader:
    """Reads python-can's SocketCAN socket directly (see the module docstring)."""

    kind = "socketcan"

    def __init__(self, sock: socket.socket, capacity: int) -> None:
        self._recv_into = sock.recv_into
        self._buf = bytearray(CANFD_MTU * capacity)
        mv = memoryview(self._buf)
        self._slots = [mv[k * CANFD_MTU:(k + 1) * CANFD_MTU] for k in range(capacity)]
        self._data = [slot_views(self._buf, k * CANFD_MTU + 8, FD_MAX_LEN) for k in range(capacity)]

    def read(self, frames: list[RxFrame], limit: int, stats: DrainStats,
             on_error: Callable[[str, Exception], None]) -> int:
        recv_into, slots, data, buf = self._recv_into, self._slots, self._data, self._buf
        n = 0
        errors = 0
        while n < limit:
            try:
                nbytes = recv_into(slots[n], CANFD_MTU, socket.MSG_DONTWAIT)
                if nbytes != CAN_MTU and nbytes != CANFD_MTU:
                    raise ProtocolError(f"SocketCAN read of {nbytes} bytes "
                                        f"(expected {CAN_MTU} or {CANFD_MTU})")
                parse_socketcan(buf, n * CANFD_MTU, nbytes, frames[n], data[n])
            except BlockingIOError:       # the kernel's EAGAIN: the queue is empty
                break
            # e.g. ENETDOWN from the read (counted, as the generic path's recv error), or a frame
            # python-can would refuse; only the read raises OSError, only the decode ProtocolError
            except (OSError, ProtocolError) as exc:
                errors += 1
                stats.errors += 1
                on_error("receive", exc)
                if errors >= MAX_RECV_ERRORS_PER_DRAIN:
                    break
                continue
            n += 1
        return n


class UdpMulticastReader:
    """Reads python-can's udp_multicast socket directly (see the module docstring)."""

    kind = "udp_multicast"

    def __init__(self, sock: socket.socket, capacity: int, fd: bool) -> None:
        import msgpack

        self._unpackb = msgpack.unpackb
        self._recv_into = sock.recv_into
        self._dgram = bytearray(UDP_MAX_DATAGRAM)
        self._dview = memoryview(self._dgram)
        self._store = [bytearray(FD_MAX_LEN) for _ in range(capacity)]
        self._views = [slot_views(b, 0, FD_MAX_LEN) for b in self._store]
        self._fd = fd
        self.accept: Sequence[int] | None = None

    def read(self, frames: list[RxFrame], limit: int, stats: DrainStats,
             on_error: Callable[[str, Exception], None]) -> int:
        recv_into, dview, unpackb, accept = self._recv_into, self._dview, self._unpackb, self.accept
        store, views = self._store, self._views
        n = 0
        errors = 0
        while n < limit:
            try:
                nbytes = recv_into(self._dgram, UDP_MAX_DATAGRAM, socket.MSG_DONTWAIT)
            except BlockingIOError:       # the kernel's EAGAIN: the queue is empty
                break
            except OSError as exc:
                nbytes = -1
                err: Exception = exc
            else:
                try:
                    ok = decode_udp(self._dgram, nbytes, dview, unpackb, frames[n], store[n], views[n],
                                    accept)
                except ProtocolError as exc:
                    nbytes = -1
                    err = exc
                else:
                    if ok and (self._fd or not frames[n].is_fd):
                        n += 1
                    else:
                        stats.filtered += 1
                    continue
            errors += 1
            stats.errors += 1
            on_error("receive", err)
            if errors >= MAX_RECV_ERRORS_PER_DRAIN:
                break
        return n


Reader = SocketcanReader | UdpMulticastReader


def _chain(bus: can.BusABC) -> tuple[list[can.BusABC], can.BusABC]:
    """(the wrappers from the outside in, the backend bus)."""
    wrappers: list[can.BusABC] = []
    inner = bus
    while isinstance(inner, ForwardingBus):
        wrappers.append(inner)
        inner = inner.wrapped
    return wrappers, inner


def fast_reader(bus: can.BusABC, capacity: int = MAX_FRAMES_PER_DRAIN) -> Reader | None:
    """The direct reader for ``bus``'s backend, or None where the generic ``recv`` must stay: another
    interface, or a wrapper in front of the backend that does something with received frames (its
    own ``recv``) other than the flight-log tap (:class:`drivers.tap.RecordingBus`, whose capture
    the drain takes over)."""
    from drivers.tap import RecordingBus

    wrappers, inner = _chain(bus)
    for w in wrappers:
        if not isinstance(w, RecordingBus) and type(w).recv is not ForwardingBus.recv:
            return None
    name = type(inner).__name__
    if name == "SocketcanBus":
        sock = getattr(inner, "socket", None)
        if isinstance(sock, socket.socket) and sock.gettimeout() in (None, 0.0):
            return SocketcanReader(sock, capacity)
    elif name == "UdpMulticastBus":
        sock = getattr(getattr(inner, "_multicast", None), "_socket", None)
        if isinstance(sock, socket.socket) and sock.gettimeout() in (None, 0.0):
            return UdpMulticastReader(sock, capacity, inner.protocol is can.CanProtocol.CAN_FD)
    return None


def recording_tap(bus: can.BusABC) -> tuple[Callable[[], int], FrameRecorder] | None:
    """(clock, recorder) of the :class:`drivers.tap.RecordingBus` in front of ``bus``, if any."""
    from drivers.tap import RecordingBus

    for w in _chain(bus)[0]:
        if isinstance(w, RecordingBus):
            return w.now_ns, w.recorder
    return None


# ------------------------------------------------------------------- drain ---
class RxDrain:
    """One bus's receive: read once per cycle, capture, route to the drivers (module docstring).

    ``routes``: per driver, the 11-bit ids it claims (python-can filter semantics resolved by
    :func:`drivers.bus_fanout.filter_ids`). ``tap``: the flight-log recorder and its clock.
    ``meter``: where the capture's cost is added (ns), so the step can report it apart.
    ``own_ids``: the 11-bit ids the drivers send on this bus (udp_multicast: not received back)."""

    def __init__(self, name: str, reader: Reader, sinks: Sequence[FrameSink], routes: Sequence[Sequence[int]],
                 tap: tuple[Callable[[], int], FrameRecorder] | None = None,
                 meter: IoMeter | None = None, capacity: int = MAX_FRAMES_PER_DRAIN,
                 own_ids: Sequence[int] = ()) -> None:
        self.name = name
        self.reader = reader
        self.sinks = tuple(sinks)
        self.stats = DrainStats()
        self.capacity = capacity
        self._frames = [RxFrame() for _ in range(capacity)]
        route = [UNCLAIMED] * (STANDARD_ID_MAX + 1)
        for k, ids in enumerate(routes):
            for i in ids:
                route[i] = k
        self._route = route
        if isinstance(reader, UdpMulticastReader):
            # no kernel filter on that backend: the parser's. It also drops the ids this firmware
            # sends itself (``own_ids``): multicast loops every datagram back to its sender, where a
            # SocketCAN socket never receives its own frames
            accept = list(route)
            for i in own_ids:
                if 0 <= i <= STANDARD_ID_MAX:
                    accept[i] = UNCLAIMED
            reader.accept = accept
        self._now_ns: Callable[[], int] | None = tap[0] if tap is not None else None
        self._record: Callable[[int, str, int, bytes, bool], None] | None = \
            tap[1].can_frame if tap is not None else None
        self.meter = meter
        self._on_error = self.sinks[0].note_receive_error if self.sinks else _ignore

    def drain(self, now_ns: int) -> int:
        """Read what the bus holds (≤ capacity frames), capture it, route it; the frame count."""
        st = self.stats
        frames = self._frames
        n = self.reader.read(frames, self.capacity, st, self._on_error)
        st.drains += 1
        st.last_frames = n
        st.frames += n
        if n == 0:
            return 0
        record = self._record
        if record is not None and self._now_ns is not None:
            t0 = time.perf_counter_ns()
            t = self._now_ns()
            name = self.name
            for k in range(n):
                f = frames[k]
                ident = f.arbitration_id | CAN_ERR_FLAG if f.is_error_frame else f.arbitration_id
                record(t, name, ident, f.data, True)  # type: ignore[arg-type]  # a view: the ring copies it
            m = self.meter
            if m is not None:
                m.capture_ns += time.perf_counter_ns() - t0
        sinks, route = self.sinks, self._route
        for k in range(n):
            f = frames[k]
            if f.is_error_frame:
                for s in sinks:
                    s.take_frame(f, now_ns)
                continue
            a = f.arbitration_id
            j = UNCLAIMED if f.is_extended_id or a > STANDARD_ID_MAX else route[a]
            sinks[0 if j < 0 else j].take_frame(f, now_ns)
        return n


def _ignore(what: str, exc: Exception) -> None:
    return None


