"""The firmware with the real drivers and protocols: build_firmware → OdriveDriver on python-can
virtual buses against hil.robot.odrive_sim.SimOdrive, MavlinkImu over a MemoryLink against
hil.robot.imu_sim.ImuSimulator, all in lockstep on a SimClock. Faults are injected in the
simulators; what the simulated ODrives decode from the wire is checked."""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Iterator
from dataclasses import replace

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.mavlink_imu import OFFSET_LEAK_PPM, MavlinkImu
from drivers.mavlink_link import MemoryLink
from drivers.odrive import OdriveDriver
from firmware_py.assembly import build_firmware, motor_groups
from firmware_py.clock import SimClock
from firmware_py.config import Config
from firmware_py.firmware import Firmware
from firmware_py.state_machine import FaultCode, State
from hil.robot.imu_sim import ImuFault, ImuFaultKind, ImuSimConfig, ImuSimulator
from hil.robot.odrive_sim import SimOdrive

_IDS = itertools.count()
_RIGS: list[Rig] = []


@pytest.fixture(autouse=True)
def _close_rigs() -> Iterator[None]:
    yield
    while _RIGS:
        r = _RIGS.pop()
        r.fw.shutdown()
        for sim in r.sims.values():
            sim.bus.shutdown()
G = 9.80665
P_NS = 1_000_000


