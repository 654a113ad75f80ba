"""``agro replay PATH``: decode a recorded flight, plot it, or re-run it on the firmware.

PATH is a flight directory (``flights/flight-…``), a directory of flights (the newest
is used) or one file of a flight (``can.log``, ``mavlink.tlog``, ``telemetry.csv``).

Exit status: 0 decoded (problems in the log are warnings on stderr, one line each, with
file and line/offset); with ``--rerun`` 0 when the re-run reproduces every recorded torque
frame and 1 when it does not; 2 when nothing could be read.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from drivers.flightlog_format import DEFAULT_DBC_PATH
from drivers.logreader import (
    SPLIT_BY_NODE,
    FlightLog,
    LogIssue,
    infer_direction,
    load_flight,
    map_channels,
    parse_bus_map,
)
from drivers.protocols import host_sent
from firmware_py.commands.common import (
    add_config_arg,
    any_output_file,
    finite_float,
    input_file,
    plot_file,
    print_json,
)
from firmware_py.config import Config, config_to_toml, load_config
from firmware_py.errors import ConfigError, LogFormatError
from firmware_py.replay import (
    FORMATS,
    Event,
    decode_flight,
    filter_events,
    flight_config,
    format_events,
    plot_flight,
)

MAX_ISSUE_LINES = 20


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("replay", help="decode, plot or re-run a recorded flight",
                       description="Decode a recorded flight (CAN frames -> signals with config/agro.dbc, "
                                   "MAVLink messages, state changes) as a timeline, plot it, or re-run it on "
                                   "the firmware and compare the torque frames.")
    p.add_argument("path", metavar="PATH", help="flight directory, directory of flights, or one log file")
    p.add_argument("--format", choices=FORMATS, default="table", help="timeline format (default: table)")
    p.add_argument("--node", action="append", default=[], metavar="N",
                   help="only frames of this node id or motor name (repeatable)")
    p.add_argument("--message", action="append", default=[], metavar="NAME",
                   help="only this CAN message / MAVLink type / STATE (repeatable, case-insensitive)")
    p.add_argument("--since", type=finite_float, default=None, metavar="S",
                   help="only events at or after S seconds from the start of the flight")
    p.add_argument("--until", type=finite_float, default=None, metavar="S",
                   help="only events at or before S seconds from the start of the flight")
    p.add_argument("--plot", metavar="FILE.png", default=None, type=plot_file,
                   help="also draw torques (commanded vs on the wire), attitude and state")
    p.add_argument("--rerun", action="store_true",
                   help="re-run the firmware on the recorded inputs and compare its torque frames")
    p.add_argument("--json", action="store_true",
                   help="with --rerun: one JSON object (frames, mismatches, first_mismatch, ...); "
                        "otherwise the same as --format json")
    p.add_argument("--export-config", metavar="FILE", default=None, type=any_output_file,
                   help="write the config recorded with the flight as TOML "
                        "(edit a gain, then --rerun --config FILE)")
    p.add_argument("--mcap", metavar="OUT.mcap", default=None,
                   help="write the whole flight as one MCAP file (Foxglove Studio, PlotJuggler) instead "
                        "of the timeline: telemetry, CAN raw and decoded, MAVLink, the config "
                        "(docs/flight-logs.md)")
    p.add_argument("--law", default=None, metavar="NAME", help="with --rerun: override the recorded law")
    p.add_argument("--bus-map", default=None, metavar="CH=BUS,...",
                   help="map the log's CAN channels to config buses, e.g. 0=can0,1=can1 or vcan0=can0 "
                        "(default: bus names as recorded, numeric channels in [[can.bus]] order); "
                        "CH=* splits channel CH across the buses by node id (done for candump's 'any')")
    p.add_argument("--dbc", default=str(DEFAULT_DBC_PATH), metavar="FILE", type=input_file,
                   help="CAN database (default: %(default)s)")
    add_config_arg(p)
    p.set_defaults(func=run)


def _warn(issues: Sequence[LogIssue]) -> None:
    for i in issues[:MAX_ISSUE_LINES]:
        print(f"agro replay: warning: {i}", file=sys.stderr)
    if len(issues) > MAX_ISSUE_LINES:
        print(f"agro replay: warning: ... and {len(issues) - MAX_ISSUE_LINES} more problems", file=sys.stderr)


def unmatched_nodes(events: Sequence[Event], nodes: Sequence[str]) -> list[str]:
    """The ``--node`` values no event of the flight matches (by node id or motor name)."""
    return [n for n in nodes if not filter_events(events, [n])]


def node_hint(events: Sequence[Event], node: str) -> str:
    """Why ``--node node`` matches nothing, and what the flight has instead."""
    ids = sorted({e.node for e in events if e.node is not None})
    names = sorted({e.motor for e in events if e.motor})
    what = ("no frame matches (node ids are integers 0..63 or motor names)"
            if node.lstrip("-").isdigit() and not node.isdigit() else "no frame matches")
    return (f"{what}; this flight has node ids {', '.join(map(str, ids)) or 'none'} and motors "
            f"{', '.join(names) or 'none'}")


def run(args: argparse.Namespace) -> int:
    try:
        return _run(args)
    except BrokenPipeError:
        # `agro replay ... | head`: the reader went away; that is not an error.
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - replaces the closed stdout
        return 0


def _bus_map(args: argparse.Namespace) -> dict[str, str] | None:
    if args.bus_map is None:
        return None
    try:
        return parse_bus_map(args.bus_map)
    except ValueError as exc:
        raise ConfigError(f"--bus-map: {exc}") from None


def _map_buses(log: FlightLog, cfg: Config | None, explicit: dict[str, str] | None) -> None:
    """Name the log's CAN channels after the config's buses (see :func:`drivers.logreader.map_channels`)."""
    if cfg is None:
        return
    names = [b.name for b in cfg.can.buses]
    if explicit:
        bad = sorted(b for b in explicit.values() if b not in names and b != SPLIT_BY_NODE)
        if bad:
            raise ConfigError(f"--bus-map: {bad[0]!r} is not a bus of {cfg.source} "
                              f"(buses: {', '.join(names)})")
    map_channels(log, [(b.name, b.uri) for b in cfg.can.buses], cfg.motors,
                 explicit)
    on_bus = {b.name: [m for m in cfg.motors if m.bus == b.name] for b in cfg.can.buses}
    infer_direction(log, lambda f: host_sent(on_bus.get(f.bus, cfg.motors), f.arbitration_id, f.is_remote))


def _run(args: argparse.Namespace) -> int:
    explicit = _bus_map(args)
    log = load_flight(args.path)
    if args.export_config:
        snap = log.meta.get("config")
        if not isinstance(snap, dict):
            raise LogFormatError(f"{log.path}: no config snapshot in meta.json to export")
        try:
            text = config_to_toml(snap)
        except ValueError as exc:
            raise LogFormatError(f"{log.path}: meta.json config: {exc}") from exc
        Path(args.export_config).write_text(text, encoding="utf-8")
        print(f"agro replay: recorded config written to {args.export_config}", file=sys.stderr)
        return 0
    override = load_config(args.config) if args.config else None
    if args.since is not None and args.until is not None and args.until < args.since:
        raise ConfigError(f"--until {args.until:g} is before --since {args.since:g}")
    if args.rerun:
        from firmware_py.replay import unknown_states
        from firmware_py.rerun import format_result, rerun_flight

        fallback = None
        if override is None and not isinstance(log.meta.get("config"), dict):
            fallback = load_config(None)
        _map_buses(log, flight_config(log, override)[0] or fallback, explicit)
        _warn(log.issues + unknown_states(log))
        res = rerun_flight(log, config=override, law=args.law, fallback_config=fallback)
        if args.json:
            print_json(res.as_dict())
        else:
            print(format_result(res))
        return 0 if res.mismatches == 0 else 1
    fallback = None
    if override is None and not isinstance(log.meta.get("config"), dict):
        try:
            fallback = load_config(None)
        except ConfigError:
            fallback = None
    _map_buses(log, flight_config(log, override)[0] or fallback, explicit)
    dec = decode_flight(log, args.dbc, config=override, fallback_config=fallback)
    if not dec.events and not log.telemetry.rows:
        _warn(dec.issues)
        raise LogFormatError(f"{log.path}: nothing could be decoded")
    events = filter_events(dec.events, args.node, args.message, args.since, args.until)
    fmt = "json" if args.json else args.format
    _warn(dec.issues)
    unmatched = unmatched_nodes(dec.events, args.node)
    for n in unmatched:
        print(f"agro replay: warning: --node {n}: {node_hint(dec.events, n)}", file=sys.stderr)
    if unmatched and not events:
        return 1
    if args.mcap:
        from firmware_py.mcap_log import write_mcap

        summary = write_mcap(dec, args.mcap)
        print(f"agro replay: {summary.total} messages on {len(summary.messages)} channels written to "
              f"{summary.path}", file=sys.stderr)
        return 0
    print(format_events(events, fmt, dec.issues, str(log.path)))
    if args.plot:
        out = plot_flight(dec, args.plot)
        print(f"agro replay: plot written to {out}", file=sys.stderr)
    return 0
