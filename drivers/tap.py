"""A CAN bus wrapper that records every frame sent and received.

:class:`RecordingBus` wraps any :class:`can.BusABC` and behaves exactly like it, but
every successful ``send`` and every ``recv`` that returns a frame is also handed to a
:class:`Recorder` as ``can_frame(t_ns, bus_name, arbitration_id, data, is_rx)``.

The time stamp is the *firmware clock* (``now_ns()``, the loop's injected clock:
CLOCK_MONOTONIC on the robot, the simulated clock in lockstep HIL and replay) at the
moment the frame was handed over, i.e. the moment the firmware consumed a received
frame or emitted a transmitted one. That is what a deterministic re-run needs: a frame
recorded at ``t`` was seen by the cycle that was running at ``t``.

The recorder call must be non-blocking (it copies into a preallocated ring); this
wrapper allocates nothing itself on the normal path.

Error frames and failed sends are inputs a re-run must see too, so they are recorded
the SocketCAN way, as error frames (``can_id`` with ``CAN_ERR_FLAG``, 29-bit, written by
candump as ``2000xxxx#...``):

* a received error frame (``msg.is_error_frame``): ``CAN_ERR_FLAG | class bits`` and its data;
* a ``send`` that raises: a *transmitted* error frame ``CAN_ERR_FLAG | CAN_ERR_TX_TIMEOUT``
  whose payload is the attempted frame id (u32 little-endian) and its first 4 data bytes;
  the exception is re-raised unchanged.
"""

from __future__ import annotations

import struct
import time
from collections.abc import Callable
from typing import Any, Protocol

import can

from drivers.bus_wrapper import ForwardingBus
from drivers.canid import CAN_ERR_FLAG, CAN_ERR_MASK, CAN_ERR_TX_TIMEOUT

__all__ = ["CAN_ERR_FLAG", "CAN_ERR_MASK", "CAN_ERR_TX_TIMEOUT", "FrameRecorder", "RecordingBus",
           "failed_send_payload", "parse_failed_send"]
_FAILED = struct.Struct("<I4s")


def failed_send_payload(arbitration_id: int, data: bytes | bytearray) -> bytes:
    """Payload of the error frame that records a failed send: id (u32 LE) + first 4 data bytes."""
    return _FAILED.pack(arbitration_id, bytes(data[:4]).ljust(4, b"\0"))


def parse_failed_send(payload: bytes) -> int:
    """The attempted frame id from a failed-send error frame's payload."""
    return int(_FAILED.unpack_from(payload.ljust(_FAILED.size, b"\0"))[0])


class FrameRecorder(Protocol):
    """The part of the firmware's Recorder protocol a bus tap needs."""

    def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None:
        ...


class RecordingBus(ForwardingBus):
    """``bus`` with every sent and received frame recorded under the name ``name``."""

    def __init__(self, bus: can.BusABC, name: str, now_ns: Callable[[], int],
                 recorder: FrameRecorder, meter: Any = None) -> None:
        super().__init__(bus, f"recording({getattr(bus, 'channel_info', name)})")
        self._name = name
        self._now_ns = now_ns
        self._recorder = recorder
        self._record = recorder.can_frame
        # ``meter.capture_ns`` (an attribute, e.g. drivers.can_rx's drain meter) accumulates what the
        # recording of sent frames costs, so the step can report the capture apart from the send
        self.meter = meter

    @property
    def name(self) -> str:
        return self._name

    @property
    def now_ns(self) -> Callable[[], int]:
        """The firmware clock the frames are stamped with."""
        return self._now_ns

    @property
    def recorder(self) -> FrameRecorder:
        return self._recorder

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._bus.send(msg, timeout)
        except BaseException:
            self._record(self._now_ns(), self._name, CAN_ERR_FLAG | CAN_ERR_TX_TIMEOUT,
                         failed_send_payload(msg.arbitration_id, msg.data), False)
            raise
        m = self.meter
        if m is None:
            # msg.data is a bytearray; the recorder copies it, so no bytes() copy here.
            self._record(self._now_ns(), self._name, msg.arbitration_id, msg.data, False)  # type: ignore[arg-type]
            return
        t0 = time.perf_counter_ns()
        self._record(self._now_ns(), self._name, msg.arbitration_id, msg.data, False)  # type: ignore[arg-type]
        m.capture_ns += time.perf_counter_ns() - t0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None:
            m = self.meter
            t0 = time.perf_counter_ns() if m is not None else 0
            ident = msg.arbitration_id | CAN_ERR_FLAG if msg.is_error_frame else msg.arbitration_id
            self._record(self._now_ns(), self._name, ident, msg.data, True)  # type: ignore[arg-type]
            if m is not None:
                m.capture_ns += time.perf_counter_ns() - t0
        return msg
