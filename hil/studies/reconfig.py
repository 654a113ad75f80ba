"""Offline evaluation of steering reconfiguration in flight (``python -m hil.studies.reconfig``).

Each control period (1 kHz, ZOH, RK4 at 10 kHz as in :mod:`hil.runners.offline`):

1. the firmware model and the Allocator follow the *measured* steering angles
   (``AxisModel.update`` in place, ``Allocator.set_steering``), the law runs on that model;
2. limits: ``box`` mode first clamps each axis to ±body_torque_limit_nm (the paper's input limit)
   — at ±45° this box is exactly what the hubs can do; ``actuator`` mode has only the per-actuator
   limits (hub ±22.735 N·m, steering ±8.04 N·m): the Allocator scales the whole vector
   (direction-preserving) when one binds;
3. the body torque the actuators produce at the *actual* angles (``body_torque``) drives the plant,
   whose J1 follows the actual angles;
4. :class:`hil.studies.steering_choice.SteeringReconfig` chooses the angles for a demand direction —
   ``error``: the roll/pitch attitude error, every period; ``torque``: the law's demanded
   acceleration u/J1, every period; ``once``: the initial error axis, chosen at release and only
   for a throw that starts nearly at rest (|Ω| < ONCE_MAX_RATE_RAD_S) — and the joints follow the
   command rate-limited at ``steer_slew_deg_s`` within the joint limits.

What the model leaves out (so the numbers are an upper bound on the benefit): J_mW is held at
the configured constants (the paper gives no geometry to recompute it, docs/design.md §3); wheel spin
momentum and gyroscopic torques of spinning wheels being steered are ignored; moving the modules
is kinematic, its only side effect is the yaw reaction −2 J_mod (δ̈1 + δ̈2) / J1z with
J_mod = MODULE_INERTIA_KGM2 (the HIL robot's default), applied as a disturbance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_py.config import Config, load_config
from firmware_py.control import Reference, make_law
from firmware_py.model import Allocator, AxisModel, body_torque, clamp_axes
from hil.metrics import settle_ms
from hil.robot.plant import RigidBodyPlant
from hil.studies.mintime_sync import CoordinatedMintimeLaw
from hil.studies.steering_choice import SteeringReconfig

MODULE_INERTIA_KGM2 = 0.02  # one wheel module about its steering axis (hil/robot/body.py default)
STEERING_MODES = ("fixed", "error", "torque", "once")
# "once": choose the angles for the initial error axis at release, only when the throw starts
# (nearly) at rest; a tumbling throw keeps the fixed ±45°.
ONCE_MAX_RATE_RAD_S = 0.5

Case = tuple[str, tuple[float, float, float], tuple[float, float, float]]
# Initial conditions at rest that both evaluations (this one and hil.studies.reconfig_hil) fly.
REST_CASES: tuple[Case, ...] = (
    ("paper", (-22.5, 22.5, 0.0), (0.0, 0.0, 0.0)),
    ("roll30", (30.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ("pitch30", (0.0, 30.0, 0.0), (0.0, 0.0, 0.0)),
    ("roll30_pitch10", (30.0, 10.0, 0.0), (0.0, 0.0, 0.0)),
    ("roll10_pitch-30", (10.0, -30.0, 0.0), (0.0, 0.0, 0.0)),
)
# The documented initial-condition set: (name, attitude deg, rates rad/s).
CASES: tuple[Case, ...] = (
    *REST_CASES,
    ("diag40", (-40.0, 40.0, 0.0), (0.0, 0.0, 0.0)),
    ("yaw30", (0.0, 0.0, 30.0), (0.0, 0.0, 0.0)),
    ("paper_tumble3", (-22.5, 22.5, 0.0), (3.0, 3.0, 3.0)),
    ("mixed_tumble", (20.0, -35.0, 15.0), (-2.0, 1.0, 0.0)),
)


@dataclass
class ReconfigRun:
    settle_1_ms: float | None
    final_error_deg: float
    max_steer_step_deg: float   # largest |Δδ| between consecutive periods (slew check)
    steer_range_deg: tuple[float, float]
    saturated_frac: float       # share of periods with the allocator scale s < 1


def fly(cfg: Config, controller: str, x0_deg: Sequence[float], rates0_rad_s: Sequence[float], *,
        limits: str = "actuator", steering: str = "fixed", spread_deg: float = 45.0,
        duration_s: float = 1.0, substeps: int = 10) -> ReconfigRun:
    """One throw; ``steering`` is 'fixed' (configured ±45°), 'error' / 'torque' (re-chosen every
    period for the attitude error / the law's demanded acceleration) or 'once' (chosen at release)."""
    if limits not in ("actuator", "box"):
        raise ValueError(f"limits: expected 'actuator' or 'box', found {limits!r}")
    if steering not in STEERING_MODES:
        raise ValueError(f"steering: expected one of {', '.join(STEERING_MODES)}, found {steering!r}")
    p = cfg.robot
    T = cfg.control.period_s
    box = p.body_torque_limit_nm
    d = [math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])]  # actual = measured angles
    model = AxisModel(p, d[0], d[1])        # the firmware's model, follows measured δ
    true = AxisModel(p, d[0], d[1])         # the plant's
    alloc = Allocator.from_params(p)
    recon = SteeringReconfig(p, T, spread_deg=spread_deg, box_nm=box if limits == "box" else math.inf)
    recon.reset(d[0], d[1])
    law = CoordinatedMintimeLaw(cfg.control.mintime, p, T, box_nm=box if limits == "box" else math.inf) \
        if controller == "mintime_sync" else make_law(controller, cfg)
    st = law.new_state()
    ref = Reference()
    plant = RigidBodyPlant(true, T, substeps, [math.radians(v) for v in x0_deg], rates0_rad_s)
    n = round(duration_s / T)
    xs = np.empty((n + 1, 3))
    u = [0.0, 0.0, 0.0]
    act = [0.0] * 8
    cmd = [d[0], d[1]]
    acc = [0.0, 0.0, 0.0]
    rate_prev = [0.0, 0.0]
    step_max = 0.0
    lo_seen, hi_seen = min(d), max(d)
    sat = 0
    slew = math.radians(p.steer_slew_deg_s) * T
    for k in range(n):
        x, w = plant.attitude_rad, plant.rates_rad_s
        xs[k] = x
        model.update(p, d[0], d[1])
        alloc.set_steering(d[0], d[1])
        law.step(x, w, ref, model, st, u)
        if limits == "box":
            clamp_axes(u, box)
        else:
            clamp_axes(u, math.inf)  # NaN → 0 only
        if alloc.allocate(u, act) < 1.0:
            sat += 1
        tb = body_torque(d[0], d[1], act)
        if steering == "error":
            recon.command(-x[0], -x[1], d[0], d[1], cmd)
        elif steering == "torque":
            recon.command(u[0] * model.inv_j1[0], u[1] * model.inv_j1[1], d[0], d[1], cmd)
        elif steering == "once":
            if k == 0 and max(abs(v) for v in rates0_rad_s) < ONCE_MAX_RATE_RAD_S:
                recon.choose(-x[0], -x[1], d[0], d[1])
            recon.track(cmd)
        # joints: rate-limited tracking of the command; yaw reaction of the module motion
        dd_sum = 0.0
        for i in range(2):
            step = max(-slew, min(slew, cmd[i] - d[i]))
            rate = step / T
            dd_sum += (rate - rate_prev[i]) / T
            rate_prev[i] = rate
            d[i] += step
            step_max = max(step_max, abs(step))
            lo_seen, hi_seen = min(lo_seen, d[i]), max(hi_seen, d[i])
        acc[2] = -2.0 * MODULE_INERTIA_KGM2 * dd_sum * true.inv_j1[2]
        plant.advance(tb, acc)
        true.update(p, d[0], d[1])
    xs[n] = plant.attitude_rad
    t = np.arange(n + 1) * T
    err = -np.degrees(xs)
    s1 = settle_ms(t, err, ("1",))["1"]
    return ReconfigRun(s1, float(np.max(np.abs(err[-1]))), math.degrees(step_max),
                       (math.degrees(lo_seen), math.degrees(hi_seen)), sat / n)


