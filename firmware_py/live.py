"""Live view of a running firmware in Foxglove Studio (``agro run --foxglove PORT``).

A normal-priority daemon thread — never the 1 kHz loop — wakes ``rate_hz`` times a second,
copies the newest committed :class:`~firmware_py.telemetry.CycleRecord` of the firmware's
telemetry ring (:meth:`~firmware_py.telemetry.TelemetryRing.latest`) and logs it on
``/agro/telemetry`` (and each change of state on ``/agro/state``) through the foxglove-sdk
WebSocket server, with the same topics and fields as the flight's MCAP file
(:mod:`firmware_py.mcap_log`), so one Foxglove layout serves both. The step does no extra work:
the thread only reads what the step already wrote. A record copied while the loop rewrites
that slot can mix two cycles (its ``cycle`` field tells); for a view at 50 Hz that is
harmless, and it is the price of not touching the loop.

foxglove-sdk is an optional extra (``pip install -e '.[live]'``): without it ``--foxglove`` is
refused in one line before the run starts.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any

from firmware_py.errors import ConfigError
from firmware_py.state_machine import FaultCode, State
from firmware_py.telemetry import CycleRecord, TelemetryRing

DEFAULT_RATE_HZ = 50.0
TELEMETRY_TOPIC = "/agro/telemetry"
STATE_TOPIC = "/agro/state"


def flat_record(rec: CycleRecord) -> dict[str, Any]:
    """A cycle record as the telemetry.csv row / MCAP message: list fields split per index
    (``actuator_nm_0`` …), state and fault by name, non-finite numbers as None."""
    out: dict[str, Any] = {}
    for k, v in rec.as_dict().items():
        if isinstance(v, list):
            for i, x in enumerate(v):
                out[f"{k}_{i}"] = x if math.isfinite(x) else None
        elif isinstance(v, float):
            out[k] = v if math.isfinite(v) else None
        else:
            out[k] = v
    out["state"] = _name(State, out["state"])
    out["fault_code"] = _name(FaultCode, out["fault_code"])
    return out


def _name(enum: Any, v: Any) -> Any:
    try:
        return enum(v).name
    except ValueError:
        return v


def require_sdk() -> Any:
    """The foxglove module, or ConfigError (one line) when the extra is not installed."""
    try:
        import foxglove
    except ImportError as exc:
        raise ConfigError("--foxglove: foxglove-sdk is not installed (pip install -e '.[live]')") from exc
    return foxglove


class LiveView:
    """Publishes the newest telemetry record at ``rate_hz`` on foxglove channels of ``context``."""

    def __init__(self, ring: TelemetryRing, rate_hz: float = DEFAULT_RATE_HZ, context: Any = None) -> None:
        if not (0 < rate_hz <= 1000 and math.isfinite(rate_hz)):
            raise ConfigError(f"live view rate: expected 0 < Hz <= 1000, found {rate_hz!r}")
        fg = require_sdk()
        self.ring = ring
        self.period_s = 1.0 / rate_hz
        self.published = 0
        self._last_cycle = -1
        self._last_state: Any = None
        self._tel = fg.Channel(TELEMETRY_TOPIC, message_encoding="json", context=context)
        self._state = fg.Channel(STATE_TOPIC, message_encoding="json", context=context)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="agro-live", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def publish_once(self) -> bool:
        """Log the newest record if it is new; True when something was logged."""
        rec = self.ring.latest()
        if rec is None or rec.cycle == self._last_cycle:
            return False
        msg = flat_record(rec)
        self._last_cycle = msg["cycle"]
        t = max(0, int(msg["t_ns"]))
        self._tel.log(msg, log_time=t)
        if msg["state"] != self._last_state:
            self._state.log({"state": msg["state"], "fault": msg["fault_code"], "cycle": msg["cycle"]},
                            log_time=t)
            self._last_state = msg["state"]
        self.published += 1
        return True

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.publish_once()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(2.0)


def start_live_server(ring: TelemetryRing, port: int, rate_hz: float = DEFAULT_RATE_HZ,
                      host: str = "127.0.0.1") -> tuple[LiveView, Callable[[], None]]:
    """A foxglove WebSocket server on ``host:port`` and a started :class:`LiveView` feeding it;
    returns the view and the function that stops both."""
    fg = require_sdk()
    ctx = fg.Context()
    try:
        server = fg.start_server(name="agro", host=host, port=port, context=ctx)
    except Exception as exc:  # the SDK raises its own error types for a taken port
        raise ConfigError(f"--foxglove {port}: cannot start the WebSocket server: {exc}") from exc
    view = LiveView(ring, rate_hz, context=ctx)
    view.start()

    def stop() -> None:
        view.stop()
        server.stop()

    return view, stop