class FailingBus(can.BusABC):
    """Forwards to a virtual bus; ``fail`` makes every send raise (like ENOBUFS / bus-off)."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.fail = False
        self.channel_info = "failing"
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.fail:
            raise can.CanOperationError("No buffer space available [Error Code 105]")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.inner.recv(timeout), False

    def shutdown(self) -> None:
        self.inner.shutdown()
        super().shutdown()


class Rig:
    """Firmware + SimOdrive per bus + ImuSimulator, advanced by the SimClock."""

    def __init__(self, cfg: Config, imu_cfg: ImuSimConfig | None = None, law: str = "pd") -> None:
        tag = f"rt-{os.getpid()}-{next(_IDS)}"
        self.cfg = cfg
        self.fw_bus: dict[str, FailingBus] = {}
        self.sims: dict[str, SimOdrive] = {}
        for b in cfg.can.buses:
            ch = f"{tag}-{b.name}"
            self.fw_bus[b.name] = FailingBus(can.Bus(interface="virtual", channel=ch))
            nodes = [m.node_id for m in cfg.motors if m.bus == b.name]
            self.sims[b.name] = SimOdrive(can.Bus(interface="virtual", channel=ch), nodes)
        link = MemoryLink()
        self.imu_sim = ImuSimulator(link.sim_end(), imu_cfg or ImuSimConfig(attitude_rate_hz=1000.0,
                                                                            highres_rate_hz=1000.0))
        self.attitude = [0.02, -0.03, 0.01]
        self.rates = [0.1, -0.2, 0.05]
        self.accel = [0.0, 0.0, -G]             # FRD, at rest
        self.clock = SimClock(0, self.on_advance)
        self.clock.next_event = self.imu_sim.next_visible_ns   # the IMU-locked loop jumps, not polls
        self.zero_checks: list[int] = []
        self.fw: Firmware = build_firmware(cfg, self.clock, buses=self.fw_bus,
                                           imu=MavlinkImu(cfg.imu, transport=link.firmware_end()), law=law)
        self.sent_by_sim: list[tuple[int, dict[str, list[float]]]] = []
        self.fw.on_shutdown.extend(b.shutdown for b in self.fw_bus.values())
        _RIGS.append(self)

    def on_advance(self, t0: int, t1: int) -> None:
        for sim in self.sims.values():
            sim.process(t0)               # handle what the firmware sent at t0, emit due frames
        self.sent_by_sim.append((t0, {n: list(s.torque_cmd_nm) for n, s in self.sims.items()}))
        for sim in self.sims.values():    # feedback for the steering joints at the nominal angles
            for i, node in enumerate(sim.node_ids):
                m = next(m for m in self.cfg.motors if m.node_id == node and m.bus in self.sims
                         and self.sims[m.bus] is sim)
                if m.role == "steer":
                    d = math.radians(self.cfg.robot.steer_deg[(m.index - 1) % 2])
                    sim.set_feedback(i, d / (2 * math.pi), 0.0)
        self.imu_sim.tick(t1, self.attitude, self.rates, self.accel)

    def cycles(self, n: int) -> State:
        self.fw.run(max_cycles=n)
        return self.fw.state

    def until(self, state: State, max_cycles: int) -> State:
        """One cycle at a time until the firmware is in ``state`` (at most ``max_cycles``)."""
        for _ in range(max_cycles):
            if self.cycles(1) is state:
                break
        return self.fw.state

    def sim_torques(self) -> dict[str, float]:
        """Motor name → torque the simulated ODrive decoded from the latest frame."""
        out = {}
        for name, sim in self.sims.items():
            for i, node in enumerate(sim.node_ids):
                m = next(m for m in self.cfg.motors if m.bus == name and m.node_id == node)
                out[m.name] = sim.torque_cmd_nm[i]
        return out

    def airborne(self) -> None:
        self.fw.arm()
        assert self.cycles(300) is State.ARMED, self.fw.sm.fault_reason
        assert all(d.ready for d in self.fw.drivers)
        self.fw.launch()
        assert self.cycles(2) is State.AIRBORNE


def flush_sims(r: Rig) -> None:
    for sim in r.sims.values():
        sim.process(r.clock.now_ns())


def test_build_firmware_groups_motors_per_bus_and_protocol(cfg: Config) -> None:
    r = Rig(cfg)
    groups = motor_groups(cfg)
    assert [(k, [m.name for m in v]) for k, v in groups.items()] == [
        (("can0", "odrive"), ["hub1", "hub2", "hub3", "hub4"]),
        (("can1", "odrive"), ["steer1", "steer2", "steer3", "steer4"])]
    assert [type(d) for d in r.fw.drivers] == [OdriveDriver, OdriveDriver]
    assert [d.names for d in r.fw.drivers] == [("hub1", "hub2", "hub3", "hub4"),
                                              ("steer1", "steer2", "steer3", "steer4")]


def test_start_up_arm_and_torque_reaches_the_simulated_odrives(cfg: Config) -> None:
    r = Rig(cfg)
    r.airborne()
    r.cycles(5)
    flush_sims(r)
    got = r.sim_torques()
    act = dict(zip(r.fw.names, r.fw.actuator_nm, strict=True))
    assert any(abs(v) > 0.1 for v in act.values())
    for name, t in act.items():        # sign 1, gear 1: the f32 on the wire is the output torque
        assert got[name] == pytest.approx(t, rel=1e-6, abs=1e-6)


def _assert_zero_on_the_wire_in_the_fault_cycle(r: Rig, code: FaultCode) -> None:
    fw = r.fw
    t_fault = fw.sm.entered_ns
    assert fw.state is State.FAULT and fw.sm.fault_code is code, fw.sm.fault_reason
    # what the simulated ODrives decoded right after the faulting cycle (processed at t_fault)
    after = dict(r.sent_by_sim).get(t_fault, None)
    flush_sims(r)
    final = r.sim_torques()
    assert all(v == 0.0 for v in final.values())
    if after is not None:
        assert all(v == 0.0 for vals in after.values() for v in vals), after
    # one cycle earlier torque was still commanded (so the zero came from this fault): what the
    # simulated ODrives held at the last advance before the faulting cycle (fixed grid: t_fault − P_NS)
    before = next((v for t, v in reversed(r.sent_by_sim) if t < t_fault), None)
    assert before is not None and any(v != 0.0 for vals in before.values() for v in vals)


def test_heartbeat_loss_faults_and_zeroes_every_axis(cfg: Config) -> None:
    r = Rig(cfg)
    r.airborne()
    r.sims["can1"].stop_heartbeat(2)
    r.until(State.FAULT, 200)
    # a silent node's feedback ages past can.feedback_timeout_ms (30) before its heartbeat timeout (50)
    _assert_zero_on_the_wire_in_the_fault_cycle(r, FaultCode.FEEDBACK_STALE)
    assert r.fw.sm.fault_reason.startswith("steer3: position feedback stale")


def test_axis_error_faults(cfg: Config) -> None:
    r = Rig(cfg)
    r.airborne()
    r.sims["can0"].inject_error(1)
    r.until(State.FAULT, 100)
    _assert_zero_on_the_wire_in_the_fault_cycle(r, FaultCode.DRIVER)
    assert "hub2" in r.fw.sm.fault_reason


def test_send_failure_faults_and_zeroes_the_other_bus(cfg: Config) -> None:
    r = Rig(cfg)
    r.airborne()
    r.fw_bus["can0"].fail = True
    r.cycles(1)
    fw = r.fw
    assert fw.state is State.FAULT and fw.sm.fault_code is FaultCode.CAN_SEND
    assert "No buffer space" in fw.sm.fault_reason
    flush_sims(r)
    got = r.sim_torques()
    assert all(got[f"steer{i}"] == 0.0 for i in range(1, 5))   # the healthy bus got zero this cycle


@pytest.mark.parametrize(("kind", "code"), [(ImuFaultKind.NAN, FaultCode.IMU_INVALID),
                                            (ImuFaultKind.DROPOUT, FaultCode.IMU_STALE)])
def test_imu_faults_from_the_simulator(cfg: Config, kind: ImuFaultKind, code: FaultCode) -> None:
    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                              faults=(ImuFault(kind, 0.4),)))
    r.airborne()
    assert r.clock.now_ns() < 400 * P_NS
    r.until(State.FAULT, 200)
    _assert_zero_on_the_wire_in_the_fault_cycle(r, code)


def test_imu_fault_text_names_the_rejected_field(cfg: Config) -> None:
    """`agro run` prints which field of which message was rejected, not only 'imu invalid data'."""
    from firmware_py.commands.run import fault_text

    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                              faults=(ImuFault(ImuFaultKind.NAN, 0.4),)))
    r.airborne()
    r.until(State.FAULT, 200)
    text = fault_text(r.fw)
    assert text.startswith("IMU_INVALID: imu invalid data [")
    assert "last rejected: ATTITUDE." in text and "not finite" in text


def test_shutdown_leaves_every_axis_idle_with_zero_torque(cfg: Config) -> None:
    r = Rig(cfg)
    r.airborne()
    r.cycles(3)
    r.fw.shutdown()
    flush_sims(r)
    assert all(v == 0.0 for v in r.sim_torques().values())
    assert all(sim.axis_state(i) == 1 for sim in r.sims.values() for i in range(len(sim.node_ids)))


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(att=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       rates=st.lists(st.floats(-30.0, 30.0), min_size=3, max_size=3))
def test_no_frame_on_the_wire_exceeds_its_motor_limit(cfg: Config, att: list[float],
                                                      rates: list[float]) -> None:
    r = Rig(replace(cfg, loop=replace(cfg.loop, telemetry_ring=16)), law="bs")
    r.airborne()
    r.attitude[:] = att
    r.rates[:] = rates
    r.cycles(5)
    flush_sims(r)
    lim = {m.name: m.torque_limit_nm for m in cfg.motors}
    for _, snap in r.sent_by_sim:
        for bus, vals in snap.items():
            for node, v in zip(r.sims[bus].node_ids, vals, strict=True):
                name = next(m.name for m in cfg.motors if m.bus == bus and m.node_id == node)
                assert math.isfinite(v) and abs(v) <= lim[name]


def test_mixed_protocols_odrive_hubs_and_mit_steering(cfg: Config, raw_cfg: dict) -> None:  # type: ignore[type-arg]
    """The steering joints as CubeMars AK (MIT mode) on can1: build_firmware picks MitDriver, the
    firmware flies on it, and δ comes from the MIT position replies."""
    from drivers.mit import MitDriver
    from firmware_py.config import parse_config
    from hil.robot.mit_sim import SimMit

    for m in raw_cfg["motor"]:
        if m["role"] == "steer":
            m["protocol"] = "mit"
    mcfg = parse_config(raw_cfg)
    tag = f"mix-{os.getpid()}-{next(_IDS)}"
    fw_buses = {b.name: can.Bus(interface="virtual", channel=f"{tag}-{b.name}") for b in mcfg.can.buses}
    odrv = SimOdrive(can.Bus(interface="virtual", channel=f"{tag}-can0"),
                     [m.node_id for m in mcfg.motors_by_role("hub")])
    steer_ms = mcfg.motors_by_role("steer")
    mit_sim = SimMit(can.Bus(interface="virtual", channel=f"{tag}-can1"), [m.node_id for m in steer_ms])
    d = [math.radians(v) for v in mcfg.robot.steer_deg]
    angles = [d[0] + 0.1, d[1] - 0.1, d[0] + 0.1, d[1] - 0.1]     # not the nominal ±45°
    for i, a in enumerate(angles):
        mit_sim.set_feedback(i, a, 0.0)
    link = MemoryLink()
    imu_sim = ImuSimulator(link.sim_end(), ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0))

    def on_advance(t0: int, t1: int) -> None:
        odrv.process(t0)
        mit_sim.process(t0)
        imu_sim.tick(t1, [0.02, -0.03, 0.01], [0.0, 0.0, 0.0], [0.0, 0.0, -G])

    clock = SimClock(0, on_advance)
    fw = build_firmware(mcfg, clock, buses=fw_buses, imu=MavlinkImu(mcfg.imu, transport=link.firmware_end()),
                        law="pd")
    try:
        assert sorted(type(x).__name__ for x in fw.drivers) == ["MitDriver", "OdriveDriver"]
        assert isinstance(fw.drivers[1], MitDriver)
        fw.arm()
        fw.run(max_cycles=300)
        assert fw.state is State.ARMED, fw.sm.fault_reason
        fw.launch()
        fw.run(max_cycles=5)
        assert fw.state is State.AIRBORNE
        assert fw.delta_rad == pytest.approx([d[0] + 0.1, d[1] - 0.1], abs=2e-3)   # 16-bit position
        mit_sim.process(clock.now_ns())
        act = dict(zip(fw.names, fw.actuator_nm, strict=True))
        tol = 2 * 18.0 / 4095      # one 12-bit torque step of the default ±18 N·m range, ×2
        for i, m in enumerate(steer_ms):
            assert mit_sim.torque_cmd_nm[i] == pytest.approx(act[m.name], abs=tol)
        assert any(abs(act[m.name]) > 0.05 for m in steer_ms)
        fw.shutdown()
        mit_sim.process(clock.now_ns())
        assert mit_sim.torque_cmd_nm == [0.0] * 4 and not any(mit_sim.motor_mode)
    finally:
        fw.shutdown()
        for b in fw_buses.values():
            b.shutdown()
        odrv.bus.shutdown()
        mit_sim.bus.shutdown()


def test_clock_stall_between_start_and_first_cycle_still_arms(cfg: Config) -> None:
    """300 ms pass between fw.start() (start-up requests sent) and the first cycle, as when
    mlockall / SCHED_FIFO set-up runs late; the peers are healthy and keep sending. The
    drivers' start-up window opens at the first cycle's receive, so the run arms."""
    r = Rig(cfg)
    r.fw.start()
    for _ in range(300):                      # the peers run, the firmware does not
        r.clock.advance(P_NS)
    assert r.clock.now_ns() == 300 * P_NS
    r.fw.arm()
    r.until(State.ARMED, 600)
    assert r.fw.state is State.ARMED, r.fw.sm.fault_reason
    assert r.fw.sm.fault_code is FaultCode.NONE and r.fw.sm.transitions == 1


def test_start_up_window_is_judged_after_the_first_receive(cfg: Config) -> None:
    """Silent peers still fault: heartbeat_timeout_ms after the first cycle, not before it."""
    r = Rig(cfg)
    for sim in r.sims.values():
        for i in range(len(sim.axes)):
            sim.stop_heartbeat(i)
    r.fw.start()
    r.clock.advance(300 * P_NS)
    assert r.cycles(1) is State.IDLE                     # first cycle: nothing judged yet
    timeout_cycles = round(cfg.can.heartbeat_timeout_ms)
    r.cycles(timeout_cycles)
    assert r.fw.state is State.IDLE
    r.cycles(2)
    assert r.fw.state is State.FAULT and "no heartbeat within" in r.fw.sm.fault_reason


# ---- one autopilot, the fault window at latch, the sample's own age ------------------------------

def test_a_link_that_only_hears_a_foreign_system_never_arms_and_says_why(cfg: Config) -> None:
    from firmware_py.commands.run import status_line

    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, system_id=2))
    r.fw.arm()
    assert r.cycles(500) is State.IDLE
    assert r.fw.sample.updates == 0 and r.fw.max_abs_torque_nm == 0.0
    line = status_line(r.fw, 0, 1.0)
    assert "arm pending" in line and "no attitude stream from autopilot 1/1 yet" in line
    assert "foreign 2/1: " in line


def test_mirrored_second_system_does_not_change_a_single_torque(cfg: Config) -> None:
    def torques(sim_cfg: ImuSimConfig) -> list[list[float]]:
        r = Rig(cfg, sim_cfg)
        r.airborne()
        out = []
        for _ in range(50):
            r.cycles(1)
            out.append(list(r.fw.actuator_nm))
        assert r.fw.state is State.AIRBORNE
        return out

    base = ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0)
    clean = torques(base)
    mirrored = torques(replace(base, foreign_system=2, foreign_mirror=True))
    assert any(abs(v) > 0.1 for row in clean for v in row)
    assert mirrored == clean


def test_fault_text_shows_the_window_at_latch_and_stale_faults_carry_none(cfg: Config) -> None:
    from firmware_py.commands.run import fault_text

    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                              faults=(ImuFault(ImuFaultKind.SEQ_GAP, 0.4, 0.45, 0.6),)))
    r.airborne()
    r.until(State.FAULT, 200)
    assert r.fw.sm.fault_code is FaultCode.IMU_INVALID
    text = fault_text(r.fw)
    latched = r.fw.imu.fault_detail()
    lost_at_latch = int(text.split("lost ")[1].split(" ")[0])
    assert lost_at_latch >= cfg.imu.seq_gap_fault
    r.cycles(300)                                   # the window has long been clean again
    assert r.fw.imu.fault_detail(latched=False).startswith(f"last {cfg.imu.seq_gap_window} frames: lost 0 ")
    assert fault_text(r.fw) == text and r.fw.imu.fault_detail() == latched
    # a stale IMU: no frame window in the text
    s = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0,
                              faults=(ImuFault(ImuFaultKind.LATENCY_SPIKE, 0.4, 0.401, 0.05),)))
    s.airborne()
    s.until(State.FAULT, 200)
    assert s.fw.sm.fault_code is FaultCode.IMU_STALE
    assert fault_text(s.fw) == "IMU_STALE: imu attitude stale"


def test_status_line_age_is_the_samples_own_age_not_the_receive_delay(cfg: Config) -> None:
    """The simulator stamps each sample at its sampling instant and delivers it 2 ms later (the
    first samples 0 ms late: the min-filter learns the fastest delivery as 0; this autopilot does not
    answer TIMESYNC, tests/test_ages.py has one that does)."""
    from firmware_py.commands.run import status_line

    r = Rig(cfg, ImuSimConfig(attitude_rate_hz=1000.0, highres_rate_hz=1000.0, answer_timesync=False,
                              faults=(ImuFault(ImuFaultKind.LATENCY_SPIKE, 0.1, 0.3, 0.002),)))
    r.cycles(50)
    r.cycles(150)                                   # inside the 2 ms extra latency
    assert r.fw.imu_age_ns == 0                     # just received: the old "age"
    # but sampled 2 ms ago, less the estimate's leak (OFFSET_LEAK_PPM of the 100 ms since the change)
    leak_ns = OFFSET_LEAK_PPM * 100 * P_NS // 1_000_000
    assert 2 * P_NS - leak_ns - 1000 <= r.fw.imu_sample_age_ns <= 2 * P_NS
    line = status_line(r.fw, 0, 1.0)
    assert "(rx→step 0.00 ms, min-filter)" in line and f"age {r.fw.imu_sample_age_ns / 1e6:.2f} ms" in line
