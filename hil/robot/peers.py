"""The simulated peer of each motor protocol, registered under the protocol's name.

:data:`drivers.protocols.PROTOCOLS` answers what the firmware and the tools ask about a
protocol; the drive simulators live here, above the firmware (the layer rule: drivers never
import hil), in :data:`PEERS` keyed by the same names. A protocol without a peer here can
be flown on real hardware but not in the HIL (:func:`peer` says so in one line).

A peer builds the simulated drives of one (bus, protocol) group, each with the motors it
answers for in axis order, and tells the rig how its feedback is scaled:
``set_feedback(i, motor rad / rad_per_unit, motor rad/s / rad_per_unit)``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import can

from drivers.errors import ConfigError
from drivers.mit import DEFAULT_MASTER_ID as MIT_MASTER_ID
from drivers.mit import MIT, MitRanges
from drivers.odrive import CANSIMPLE
from drivers.protocols import PROTOCOLS
from drivers.specs import MotorConfig
from hil.robot.mit_sim import SimMit
from hil.robot.odrive_sim import SimOdrive

SimDrive = SimOdrive | SimMit
PortFactory = Callable[[], can.BusABC]
Built = list[tuple[SimDrive, list[MotorConfig]]]     # each simulator with its motors, in axis order


@dataclass(frozen=True)
class PeerOptions:
    """What the scenario and the command line set for the simulated drives."""

    heartbeat_rate_hz: float
    encoder_rate_hz: float
    watchdog_ms: float = 100.0
    absolute_encoders: bool = True


@dataclass(frozen=True)
class Peer:
    """The simulated peer of one protocol."""

    name: str
    build: Callable[[PortFactory, Sequence[MotorConfig], PeerOptions], Built]
    drives: Callable[[Sequence[MotorConfig]], int]    # how many simulators ``build`` makes
    rad_per_unit: float          # motor rad per unit of the simulator's feedback (ODrive: turns)
    id_label: str                # how serve's messages name a drive's id ("node", "motor id")
    not_started_text: str        # what a drive the firmware never started was not told to do


def _odrive_peers(port: PortFactory, motors: Sequence[MotorConfig], opt: PeerOptions) -> Built:
    """One SimOdrive per bus, every ODrive node of it (config order)."""
    sim = SimOdrive(port(), [m.node_id for m in motors], heartbeat_rate_hz=opt.heartbeat_rate_hz,
                    encoder_rate_hz=opt.encoder_rate_hz, watchdog_ms=opt.watchdog_ms,
                    absolute_encoder=opt.absolute_encoders)
    return [(sim, list(motors))]


def _mit_peers(port: PortFactory, motors: Sequence[MotorConfig], opt: PeerOptions) -> Built:
    """One SimMit per AK motor (each has its own encoding ranges)."""
    return [(SimMit(port(), [m.node_id], MitRanges(m.mit_p_max_rad, m.mit_v_max_rad_s, m.mit_t_max_nm),
                    master_id=MIT_MASTER_ID), [m]) for m in motors]


PEERS: dict[str, Peer] = {p.name: p for p in (
    Peer(CANSIMPLE.name, _odrive_peers, lambda motors: 1, 2.0 * math.pi, "node",
         "never commanded to closed loop"),
    Peer(MIT.name, _mit_peers, len, 1.0, "motor id", "never put in motor mode"),
)}


def peer(name: str) -> Peer:
    """The simulated peer of protocol ``name``; ConfigError when the HIL has none."""
    p = PEERS.get(name)
    if p is None:
        known = ", ".join(n for n in PROTOCOLS if n in PEERS)
        raise ConfigError(f"motor protocol {name!r} has no simulated peer in the HIL "
                          f"(hil.robot.peers: {known})")
    return p
