"""Every IMU sample has a true age (TIMESYNC, else the time_boot_ms min-filter), the
estimator flies over it, a stale start-up backlog is dropped by sample time, and before arming an
unmet input condition is a reason to wait — never a latched fault — that ``agro run --arm`` names
with its own exit code when it never armed."""

from __future__ import annotations

from dataclasses import replace

import pytest

from drivers.imu import ImuSample
from drivers.mavlink_imu import MavlinkImu
from drivers.mavlink_link import MemoryLink
from firmware_py.commands.run import EXIT_FAULT, EXIT_NEVER_ARMED, exit_status, status_line
from firmware_py.config import Config
from firmware_py.state_machine import State
from hil.robot.imu_sim import ImuFault, ImuFaultKind, ImuSimConfig, ImuSimulator
from hil.runners.lockstep import run_lockstep
from hil.scenario import load_scenario
from tests.test_firmware_real import Rig, _close_rigs  # noqa: F401  (the fixture closes the rigs)

MS = 1_000_000
ATT, RATES, SF = (0.1, -0.1, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, -9.81)




def _pair(cfg: Config, sim_cfg: ImuSimConfig, datagrams: bool = True) -> tuple[MavlinkImu, ImuSimulator]:
    link = MemoryLink(datagrams)
    imu = MavlinkImu(cfg.imu, link.firmware_end())
    imu.open()
    return imu, ImuSimulator(link.sim_end(), sim_cfg)


def _fly(imu: MavlinkImu, sim: ImuSimulator, sample: ImuSample, ms: int, t0: int = 0) -> int:
    for k in range(ms):
        t = t0 + k * MS
        sim.tick(t, ATT, RATES, SF)
        imu.poll(t, sample)
    return t0 + ms * MS


# ------------------------------------------------------------------------ §2 the true age ---
@pytest.mark.parametrize("latency_ms", [3, 10, 30])
def test_timesync_gives_the_true_age_of_a_constant_latency(cfg: Config, latency_ms: int) -> None:
    """Before: the min-filter learned the constant latency as 0 and the sample looked fresh."""
    imu, sim = _pair(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                                       latency_s=latency_ms / 1e3, clock_drift_ppm=50.0))
    s = ImuSample()
    t = _fly(imu, sim, s, 1500)
    assert imu.clock_source == "timesync" and imu.stats.timesyncs >= 1
    age = s.sample_age_ns(t - MS)
    # the sample's own age, within time_boot_ms's 1 ms resolution + the TIMESYNC half step
    assert abs(age - latency_ms * MS) <= 1.5 * MS
    assert s.attitude_age_ns(t - MS) == 0            # while it was just received


def test_without_timesync_the_min_filter_only_sees_latency_changes(cfg: Config) -> None:
    imu, sim = _pair(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, latency_s=0.010,
                                       answer_timesync=False))
    s = ImuSample()
    t = _fly(imu, sim, s, 6000)
    assert imu.clock_source == "min-filter" and imu.timesync_tries == 5   # gave up asking
    assert s.sample_age_ns(t - MS) < MS                                   # a constant latency is invisible


def test_a_stale_serial_backlog_is_dropped_by_sample_time(cfg: Config) -> None:
    """300 ms of 1 kHz frames already on a serial port: only the last imu.max_sample_age_ms of
    samples are used (before: all of them, stamped with the poll's time)."""
    imu, sim = _pair(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, backlog_s=0.3,
                                       boot_ns=-10_000_000_000), datagrams=False)
    s = ImuSample()
    sim.tick(0, ATT, RATES, SF)
    for k in range(3):
        imu.poll(k * MS, s)
    keep = int(cfg.imu.max_sample_age_ms) + 1
    assert imu.backlog_discarded_samples >= 300 - keep and s.updates <= keep + 1
    assert s.attitude_boot_ms == 10_000                       # the newest sample (the tick's own)
    assert imu.fault_reason() == "" and imu.stats.seq_lost == 0


def test_a_50_hz_backlog_read_at_once_is_no_fast_stream(cfg: Config) -> None:
    """The stream's period comes from the autopilot's stamps when one poll gets several samples."""
    imu, sim = _pair(cfg, ImuSimConfig(attitude_rate_hz=50.0, highres_rate_hz=50.0, backlog_s=0.04,
                                       boot_ns=-10_000_000_000, ignore_message_interval=True),
                     datagrams=False)
    s = ImuSample()
    sim.tick(0, ATT, RATES, SF)
    imu.poll(0, s)
    assert imu.attitude_interval_ns == 20 * MS and not imu.ready_to_arm


@pytest.mark.parametrize("latency_ms", [10.0, 30.0])
def test_measured_latency_flies_like_2_ms(cfg: Config, latency_ms: float) -> None:
    """The shipped estimator propagates over the measured age: settle times within 5 % of the same
    throw at 2 ms, torque TV <= 1 N·m/ms. Before (a fixed 2 ms model) 30 ms never settled inside 2°."""
    base = load_scenario("imu-latency-constant")
    runs = {}
    for lat in (2.0, latency_ms):
        sc = replace(base, imu=replace(base.imu, latency_ms=lat))
        runs[lat] = run_lockstep(cfg, sc, "sbs", seed=1).summary()
    ref, got = runs[2.0], runs[latency_ms]
    assert got["passed"], got["why"]
    for key in ("5", "2", "1"):
        assert got["settle_ms"][key] is not None
        assert abs(got["settle_ms"][key] - ref["settle_ms"][key]) <= 0.05 * ref["settle_ms"][key], key
    assert max(got["torque_tv_nm_per_ms"]) <= 1.0
    assert got["imu"]["clock"] == "timesync"
    assert abs(got["imu"]["sample_age_ms_max_airborne"] - latency_ms) <= 1.0


