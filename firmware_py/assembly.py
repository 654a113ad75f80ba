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

Send path (``fast_tx``, default on): each CAN driver's torque frames go out prebuilt in the
backend's wire format (:func:`drivers.can_tx.torque_sender`, SocketCAN and udp_multicast).
Receive path (``fast_rx``, default on): a bus whose backend has a direct reader
(:func:`drivers.can_rx.fast_reader`: SocketCAN, udp_multicast, with nothing but the recording tap in
front) gets one :class:`drivers.can_rx.RxDrain` that reads it once per cycle and routes the frames
to its drivers by their protocol filters (no fan-out needed); other buses (virtual, or a wrapper
that overrides ``recv``) keep the drivers' generic ``recv``. The taps, the drains and the MAVLink
tap share one :class:`drivers.can_rx.IoMeter`, so the step reports the capture apart.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any

import can

from drivers import can_filters, protocols
from drivers.bus_fanout import BusFanout, filter_ids
from drivers.can_bus import open_bus
from drivers.can_driver import CanAxesDriver
from drivers.can_rx import IoMeter, RxDrain, fast_reader, recording_tap
from drivers.can_tx import torque_sender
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


def timed_tap(tap: Callable[[int, bytes], None], meter: IoMeter) -> Callable[[int, bytes], None]:
    """``tap`` with its cost added to ``meter.capture_ns``."""
    pc = time.perf_counter_ns

    def timed(t_ns: int, raw: bytes) -> None:
        t0 = pc()
        tap(t_ns, raw)
        meter.capture_ns += pc() - t0

    return timed


def build_firmware(cfg: Config, clock: Clock, *, buses: Mapping[str, can.BusABC] | None = None,
                   imu: ImuSource | None = None, recorder: Recorder | None = None,
                   law: AttitudeLaw | str | None = None, fast_rx: bool = True, fast_tx: bool = True,
                   **firmware_kw: Any) -> Firmware:
    """Wire config → buses → drivers → IMU → law → Firmware (see the module docstring).

    ``law``: an AttitudeLaw, a registry name, or None for ``cfg.control.law``.
    ``fast_rx``: drain SocketCAN / udp_multicast buses directly (:mod:`drivers.can_rx`); False keeps
    python-can's generic ``recv`` everywhere (the reference the fast path is compared with).
    ``fast_tx``: send the torque frames prebuilt in the backend's wire format (:mod:`drivers.can_tx`);
    False: python-can's ``send``.
    ``firmware_kw``: passed to :class:`Firmware` (e.g. ``manage_gc``, ``telemetry_thread``).
    """
    the_law = make_law(law if isinstance(law, str) else cfg.control.law, cfg) \
        if law is None or isinstance(law, str) else law
    owned = buses is None
    bus_map: dict[str, can.BusABC] = open_buses(cfg) if buses is None else dict(buses)
    closers = [bus.shutdown for bus in bus_map.values()] if owned else []
    meter = IoMeter()
    try:
        if recorder is not None:
            bus_map = {name: RecordingBus(bus, name, clock.now_ns, recorder, meter)
                       for name, bus in bus_map.items()}
        groups = motor_groups(cfg)
        drivers: list[MotorDriver] = []
        for (bus_name, _protocol), motors in groups.items():
            if bus_name not in bus_map:
                raise ConfigError(f"motor {motors[0].name!r}: bus {bus_name!r} was not provided "
                                  f"(have: {', '.join(sorted(bus_map)) or 'none'})")
        per_bus = Counter(b for b, _p in groups)
        readers = {name: fast_reader(bus_map[name]) for name in per_bus} if fast_rx else {}
        fanouts = {name: BusFanout(bus_map[name], name) for name, n in per_bus.items()
                   if n > 1 and readers.get(name) is None}
        sinks: dict[str, list[CanAxesDriver]] = {}
        routes: dict[str, list[list[int]]] = {}
        for (bus_name, protocol), motors in groups.items():
            fan = fanouts.get(bus_name)
            bus = bus_map[bus_name] if fan is None else \
                fan.view(f"{protocol} driver", protocols.rx_filters(protocol, motors))
            driver = make_driver(protocol, bus, motors, cfg)
            drivers.append(driver)
            if fast_tx and isinstance(driver, CanAxesDriver):
                driver.fast_tx = torque_sender(bus, driver._torque_msgs, meter)
            if readers.get(bus_name) is not None and isinstance(driver, CanAxesDriver):
                driver.external_rx = True
                sinks.setdefault(bus_name, []).append(driver)
                routes.setdefault(bus_name, []).append(filter_ids(protocols.rx_filters(protocol, motors)))
        drains = []
        for name, bus_sinks in sinks.items():
            reader = readers[name]
            assert reader is not None
            drains.append(RxDrain(name, reader, bus_sinks, routes[name], recording_tap(bus_map[name]), meter,
                                  own_ids=[i for d in bus_sinks for i in d.own_ids()]))
        if owned:
            install_receive_filters(bus_map, drivers)
        if imu is None:
            imu = MavlinkImu(cfg.imu, tap=None if recorder is None else timed_tap(recorder.mavlink, meter))
        fw = Firmware(cfg, imu, drivers, clock, the_law, recorder, rx_drains=drains, io_meter=meter,
                      **firmware_kw)
    except BaseException:
        for close in closers:
            with contextlib.suppress(Exception):
                close()
        raise
    fw.on_shutdown.extend(closers)
    return fw
