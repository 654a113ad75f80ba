"""The MAVLink side of ``agro hil serve``: the autopilot at the other end of the firmware's ``imu.url``.

:func:`served_url` turns the firmware's connection string into the one the served autopilot
opens (pure, no I/O):

- ``udpin:H:P``  (the firmware listens on H:P)      → ``udpout:H:P`` (send to H:P, read the replies);
- ``udpout:H:P`` (the firmware sends to H:P)        → ``udpin:B:P``  (listen on port P; B = H for a
  loopback H, else 0.0.0.0), replying to whoever spoke;
- a serial device (``/dev/ttyUSB0[,baud]``, ``serial:…``) → the same device: the other end of a
  null-modem or USB-serial cable is a different device node on the serving PC, so ``--mavlink``
  names it.

:class:`Autopilot` is the :class:`~hil.robot.imu_sim.ImuSimulator` (streams, SET_MESSAGE_INTERVAL →
COMMAND_ACK for every COMMAND_LONG) plus a 1 Hz HEARTBEAT and the ground station's
COMPONENT_ARM_DISARM it sends before each throw. Both go through the simulator's send queue, so
the link stays in sequence-number order even with the scenario's IMU latency. Everything the
scenario's ``[imu]`` asks of the simulator holds here too: TIMESYNC answers (ts1 is the firmware's
CLOCK_MONOTONIC: ``wire_clock_offset_ns`` is set to the serve loop's start), a slow start-up
(``interval_ignore_ms`` / ``interval_apply_delay_ms``), a start-up backlog, stray datagrams.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink_link import MavlinkTransport, PymavlinkTransport
from firmware_py.errors import ConfigError
from hil.robot.imu_sim import ImuSimConfig, ImuSimulator

HEARTBEAT_PERIOD_NS = 1_000_000_000


def served_url(firmware_url: str) -> str:
    """The autopilot's end of the firmware's ``imu.url`` (see the module docstring)."""
    url = firmware_url.strip()
    for scheme, other in (("udpin:", "udpout:"), ("udpout:", "udpin:")):
        if url.startswith(scheme):
            host, sep, port = url[len(scheme):].rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise ConfigError(f"imu.url: expected '{scheme}HOST:PORT', found {firmware_url!r}")
            if other == "udpin:" and not host.startswith("127."):
                host = "0.0.0.0"
            return f"{other}{host}:{port}"
    if url.startswith(("tcp:", "tcpin:", "udp:", "udpbcast:")):
        raise ConfigError(f"imu.url: agro hil serve serves udpin:, udpout: and serial links, found "
                          f"{firmware_url!r} (give the autopilot's end with --mavlink)")
    if not url:
        raise ConfigError("imu.url: empty connection string")
    return url                    # a serial device


class CountingTransport(MavlinkTransport):
    """A transport that counts the bytes it read (did the firmware say anything at all?)."""

    def __init__(self, inner: MavlinkTransport) -> None:
        self.inner = inner
        self.bytes_received = 0

    def open(self) -> None:
        self.inner.open()

    def read(self) -> bytes:
        data = self.inner.read()
        self.bytes_received += len(data)
        return data

    def write(self, data: bytes) -> None:
        self.inner.write(data)

    def close(self) -> None:
        self.inner.close()


class Autopilot(ImuSimulator):
    """The simulated autopilot (IMU streams) plus HEARTBEAT and a GCS's arm command."""

    def __init__(self, transport: MavlinkTransport, cfg: ImuSimConfig) -> None:
        super().__init__(transport, cfg)
        self.heartbeats_sent = 0
        self.arm_commands_sent = 0
        self._next_served_heartbeat_ns = 0

    @classmethod
    def open_url(cls, url: str, cfg: ImuSimConfig, baud: int) -> Autopilot:
        """The autopilot on ``url`` (the served end, see :func:`served_url`), opened."""
        transport = PymavlinkTransport(url, baud, source_system=cfg.system_id,
                                       source_component=cfg.component_id)
        transport.open()
        return cls(CountingTransport(transport), cfg)

    def heartbeat_due(self, now_ns: int) -> None:
        """Queue a HEARTBEAT (MAV_TYPE_QUADROTOR, generic autopilot, active) once a second."""
        if now_ns < self._next_served_heartbeat_ns:
            return
        self._next_served_heartbeat_ns = now_ns + HEARTBEAT_PERIOD_NS
        hb = self.codec.mav.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                             0, 0, mavlink2.MAV_STATE_ACTIVE)
        self._queue.append((now_ns, self.codec.encode(hb)))
        self.heartbeats_sent += 1

    def send_arm(self, now_ns: int) -> None:
        """COMMAND_LONG MAV_CMD_COMPONENT_ARM_DISARM (param1 = 1) to every system/component."""
        cmd = self.codec.mav.command_long_encode(0, 0, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
        self._queue.append((now_ns, self.codec.encode(cmd)))
        self.arm_commands_sent += 1

    @property
    def bytes_received(self) -> int:
        t = self.transport
        return t.bytes_received if isinstance(t, CountingTransport) else 0

    @property
    def stream_requested(self) -> bool:
        """True once the firmware sent a COMMAND_LONG addressed to us (its stream requests)."""
        return self.stats.commands > 0

    def close(self) -> None:
        self.transport.close()