VARIANTS: tuple[tuple[str, str, float], ...] = (
    ("fixed", "fixed", 45.0),
    ("error45", "error", 45.0),
    ("torque45", "torque", 45.0),
    ("once45", "once", 45.0),
    ("error30", "error", 30.0),
)


def evaluate(cfg: Config, controllers: Sequence[str] = ("bs", "mintime", "mintime_sync"),
             limits: Sequence[str] = ("actuator", "box")) -> list[dict[str, object]]:
    """Every case × law × limit mode × steering variant; 1° settle and change vs fixed ±45°."""
    rows: list[dict[str, object]] = []
    for lim in limits:
        for ctl in controllers:
            for name, x0, w0 in CASES:
                base = None
                row: dict[str, object] = {"limits": lim, "controller": ctl, "case": name,
                                          "x0_deg": list(x0), "rates0_rad_s": list(w0)}
                for vname, mode, spread in VARIANTS:
                    r = fly(cfg, ctl, x0, w0, limits=lim, steering=mode, spread_deg=spread)
                    row[f"{vname}_settle_1_ms"] = r.settle_1_ms
                    row[f"{vname}_final_error_deg"] = r.final_error_deg
                    row[f"{vname}_max_steer_step_deg"] = r.max_steer_step_deg
                    if vname == "fixed":
                        base = r.settle_1_ms
                    elif base is not None and r.settle_1_ms is not None:
                        row[f"{vname}_change_pct"] = round(100.0 * (r.settle_1_ms - base) / base, 1)
                    else:
                        row[f"{vname}_change_pct"] = None
                rows.append(row)
    return rows


