"""The counters of a MAVLink IMU link (:class:`drivers.mavlink_imu.MavlinkImu` and its parts)."""

from __future__ import annotations

from drivers.imu import ImuStats


class MavlinkImuStats(ImuStats):
    """:class:`ImuStats` plus what only a MAVLink link has."""

    __slots__ = ("acks", "arm_commands", "duplicates", "foreign", "garbage", "heartbeats", "late",
                 "malformed", "parser_errors", "requests_sent", "stream_acks", "stream_nacks", "timesyncs",
                 "unlocked")

    def __init__(self) -> None:
        super().__init__()
        self.garbage = 0          # runs of bytes before a start marker
        self.malformed = 0        # bad flags / length
        self.parser_errors = 0    # unexpected exceptions inside pymavlink (parser reset)
        self.acks = 0             # COMMAND_ACKs received
        self.stream_acks = 0      # accepted SET_MESSAGE_INTERVAL
        self.stream_nacks = 0     # refused SET_MESSAGE_INTERVAL
        self.requests_sent = 0    # SET_MESSAGE_INTERVAL commands sent
        self.arm_commands = 0     # ARM_DISARM commands accepted from a GCS
        self.foreign = 0          # frames from a source that is not the autopilot (ignored)
        self.unlocked = 0         # sensor frames before the autopilot lock (imu.autopilot_system = 0)
        self.duplicates = 0       # repeated sequence numbers (dropped)
        self.late = 0             # older sequence numbers, reordered (dropped)
        self.heartbeats = 0       # HEARTBEATs from the autopilot
        self.timesyncs = 0        # TIMESYNC replies used for the clock offset

    def as_dict(self) -> dict[str, int]:
        d = {k: getattr(self, k) for k in ImuStats.__slots__}
        d.update({k: getattr(self, k) for k in MavlinkImuStats.__slots__})
        return d
