"""Steering reconfiguration flown by the firmware in lockstep HIL (``python -m hil.studies.reconfig_hil``).

Each throw is the ``steering-reconfig`` scenario (free steering modules — module inertia, joint
limits, the yaw torque turning the modules —, wheel momentum, torque–speed limit, 2 ms actuator lag,
IMU noise/bias/2 ms latency, 2 m drop) with the initial condition of :data:`CASES`, flown by the
unchanged firmware (``run_lockstep``) with

- ``fixed``: ``control.steering.mode = "fixed"`` — the joints get only the yaw torque τδ (±45°);
- ``release``: ``mode = "reconfig"``, ``choose = "release"`` — spread chosen once at the first
  AIRBORNE cycle when |Ω| < max_rate_rad_s (else held at the nominal 90°);
- ``continuous``: ``mode = "reconfig"``, ``choose = "continuous"`` — re-chosen every cycle while the
  roll/pitch error exceeds min_error_deg;

each with the per-axis body box on (``body_box = true``, the paper's ±32.15 N·m) and off (hub and
steering-joint limits only). Reported: 1° settle of the true attitude (max over roll, pitch, yaw;
ms after control start), change vs fixed, largest true spread and |δ_m|.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from typing import Any

import numpy as np

from firmware_py.config import Config, load_config
from hil.runners.lockstep import run_lockstep
from hil.scenario import Scenario, load_scenario
from hil.studies.reconfig import REST_CASES, Case, emit

BASE_SCENARIO = "steering-reconfig"
HEIGHT_M = 2.0          # 0.64 s flight: every case settles before impact
TUMBLE_HEIGHT_M = 3.0   # 0.78 s for the tumbling throws

# The documented initial-condition set: (name, attitude deg, rates rad/s).
CASES: tuple[Case, ...] = (
    *REST_CASES,
    ("roll_tumble", (30.0, 0.0, 0.0), (3.0, 0.0, 0.0)),      # spinning away from upright
    ("pitch_tumble", (0.0, 30.0, 0.0), (0.0, -3.0, 0.0)),    # spinning toward upright
)
# Left out: combined roll+pitch tumbles (e.g. the paper IC with (2, 2, 0) or (3, 3, 3) rad/s) do not
# settle in this physics with either mode — the yaw law drives the light modules into their stops.
VARIANTS: tuple[tuple[str, str, str], ...] = (
    ("fixed", "fixed", "release"),
    ("release", "reconfig", "release"),
    ("continuous", "reconfig", "continuous"),
)


def case_scenario(base: Scenario, x0_deg: Sequence[float], rates_rad_s: Sequence[float], steering: str,
                  choose: str, body_box: bool) -> Scenario:
    """The base scenario with this initial condition and firmware steering/box settings."""
    tumbling = any(abs(w) > 0.0 for w in rates_rad_s)
    h = TUMBLE_HEIGHT_M if tumbling else HEIGHT_M
    return replace(base, x0_deg=tuple(x0_deg), rates0_rad_s=tuple(rates_rad_s),
                   throw=replace(base.throw, height_m=h), firmware_steering=steering,
                   firmware_steering_choose=choose, firmware_body_box=body_box)


def fly_case(cfg: Config, sc: Scenario, controller: str = "bs", seed: int = 0) -> dict[str, Any]:
    """One lockstep flight → 1° settle (ms), final error, largest spread and |δ| (deg), steering torque."""
    r = run_lockstep(cfg, sc, controller, seed=seed)
    s = r.summary()
    d = np.degrees(np.asarray(r.series.delta_rad))
    spread = 0.5 * (d[:, 0] + d[:, 2] - d[:, 1] - d[:, 3])
    steer = np.asarray(r.series.applied_nm)[:, 4:8]
    return {"settle_1_ms": s["settle_ms"]["1"], "final_error_deg": s["final_error_deg"],
            "spread_max_deg": float(np.max(spread)), "spread_min_deg": float(np.min(spread)),
            "abs_delta_max_deg": float(np.max(np.abs(d))),
            "steer_torque_max_nm": float(np.max(np.abs(steer))), "passed": s["passed"]}


def _job(args: tuple[str | None, str, str, tuple[float, ...], tuple[float, ...], str, str, bool]
         ) -> dict[str, Any]:
    cfg_path, base_name, ctl, x0, w0, mode, choose, box = args
    cfg = load_config(cfg_path)
    base = load_scenario(base_name)
    return fly_case(cfg, case_scenario(base, x0, w0, mode, choose, box), ctl)


def evaluate(cfg_path: str | None = None, controllers: Sequence[str] = ("bs",), workers: int = 2
             ) -> list[dict[str, Any]]:
    """Every case × law × box on/off × variant; 1° settle and change vs fixed (negative = faster)."""
    jobs = []
    keys = []
    for box in (True, False):
        for ctl in controllers:
            for name, x0, w0 in CASES:
                for vname, mode, choose in VARIANTS:
                    jobs.append((cfg_path, BASE_SCENARIO, ctl, x0, w0, mode, choose, box))
                    keys.append((box, ctl, name, x0, w0, vname))
    with ProcessPoolExecutor(max_workers=workers) as ex:
        results = list(ex.map(_job, jobs))
    rows: dict[tuple[bool, str, str], dict[str, Any]] = {}
    for (box, ctl, name, x0, w0, vname), res in zip(keys, results, strict=True):
        row = rows.setdefault((box, ctl, name), {"body_box": box, "controller": ctl, "case": name,
                                                 "x0_deg": list(x0), "rates0_rad_s": list(w0)})
        row[vname] = res
    out = list(rows.values())
    for row in out:
        base = row["fixed"]["settle_1_ms"]
        for vname, _, _ in VARIANTS[1:]:
            s = row[vname]["settle_1_ms"]
            row[vname]["change_pct"] = (round(100.0 * (s - base) / base, 1)
                                        if base is not None and s is not None else None)
    return out


def format_table(rows: Sequence[dict[str, Any]]) -> str:
    """Markdown: 1° settle (ms) fixed / release / continuous, change vs fixed, largest spread reached."""
    lines = ["| box | law | case | fixed ±45° | reconfig, release (Δ) | reconfig, continuous (Δ) | "
             "spread range release / continuous |", "|---|---|---|---|---|---|---|"]

    def ms(v: float | None) -> str:
        return "never" if v is None else f"{v:.0f}"

    def ch(v: float | None) -> str:
        return "n/a" if v is None else f"{v:+.1f} %"

    for r in rows:
        rel, con = r["release"], r["continuous"]
        lines.append(
            f"| {'±32.15' if r['body_box'] else 'off'} | {r['controller']} | {r['case']} | "
            f"{ms(r['fixed']['settle_1_ms'])} | {ms(rel['settle_1_ms'])} ({ch(rel['change_pct'])}) | "
            f"{ms(con['settle_1_ms'])} ({ch(con['change_pct'])}) | "
            f"{rel['spread_min_deg']:.0f}…{rel['spread_max_deg']:.0f}° / "
            f"{con['spread_min_deg']:.0f}…{con['spread_max_deg']:.0f}° |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.studies.reconfig_hil",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the markdown table")
    ap.add_argument("--controller", action="append", help="law(s) to fly (default: bs)")
    ap.add_argument("--config", default=None, help="robot configuration (default config/agro.toml)")
    ap.add_argument("--workers", type=int, default=2, help="parallel lockstep runs (default 2)")
    args = ap.parse_args(argv)
    rows = evaluate(args.config, tuple(args.controller or ("bs",)), max(1, args.workers))
    emit(rows, args.json, format_table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["CASES", "VARIANTS", "case_scenario", "evaluate", "fly_case", "format_table"]