def format_table(rows: Sequence[dict[str, object]]) -> str:
    """Markdown: 1° settle (ms) per steering variant and change vs fixed ±45° (negative = faster)."""
    head = "| limits | law | case | fixed ±45° | " + " | ".join(
        f"{v} (Δ%)" for v, _, _ in VARIANTS[1:]) + " |"
    lines = [head, "|" + "---|" * (4 + len(VARIANTS) - 1)]

    def ms(v: object) -> str:
        return "never" if v is None else f"{v:.0f}"

    for r in rows:
        cells = [str(r["limits"]), str(r["controller"]), str(r["case"]), ms(r["fixed_settle_1_ms"])]
        for v, _, _ in VARIANTS[1:]:
            ch = r.get(f"{v}_change_pct")
            cells.append(f"{ms(r[f'{v}_settle_1_ms'])} ({'n/a' if ch is None else f'{ch:+.1f}'})")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.studies.reconfig", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the markdown table")
    ap.add_argument("--controller", action="append",
                    help="law(s) to evaluate: a registered law or mintime_sync "
                         "(default: bs, mintime, mintime_sync)")
    ap.add_argument("--config", default=None, help="robot configuration (default config/agro.toml)")
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    rows = evaluate(cfg, tuple(args.controller or ("bs", "mintime", "mintime_sync")))
    emit(rows, args.json, format_table)
    return 0


def emit(rows: Sequence[Any], as_json: bool, table: Callable[[Any], str]) -> None:
    """Print ``rows`` as one JSON object ``{"cases": rows}`` or as ``table(rows)`` (markdown)."""
    if as_json:
        json.dump({"cases": list(rows)}, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        print(table(rows))


if __name__ == "__main__":
    raise SystemExit(main())
