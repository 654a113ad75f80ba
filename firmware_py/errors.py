"""Exception tree of the firmware.

Every error inherits a built-in so callers can catch it the ordinary way
(``except ValueError``) while the firmware can tell its own faults apart.
"""

from __future__ import annotations


class AgroError(Exception):
    """Base of every error the firmware raises on purpose."""


class ConfigError(AgroError, ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""


class ProtocolError(AgroError, ValueError):
    """A CAN frame or MAVLink message does not parse (garbage, wrong length, bad CRC)."""


class SensorError(AgroError, ValueError):
    """A sensor sample is invalid (NaN/inf, out of range, stale)."""


class BusError(AgroError, OSError):
    """A bus could not be opened, or sending/receiving on it failed (bus-off, no buffer)."""


class LogFormatError(AgroError, ValueError):
    """A recorded flight log is truncated, corrupt, or from another DBC."""