def test_a_sample_older_than_max_sample_age_never_arms_and_says_so(cfg: Config) -> None:
    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, latency_s=0.060))
    r.fw.arm()
    assert r.cycles(800) is State.IDLE
    assert r.fw.sm.state is not State.FAULT and r.fw.sm.arm_pending
    assert "IMU_STALE: imu sample too old" in r.fw.arm_wait_text()
    assert "imu.max_sample_age_ms = 40" in status_line(r.fw, 0, 1.0)


def test_sample_age_over_the_limit_while_airborne_is_a_fault(cfg: Config) -> None:
    c = replace(cfg, imu=replace(cfg.imu, max_age_ms=100.0))     # only the sample age can see it
    r = Rig(c, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                            faults=(ImuFault(ImuFaultKind.LATENCY_SPIKE, 0.4, 1.0, 0.050),)))
    r.airborne()
    assert r.until(State.FAULT, 400) is State.FAULT
    assert r.fw.sm.fault_reason == "imu sample too old" and r.fw.sm.armed_faults == 1


# --------------------------------------------------------------- §3 start-up waits -----------
@pytest.mark.parametrize("slow", [{"interval_ignore_s": 1.0}, {"interval_apply_delay_s": 1.0}],
                         ids=["drop-then-ack", "ack-then-apply-late"])
def test_a_slow_autopilot_is_waited_for_and_then_armed(cfg: Config, slow: dict[str, float]) -> None:
    """50 Hz until SET_MESSAGE_INTERVAL is honoured ~1 s later. Before: IMU_STALE latched in IDLE at
    the first 20 ms gap, the pending --arm was gone, the run stayed in FAULT."""
    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=50.0, highres_rate_hz=50.0, heartbeat_rate_hz=1.0, **slow))
    r.fw.arm()
    assert r.cycles(500) is State.IDLE and r.fw.sm.arm_pending
    line = status_line(r.fw, 0, 1.0)
    assert "arm pending: imu: attitude every 20.0 ms" in line, line
    assert r.until(State.ARMED, 1500) is State.ARMED
    assert r.fw.sm.transitions == 1 and r.fw.sm.armed_faults == 0   # IDLE → ARMED, nothing latched


def test_an_autopilot_that_ignores_the_request_gets_the_documented_status(cfg: Config) -> None:
    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=50.0, highres_rate_hz=50.0, ignore_message_interval=True))
    r.fw.arm()
    assert r.cycles(3000) is State.IDLE
    line = status_line(r.fw, 0, 1.0)
    assert ("attitude every 20.0 ms from autopilot 1/1, imu.max_age_ms = 5 (stream requests "
            "acknowledged: 0/2)") in line, line
    assert r.fw.sm.fault_code == 0 and "IMU_STALE" not in line


def test_a_pre_arm_condition_clears_by_itself_but_latches_while_armed(cfg: Config) -> None:
    nan = ImuFault(ImuFaultKind.NAN, 0.10, 0.15)
    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, faults=(nan,)))
    r.cycles(120)
    assert r.fw.state is State.IDLE and r.fw.wait_code != 0 and "IMU_INVALID" in r.fw.arm_wait_text()
    r.cycles(200)                                     # the NaN window ended: nothing to clear
    assert r.fw.wait_code == 0 and r.fw.sm.fault_code == 0
    r.airborne()
    r2 = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                               faults=(ImuFault(ImuFaultKind.NAN, 0.40, 0.45),)))
    r2.airborne()
    assert r2.until(State.FAULT, 300) is State.FAULT and r2.fw.sm.armed_faults == 1
    r2.cycles(200)
    assert r2.fw.state is State.FAULT                 # latched while armed


def test_arm_never_armed_exits_4_with_one_line_naming_the_reason(cfg: Config,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """The autopilot has another system id (before: exit 0, nothing on stderr)."""
    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, system_id=2))
    r.fw.arm()
    r.cycles(300)
    assert exit_status(r.fw, arm_requested=True) == EXIT_NEVER_ARMED == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("agro run: exit 4: never armed: imu: ")
    assert "no attitude stream from autopilot 1/1 yet" in err[0] and "foreign 2/1" in err[0]
    assert exit_status(r.fw) == 0                      # no --arm: nothing was promised


def test_an_armed_run_is_not_never_armed(cfg: Config) -> None:
    r = Rig(cfg)
    r.airborne()
    r.fw.disarm()
    r.cycles(2)
    assert exit_status(r.fw, arm_requested=True) == 0
    assert EXIT_NEVER_ARMED not in (0, 1, 2, EXIT_FAULT, 130)


def test_exit_code_4_is_documented() -> None:
    from tests.conftest import REPO

    ops = (REPO / "docs" / "operations.md").read_text()
    readme = (REPO / "README.md").read_text()
    assert "| command | 0 | 1 | 2 | 3 | 4 |" in ops and "`--arm` given, never armed" in ops
    assert EXIT_NEVER_ARMED == 4 and "docs/operations.md#3-exit-codes" in readme   # the one table
