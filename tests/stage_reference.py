"""Digests of lockstep flights, the reference the cycle's stages are checked against.

Each case flies one scenario in lockstep (deterministic) and hashes every CAN frame on the wire
(torque commands included, bit for bit) and the telemetry the firmware wrote (state, actuator and
body torques, limit flags, as float64 bytes). ``tests/data/stage_reference.json`` holds the digests
of the cycle as it was before it was split into stages (firmware_py/stages.py); a behaviour change
made on purpose rewrites it with ``python -m tests.stage_reference --write``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
import sys
from pathlib import Path

from firmware_py.config import Config, load_config
from hil.runners.lockstep import run_lockstep
from hil.scenario import load_scenario

REPO = Path(__file__).resolve().parent.parent
REFERENCE = Path(__file__).resolve().parent / "data" / "stage_reference.json"

# (scenario, law, seed, config variant): the shipped law, faults found in each validity stage,
# the no-box allocation, the steering reconfiguration and a GCS-free arm on a second system
CASES: tuple[tuple[str, str, int, str], ...] = (
    ("paper", "sbs", 0, "shipped"),
    ("paper-realistic", "abs", 3, "shipped"),
    ("can-drop", "bs", 7, "shipped"),
    ("imu-nan", "sbs", 0, "shipped"),
    ("encoder-stop-hub", "sbs", 0, "shipped"),
    ("bus-off", "sbs", 0, "shipped"),
    ("steering-reconfig", "sbs", 0, "shipped"),
    ("paper", "bs", 0, "no-box"),
    ("paper", "sbs", 0, "ak-steering"),
)


def _config(variant: str) -> Config:
    if variant == "ak-steering":
        return load_config(REPO / "config" / "examples" / "ak-steering.toml")
    cfg = load_config()
    if variant == "no-box":
        cfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, body_box=False))
    return cfg


def digest(scenario: str, law: str, seed: int, variant: str) -> str:
    """sha256 of the flight's frames and telemetry series."""
    res = run_lockstep(_config(variant), load_scenario(scenario), law, seed=seed)
    h = hashlib.sha256()
    for t, bus, arb, data in res.frame_log:
        h.update(struct.pack("<qI", t, arb) + bus.encode() + bytes(data))
    ser = res.series
    for name in ("t_ns", "state", "body_cmd_nm", "applied_nm", "fw_delta_rad", "attitude_rad", "l_hat"):
        h.update(name.encode())
        h.update(json.dumps(getattr(ser, name)).encode())   # floats as repr: exact
    return h.hexdigest()


def key(case: tuple[str, str, int, str]) -> str:
    return "/".join(str(c) for c in case)


def main(argv: list[str]) -> int:
    got = {key(c): digest(*c) for c in CASES}
    if "--write" in argv:
        REFERENCE.write_text(json.dumps(got, indent=1, sort_keys=True) + "\n")
        return 0
    ref = json.loads(REFERENCE.read_text())
    bad = [k for k in got if ref.get(k) != got[k]]
    print("\n".join(f"differs: {k}" for k in bad) or "all equal")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
