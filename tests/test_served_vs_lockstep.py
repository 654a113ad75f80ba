"""The same throw, the same answer: a served real-time flight against the lockstep flight.

The reported gap (paper, bs: 5 deg settle 190–193 ms served against 166 ms lockstep, 1 deg 286
against 348) is the firmware's config, not timing: ``agro hil serve`` + ``agro run --config X``
flies the firmware from X, so the scenario's ``[firmware] wheel_speed_limit_rad_s = 1e6`` (the
paper has no wheel-speed limit) is not applied and the firmware's wheel-speed guard tapers the
hub torque at the config's 150 rad/s. Lockstep with that guard gives 191 / 280 ms (measured,
docs/hil-serve.md); served through ``agro hil --mode realtime`` (which writes the scenario's
settings into the runner's config) the flight follows lockstep to the millisecond.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from firmware_py.config import Config
from hil.commands.hil import _override_notes
from hil.runners import netns
from hil.runners.lockstep import run_lockstep
from hil.scenario import Scenario, load_scenario
from tests.cli_run import hil_realtime_json

ATTEMPTS = 4
_can, _why = netns.can_create()


def _paper(cfg: Config) -> Scenario:
    return load_scenario("paper", motor_names=tuple(m.name for m in cfg.motors),
                         bus_names=tuple(b.name for b in cfg.can.buses))


def test_the_served_gap_is_the_missing_wheel_speed_override(cfg: Config) -> None:
    sc = _paper(cfg)
    own = run_lockstep(cfg, sc, "bs").summary()
    as_served = run_lockstep(cfg, replace(sc, firmware_wheel_speed_limit_rad_s=0.0), "bs").summary()
    # the firmware's guard at 150 rad/s: later into 5 deg, sooner into 1 deg (less overshoot) —
    # the served figures of the report, far more than a 1 ms reaction delay moves them
    assert as_served["settle_ms"]["5"] - own["settle_ms"]["5"] > 15.0
    assert own["settle_ms"]["1"] - as_served["settle_ms"]["1"] > 40.0
    lim = cfg.robot.wheel_speed_limit_rad_s          # the guard holds the wheels near it
    assert own["peak_wheel_speed_rad_s"] > 1.3 * lim and as_served["peak_wheel_speed_rad_s"] < 1.1 * lim
    # serve names the setting its firmware lacks (stderr note and the JSON key)
    assert _override_notes(cfg, sc) == ["robot.wheel_speed_limit_rad_s = 1e+06"]
    assert _override_notes(sc.firmware_config(cfg), sc) == []


def test_a_reaction_delay_alone_moves_the_bs_flight_by_milliseconds(cfg: Config) -> None:
    """Timing's share: the IMU 1 ms late (what a served loop can add) changes the 5 deg settle by
    a few ms, not the 25 ms of the report."""
    sc = _paper(cfg)
    base = run_lockstep(cfg, sc, "bs").summary()
    late_imu = replace(sc.imu, latency_ms=sc.imu.latency_ms + 1.0)
    late = run_lockstep(cfg, replace(sc, imu=late_imu), "bs").summary()
    assert abs(late["settle_ms"]["5"] - base["settle_ms"]["5"]) < 8.0


@pytest.mark.realtime
@pytest.mark.skipif(not _can, reason=f"real-time HIL {_why}")
def test_served_bs_paper_follows_the_lockstep_trajectory(cfg: Config) -> None:
    ls = run_lockstep(cfg, _paper(cfg), "bs")
    ref = np.asarray(ls.trajectory_deg())
    whys = []
    for _ in range(ATTEMPTS):
        s = hil_realtime_json("--scenario", "paper", "--controller", "bs")
        got = np.asarray(s["trajectory_deg"])
        n = min(len(got), len(ref))
        assert n > 80 and got[0][0] == 0.0
        worst = float(np.max(np.abs(got[:n, 1:3] - ref[:n, 1:3])))     # roll, pitch on the same grid
        d5 = abs(s["settle_ms"]["5"] - ls.summary()["settle_ms"]["5"])
        if s["passed"] and worst < 1.0 and d5 < 5.0:
            return
        whys.append(f"passed {s['passed']}, worst {worst:.2f} deg, 5 deg settle {s['settle_ms']['5']} ms")
    pytest.fail(f"served paper/bs never followed lockstep in {ATTEMPTS} attempts: {whys}")
