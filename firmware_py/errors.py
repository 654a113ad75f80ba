"""Exception tree of the firmware.

The classes live in :mod:`drivers.errors` (the I/O layer owns its errors, as in python-can)
and are the same objects here, so ``except AgroError`` / ``except ConfigError`` written
against this module catches what the drivers raise. Every error inherits a built-in so
callers can catch it the ordinary way (``except ValueError``).
"""

from __future__ import annotations

from drivers.errors import AgroError, BusError, ConfigError, LogFormatError, ProtocolError, SensorError

__all__ = ["AgroError", "BusError", "ConfigError", "LogFormatError", "ProtocolError", "SensorError"]
