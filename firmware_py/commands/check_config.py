"""``agro check-config [--config FILE] [--json] [--show-merged]``: validate a config and its bus budgets.

Loads the config (every key checked by :func:`firmware_py.config.load_config`), then builds
everything ``agro run`` builds — the law of ``control.law`` (fixed-point: its Q-format envelope
check), the drivers on stand-in buses that are never opened, the MAVLink IMU (not opened), the
allocator, limits and state machine — so "OK" means ``agro run`` will start with this file.
Prints the worst-case load of each CAN bus and of the MAVLink link (:mod:`drivers.busload`) and
exits 2 with one line naming every problem (a build refusal, a bus above ``can.load_ceiling_pct`` or
another check of :func:`drivers.busload.check`). Exit 0 when the config is fine.
``--show-merged`` first prints the config as loaded (an overlay, ``base = "../agro.toml"``,
merged on its base: :mod:`firmware_py.config_overlay`) as TOML.
"""

from __future__ import annotations

import argparse
import contextlib
import io
from typing import Any

from drivers import busload
from firmware_py.commands.common import add_config_arg, print_json
from firmware_py.config import Config, config_to_toml, load_config, load_raw
from firmware_py.validate import UnopenedBus, build_errors, refusal, refusals

__all__ = ["UnopenedBus", "build_errors", "register", "report", "run"]


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("check-config", help="validate the config; worst-case CAN bus and MAVLink link load",
                       description=__doc__.split("\n\n")[0] if __doc__ else None)
    add_config_arg(p)
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    p.add_argument("--show-merged", action="store_true",
                   help="print the config as loaded (an overlay merged on its base, every default filled) "
                        "as TOML, the check's report after it as # comments (--json: key 'merged')")
    p.set_defaults(func=run)


def report(cfg: Config) -> dict[str, Any]:
    """The check-config result as a JSON-able dict."""
    link = busload.mavlink_load(cfg.imu)
    errors = refusals(cfg)
    return {
        "config": cfg.source,
        "ok": not errors,
        "errors": errors,
        "load_ceiling_pct": cfg.can.load_ceiling_pct,
        "can": [{
            "bus": bl.bus, "uri": bl.uri, "bitrate": bl.bitrate,
            "load_pct": round(bl.load_pct, 3), "bits_per_s": bl.bits_per_s, "frames_per_s": bl.frames_per_s,
            "motors": sorted({s.motor for s in bl.streams}),
            "streams": [{"motor": s.motor, "message": s.message, "rate_hz": s.rate_hz, "dlc": s.dlc,
                         "bits_per_frame": s.bits_per_frame} for s in bl.streams],
        } for bl in busload.can_loads(cfg)],
        "mavlink": {
            "url": link.url, "kind": link.kind, "bytes_per_s": link.bytes_per_s,
            "load_pct": None if link.load_pct is None else round(link.load_pct, 3),
            "baud": link.baud if link.kind == "serial" else None,
            "streams": [{"message": s.message, "rate_hz": s.rate_hz, "wire_bytes": s.wire_bytes}
                        for s in link.streams],
            "wire_bytes": {name: busload.mavlink_wire_bytes(name, bool(cfg.imu.signing_key_hex))
                           for name in ("ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU")},
        },
    }


def _print_text(rep: dict[str, Any]) -> None:
    print(f"{rep['config']}: {'OK' if rep['ok'] else 'REJECTED'} "
          f"(ceiling {rep['load_ceiling_pct']:g} % per bus)")
    for b in rep["can"]:
        frames: dict[tuple[str, float, int], int] = {}
        for s in b["streams"]:
            key = (s["message"], s["rate_hz"], s["bits_per_frame"])
            frames[key] = frames.get(key, 0) + 1
        detail = ", ".join(f"{n} x {msg} @ {rate:g} Hz x {bits} bit"
                           for (msg, rate, bits), n in frames.items())
        print(f"  CAN {b['bus']} ({b['uri']}, {b['bitrate'] / 1000:g} kbit/s): worst case "
              f"{b['load_pct']:.1f} % = {b['bits_per_s'] / 1000:.1f} kbit/s, {b['frames_per_s']:g} frames/s"
              + (f" [{detail}]" if detail else " [no motors]"))
    m = rep["mavlink"]
    streams = ", ".join(f"{s['message']} {s['wire_bytes']} B @ {s['rate_hz']:g} Hz" for s in m["streams"])
    if m["load_pct"] is None:
        print(f"  MAVLink {m['url']} ({m['kind']}): {m['bytes_per_s'] / 1000:.1f} kB/s [{streams}], "
              "no ceiling")
    else:
        print(f"  MAVLink {m['url']} (UART {m['baud']} baud, 10 bit/byte): {m['load_pct']:.1f} % = "
              f"{m['bytes_per_s'] / 1000:.1f} kB/s [{streams}]")


def merged_document(cfg: Config, path: str | None) -> dict[str, Any]:
    """The config as loaded: its snapshot (defaults filled), else the merged TOML document."""
    snap = cfg.snapshot()
    return snap if snap is not None else load_raw(path)


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config)
    rep = report(cfg)
    merged = merged_document(cfg, args.config) if getattr(args, "show_merged", False) else None
    if args.json:
        print_json(rep if merged is None else {**rep, "merged": merged})
    elif merged is not None:
        print(config_to_toml(merged), end="")     # valid TOML: `> merged.toml` keeps it usable
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            _print_text(rep)
        print("\n# check-config:")
        for line in buf.getvalue().splitlines():
            print(f"# {line}")
    else:
        _print_text(rep)
    if rep["errors"]:
        raise refusal(cfg, rep["errors"])
    return 0
