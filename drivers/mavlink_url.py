"""What a pymavlink connection string says about a serial port, without importing pymavlink."""

from __future__ import annotations

_NETWORK_SCHEMES = ("udp", "udpin", "udpout", "udpbcast", "mcast", "tcp", "tcpin")


def url_baud(url: str) -> int | None:
    """The baud a serial device URL carries after its comma (``/dev/ttyUSB0,57600`` → 57600, also
    with a ``serial:`` prefix): pymavlink opens the port at that rate whatever its ``baud=``
    argument says. None for a network URL or a device without ``,BAUD``.

    >>> url_baud("/dev/ttyUSB0,57600"), url_baud("/dev/ttyUSB0"), url_baud("udpin:0.0.0.0:14550")
    (57600, None, None)
    """
    if url.split(":", 1)[0].lower() in _NETWORK_SCHEMES:
        return None
    device = url[len("serial:"):] if url.startswith("serial:") else url
    _dev, sep, baud = device.partition(",")
    return int(baud) if sep and baud.isdigit() else None
