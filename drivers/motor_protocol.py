"""What a motor protocol answers, as one object (python-can's interface classes, one per backend).

Every question the tools ask about a frame or a motor of a protocol is a method of
:class:`MotorProtocol`; one instance per protocol is registered by name in
:data:`drivers.protocols.PROTOCOLS` (``[[motor]] protocol = NAME``). Nothing outside the
protocol's own package and that registry compares protocol names.

=========================  =====================================================
question                   method
=========================  =====================================================
which frame is the torque  :meth:`torque_command_id`, :meth:`is_torque_command`,
command, its torque        :meth:`motor_torque_nm`, :meth:`is_zero_torque`
which motor a frame is of  :meth:`frame_node`, :meth:`is_driver_frame`, :meth:`is_host_command`
receive filters            :meth:`rx_filters` (bus fan-out), :meth:`kernel_filters`
ids a bus must not share   :meth:`claimed_ids`, :meth:`claim_text`
bus load                   :meth:`bus_streams` (message, rate, data bytes per motor)
replay                     :meth:`message_name`, :meth:`decode` (None: the DBC decodes it)
limits it cannot honour    :meth:`limit_problems`
its driver                 :meth:`make_driver`
=========================  =====================================================

The simulated peer of a protocol (the HIL's drive simulator) lives above the drivers, in
:data:`hil.robot.peers.PEERS`, keyed by the same name.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, NamedTuple

import can

from drivers.motor import MotorDriver
from drivers.specs import CanConfig, MotorConfig


class FrameDecode(NamedTuple):
    """A frame as the replay shows it: message name, node, motor name, signals, error ('' = ok)."""

    message: str
    node: int | None
    motor: str
    signals: dict[str, Any]
    error: str


class MotorProtocol(ABC):
    """One motor protocol (stateless: every method is a pure function of its arguments)."""

    #: the ``[[motor]] protocol`` value it is registered under
    name: str
    #: what to call it in messages ("ODrive CANSimple")
    title: str
    #: what to call one of its motors ("ODrive", "AK motor")
    short: str
    #: how a fault message names a motor's id ("node", "MIT id")
    id_label: str
    #: True when config/agro.dbc describes its frames (the replay decodes them with cantools)
    dbc_decoded: bool = False

    # ------------------------------------------------------------ torque command ---
    @abstractmethod
    def torque_command_id(self, node_id: int) -> int:
        """The frame id that carries the torque command to ``node_id``."""

    @abstractmethod
    def is_torque_command(self, arb_id: int, data: bytes | bytearray) -> bool:
        """True when a frame sent on the motor's torque command id is a torque command."""

    @abstractmethod
    def motor_torque_nm(self, motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> float:
        """Motor-side torque of a torque command; ProtocolError when it does not decode."""

    @abstractmethod
    def is_zero_torque(self, motor: MotorConfig, arb_id: int, data: bytes | bytearray) -> bool:
        """True for the torque command the driver sends for no torque."""

    def zero_torque_output_nm(self, motor: MotorConfig) -> float:
        """The largest |output torque| the driver's zero command can decode to (0: exact zero)."""
        return 0.0

    # ------------------------------------------------------------------- frames ---
    @abstractmethod
    def frame_node(self, arb_id: int, data: bytes | bytearray, is_rx: bool) -> int | None:
        """The node / motor id a frame of this protocol belongs to (sent by the host when not
        ``is_rx``), None when it names none. ``data`` may be empty (a failed send's id only)."""

    @abstractmethod
    def is_driver_frame(self, arb_id: int, data: bytes | bytearray) -> bool:
        """True for a frame this protocol's driver sends or reads, whichever direction (logs do not
        always record it): what tells two protocols apart on an id both could use."""

    @abstractmethod
    def is_host_command(self, arb_id: int, data: bytes | bytearray) -> bool:
        """True for a frame only the host (the firmware) sends: a command, not a drive's answer."""

    @abstractmethod
    def message_name(self, arb_id: int, data: bytes | bytearray) -> str:
        """A short name of the frame ('Set_Input_Torque', 'MIT command', ...)."""

    def dbc_frame_id(self, arb_id: int) -> int:
        """The frame id the DBC declares this frame under (a :attr:`dbc_decoded` protocol whose DBC
        declares each message once, e.g. CANSimple's at node 0: the command)."""
        return arb_id

    def decode(self, motors: Sequence[MotorConfig], arb_id: int, data: bytes | bytearray,
               is_rx: bool) -> FrameDecode | None:
        """The frame decoded for the replay when it is one of ``motors``' (this protocol, one bus);
        None when it is not (or, for a :attr:`dbc_decoded` protocol, always: the DBC decodes it)."""
        return None

    # ------------------------------------------------------------- bus sharing ---
    @abstractmethod
    def rx_filters(self, motors: Sequence[MotorConfig]) -> list[dict[str, int | bool]]:
        """python-can filters for what the driver of ``motors`` receives from a shared bus."""

    def kernel_filters(self, motors: Sequence[MotorConfig]) -> list[dict[str, int | bool]]:
        """SocketCAN filters of the driver's own socket (default: :meth:`rx_filters`)."""
        return self.rx_filters(motors)

    @abstractmethod
    def claimed_ids(self, motors: Sequence[MotorConfig]) -> set[int]:
        """Every 11-bit frame id ``motors`` (or their replies) use: another protocol sharing the bus
        must use none of them."""

    @abstractmethod
    def claim_text(self, motors: Sequence[MotorConfig], ids: set[int]) -> str:
        """What uses ``ids`` (some of :meth:`claimed_ids`): a motor first ("AK motor 'steer1'
        (MIT id 3)"), else what else of the protocol does."""

    # ---------------------------------------------------------------- bus load ---
    @abstractmethod
    def bus_streams(self, control_rate_hz: float, feedback_rate_hz: float,
                    heartbeat_rate_hz: float) -> tuple[tuple[str, float, int], ...]:
        """The periodic frames one motor puts on its bus: (message, rate Hz, data bytes)."""

    def limit_problems(self, motor: MotorConfig) -> list[str]:
        """One line per configured limit the protocol cannot encode."""
        return []

    # ------------------------------------------------------------------- driver ---
    @abstractmethod
    def make_driver(self, bus: can.BusABC, motors: Sequence[MotorConfig], can_cfg: CanConfig
                    ) -> MotorDriver:
        """The driver of ``motors`` (this protocol, one bus)."""
