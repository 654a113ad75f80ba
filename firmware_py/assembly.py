"""Build a :class:`~firmware_py.firmware.Firmware` from the config: buses, drivers, IMU, law.

``build_firmware(cfg, clock)`` on the robot opens every ``[[can.bus]]`` that carries a
motor with :func:`drivers.can_bus.open_bus`, groups the motors per (bus, protocol) into
one driver each, built by the protocol's registered object (:data:`drivers.protocols.PROTOCOLS`;
config order within a group), builds a :class:`~drivers.mavlink_imu.MavlinkImu` from ``[imu]`` and the law
named by ``control.law``. The HIL passes its own virtual ``buses`` and a MemoryLink-backed
``imu`` instead. A bus that carries both protocols gets one :class:`drivers.bus_fanout.BusFanout`:
each of its drivers reads its own view, filtered by its protocol
(:func:`drivers.protocols.rx_filters`); a bus with one driver is handed to it as it is.

On SocketCAN buses opened here, each driver's kernel receive filters are installed
(:mod:`drivers.can_filters`, each protocol's ``kernel_filters``): only frames of the configured
node ids (ODrive) or the master id (MIT) reach the firmware, and the recorder.

With a ``recorder``, every bus is wrapped in :class:`drivers.tap.RecordingBus` (CAN frames
time-stamped with the firmware clock) and a MavlinkImu built here taps its raw frames into
``recorder.mavlink``. Buses opened here are shut down by ``Firmware.shutdown``.
"""

from __future__ import annotations

import contextlib
from collections import Counter
from collections.abc import Mapping
from typing import Any

import can

from drivers import can_filters, protocols
from drivers.bus_fanout import BusFanout
from drivers.can_bus import open_bus
from drivers.can_driver import CanAxesDriver
from drivers.imu import ImuSource
from drivers.mavlink_imu import MavlinkImu
from drivers.motor import MotorDriver
from drivers.tap import RecordingBus
from firmware_py.clock import Clock
from firmware_py.config import Config, MotorConfig
from firmware_py.control import AttitudeLaw, make_law
from firmware_py.errors import ConfigError
from firmware_py.firmware import Firmware
from firmware_py.telemetry import Recorder


def motor_groups(cfg: Config) -> dict[tuple[str, str], list[MotorConfig]]:
    """Motors grouped per (bus name, protocol), in config order: one driver per group."""
    groups: dict[tuple[str, str], list[MotorConfig]] = {}
    for m in cfg.motors:
        groups.setdefault((m.bus, m.protocol), []).append(m)
    return groups


def make_driver(protocol: str, bus: can.BusABC, motors: list[MotorConfig], cfg: Config) -> MotorDriver:
    """The driver for one (bus, protocol) group, built by the registered protocol."""
    p = protocols.PROTOCOLS.get(protocol)
    if p is None:
        raise ConfigError(f"motor {motors[0].name!r}: unknown protocol {protocol!r} "
                          f"(registered: {', '.join(protocols.PROTOCOLS)})")
    return p.make_driver(bus, motors, cfg.can)


def install_receive_filters(bus_map: Mapping[str, can.BusABC], drivers: list[MotorDriver]) -> None:
    """Per bus, the union of its drivers' kernel receive filters (SocketCAN buses only)."""
    per_bus: dict[str, list[dict[str, int | bool]]] = {}
    for d in drivers:
        if not isinstance(d, CanAxesDriver):
            continue
        filters = protocols.of(d.motors[0]).kernel_filters(d.motors)
        per_bus.setdefault(d.bus_name, []).extend(filters)
    for name, filters in per_bus.items():
        can_filters.install(bus_map[name], filters)


def open_buses(cfg: Config) -> dict[str, can.BusABC]:
    """Open every configured bus that carries a motor; on failure close what was opened and raise."""
    used = {m.bus for m in cfg.motors}
    opened: dict[str, can.BusABC] = {}
    try:
        for b in cfg.can.buses:
            if b.name in used:
                opened[b.name] = open_bus(b.uri, b.bitrate)
    except BaseException:
        for bus in opened.values():
            with contextlib.suppress(Exception):
                bus.shutdown()
        raise
    return opened


def build_firmware(cfg: Config, clock: Clock, *, buses: Mapping[str, can.BusABC] | None = None,
                   imu: ImuSource | None = None, recorder: Recorder | None = None,
                   law: AttitudeLaw | str | None = None, **firmware_kw: Any) -> Firmware:
    """Wire config → buses → drivers → IMU → law → Firmware (see the module docstring).

    ``law``: an AttitudeLaw, a registry name, or None for ``cfg.control.law``.
    ``firmware_kw``: passed to :class:`Firmware` (e.g. ``manage_gc``, ``telemetry_thread``).
    """
    the_law = make_law(law if isinstance(law, str) else cfg.control.law, cfg) \
        if law is None or isinstance(law, str) else law
    owned = buses is None
    bus_map: dict[str, can.BusABC] = open_buses(cfg) if buses is None else dict(buses)
    closers = [bus.shutdown for bus in bus_map.values()] if owned else []
    try:
        if recorder is not None:
            bus_map = {name: RecordingBus(bus, name, clock.now_ns, recorder) for name, bus in bus_map.items()}
        groups = motor_groups(cfg)
        drivers: list[MotorDriver] = []
        for (bus_name, _protocol), motors in groups.items():
            if bus_name not in bus_map:
                raise ConfigError(f"motor {motors[0].name!r}: bus {bus_name!r} was not provided "
                                  f"(have: {', '.join(sorted(bus_map)) or 'none'})")
        per_bus = Counter(b for b, _p in groups)
        fanouts = {name: BusFanout(bus_map[name], name) for name, n in per_bus.items() if n > 1}
        for (bus_name, protocol), motors in groups.items():
            fan = fanouts.get(bus_name)
            bus = bus_map[bus_name] if fan is None else \
                fan.view(f"{protocol} driver", protocols.rx_filters(protocol, motors))
            drivers.append(make_driver(protocol, bus, motors, cfg))
        if owned:
            install_receive_filters(bus_map, drivers)
        if imu is None:
            imu = MavlinkImu(cfg.imu, tap=recorder.mavlink if recorder is not None else None)
        fw = Firmware(cfg, imu, drivers, clock, the_law, recorder, **firmware_kw)
    except BaseException:
        for close in closers:
            with contextlib.suppress(Exception):
                close()
        raise
    fw.on_shutdown.extend(closers)
    return fw
