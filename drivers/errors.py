"""Exception tree of the I/O layer (and, re-exported by :mod:`firmware_py.errors`, of the firmware).

python-can style: the layer that talks to the hardware owns its errors, and the layers above
catch them by these classes. Every error inherits a built-in so callers can catch it the
ordinary way (``except ValueError``) while the software can tell its own faults apart.
"""

from __future__ import annotations

__all__ = ["AgroError", "BusError", "ConfigError", "LogFormatError", "ProtocolError", "SensorError"]


class AgroError(Exception):
    """Base of every error the AGRO software raises on purpose."""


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
