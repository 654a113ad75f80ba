"""The lockstep HIL's fast paths are the slow code's twins, bit for bit.

- :func:`hil.robot.body.rk4_period_scalar` against :func:`hil.robot.plant.rk4_period` (``agro sim``'s RK4);
- ``SimRobot._deriv_fixed`` (steering dynamics off) against the general ``SimRobot._deriv``
  for every feature combination, and the cached geometry against a fresh computation;
- :class:`hil.runners.rig.SimPort` against the python-can ``VirtualBus`` nodes it replaces: what a
  sniffing VirtualBus on the channel receives, and what the firmware's VirtualBus receives.
"""

from __future__ import annotations

import itertools
import math
import random
import struct

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import Config
from firmware_py.model import AxisModel
from hil.robot.body import N_STATE, RobotFeatures, SimRobot, Throw, _axle, rk4_period_scalar
from hil.robot.plant import rk4_period
from hil.runners.lockstep import unique_channel
from hil.runners.rig import SimPort
from tests.bus_helpers import drain


def bits(values: tuple[float, ...] | list[float]) -> list[bytes]:
    return [struct.pack("<d", v) for v in values]


finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=200, deadline=None)
@given(s=st.lists(finite, min_size=6, max_size=6), u=st.lists(finite, min_size=3, max_size=3),
       acc=st.lists(st.sampled_from([0.0, -0.0, 1.5, -2.25]), min_size=3, max_size=3),
       n=st.integers(1, 12), dt=st.sampled_from([1e-3, 2.5e-4, 7.3e-4]))
def test_scalar_rk4_is_bit_identical_to_the_plant_rk4(cfg: Config, s: list[float], u: list[float],
                                                    acc: list[float], n: int, dt: float) -> None:
    m = AxisModel.nominal(cfg.robot)
    ref = rk4_period(s, u, acc, m.coriolis, m.inv_j1, dt, n)
    got = rk4_period_scalar(s, u, acc, m.coriolis, m.inv_j1, dt, n)
    assert bits(got) == bits(ref)


def test_scalar_rk4_with_zero_states_keeps_signed_zeros(cfg: Config) -> None:
    m = AxisModel.nominal(cfg.robot)
    for s in ([0.0] * 6, [-0.0] * 6, [-0.0, 0.0, -0.0, 0.0, -0.0, 0.0]):
        for u in ([0.0, 0.0, 0.0], [-0.0, -0.0, -0.0], [1.0, -0.0, 0.0]):
            ref = rk4_period(s, u, (0.0, 0.0, 0.0), m.coriolis, m.inv_j1, 1e-3, 10)
            got = rk4_period_scalar(s, u, (0.0, 0.0, 0.0), m.coriolis, m.inv_j1, 1e-3, 10)
            assert bits(got) == bits(ref)


FEATURES = [RobotFeatures(dynamics=dyn, wheel_momentum=wm, speed_limit=sl, lag_s=lag, inertia_scale=k)
            for dyn, wm, sl, lag, k in itertools.product(("paper", "rigid"), (False, True), (False, True),
                                                         (0.0, 0.002), (1.0, 1.2))]


@pytest.mark.parametrize("features", FEATURES, ids=lambda f: f"{f.dynamics}-wm{int(f.wheel_momentum)}"
                         f"-sl{int(f.speed_limit)}-lag{f.lag_s}-k{f.inertia_scale}")
def test_fixed_steering_derivative_is_bit_identical_to_the_general_one(cfg: Config,
                                                                      features: RobotFeatures) -> None:
    rng = random.Random(f"{features.dynamics}-{features.lag_s}")   # str seed: stable across processes
    robot = SimRobot(cfg.robot, features, Throw(), [0.1, -0.2, 0.3], [0.5, -1.0, 2.0], fast_path=False)
    for _ in range(200):
        s = list(robot.state)
        for i in range(6):
            s[i] = rng.uniform(-3.0, 3.0)
        for i in range(6, 10):          # wheel spin (beyond the 150 rad/s knee sometimes)
            s[i] = rng.uniform(-400.0, 400.0)
        for i in range(18, N_STATE):    # lagged torques
            s[i] = rng.uniform(-20.0, 20.0)
        robot.tau_cmd_nm[:] = [rng.uniform(-30.0, 30.0) for _ in range(8)]
        if rng.random() < 0.1:
            robot.tau_cmd_nm[rng.randrange(8)] = 0.0
        assert bits(robot._deriv_fixed(s)) == bits(robot._deriv(s))


def test_fixed_steering_integration_matches_the_general_model(cfg: Config) -> None:
    """Whole runs: the fast stepping (fixed-δ derivative, cached geometry) against a robot whose
    geometry cache is defeated and whose RK4 uses the general derivative."""
    f = RobotFeatures(dynamics="rigid", wheel_momentum=True, speed_limit=True, lag_s=0.002, substeps=5)
    a = SimRobot(cfg.robot, f, Throw(), [-0.39, 0.39, 0.0], [1.0, -2.0, 0.5])
    b = SimRobot(cfg.robot, f, Throw(), [-0.39, 0.39, 0.0], [1.0, -2.0, 0.5])
    b._deriv_fixed = b._deriv                          # type: ignore[method-assign]
    b._rk4_fixed = b._rk4                              # type: ignore[method-assign]
    a.state[14] = b.state[14] = -0.0                   # a signed zero δ̇: the fast path must not run
    assert not a._constants_unsigned()
    rng = random.Random(7)
    for _ in range(300):
        cmd = [rng.uniform(-10.0, 10.0) for _ in range(8)]
        a.tau_cmd_nm[:] = cmd
        b.tau_cmd_nm[:] = cmd
        a.advance(1e-3)
        b._geo_delta = None                            # recompute the geometry every time
        b.advance(1e-3)
        assert bits(a.state) == bits(b.state)
        assert bits(a.wheel_angle_rad) == bits(b.wheel_angle_rad)
        if _ == 100:                                   # from here on the constant-skipping RK4
            a.state[14] = b.state[14] = 0.0
            assert a._constants_unsigned()
    # the cached wheel speeds are the closed form ω_abs,i − s_i·Ω with fresh trig
    s = a.state
    fresh = [s[6 + i] + (_axle(i, s[10 + i])[0] * s[3] + _axle(i, s[10 + i])[1] * s[4]) for i in range(4)]
    assert bits(a.wheel_speed_rad_s()) == bits(fresh)


def test_steering_dynamics_geometry_follows_delta(cfg: Config) -> None:
    f = RobotFeatures(dynamics="rigid", steering_dynamics=True, wheel_momentum=True)
    r = SimRobot(cfg.robot, f, Throw(), [0.0, 0.0, 0.0], [0.0, 0.0, 0.0])
    r.tau_cmd_nm[4:8] = [0.5, -0.5, 0.5, -0.5]
    before = r.wheel_speed_rad_s()
    r.set_wheel_speed(0, 10.0)
    for _ in range(50):
        r.advance(1e-3)
    assert r.delta_rad != [math.radians(45.0), math.radians(-45.0)] * 2
    s = r.state
    fresh = [s[6 + i] + (_axle(i, s[10 + i])[0] * s[3] + _axle(i, s[10 + i])[1] * s[4]) for i in range(4)]
    assert r.wheel_speed_rad_s() == fresh and fresh != before


# ------------------------------------------------------------------ SimPort ---
def frames(msgs: list[can.Message]) -> list[tuple[int, bytes, bool, bool]]:
    return [(m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_remote_frame) for m in msgs]



def test_sim_port_sees_and_sends_what_virtual_bus_nodes_would() -> None:
    ch = unique_channel("simport-test")
    fw = can.Bus(interface="virtual", channel=ch)
    sniffer = can.Bus(interface="virtual", channel=ch)
    flood = can.Bus(interface="virtual", channel=ch)
    port = SimPort(ch, "hub")
    try:
        buf = bytearray(8)
        fw_msg = can.Message(arbitration_id=0x2E, is_extended_id=False, data=buf)
        sent_fw = []
        for k in range(5):                              # the firmware reuses one preallocated frame
            struct.pack_into("<fxxxx", buf, 0, k * 0.5)
            fw.send(fw_msg)
            sent_fw.append(bytes(buf))
        hb = b"\x00\x00\x00\x00\x08\x00\x00\x01"
        port.send(can.Message(arbitration_id=0x21, is_extended_id=False, data=hb))
        flood.send(can.Message(arbitration_id=0x1ABCDE, is_extended_id=True, data=b"\xff" * 8))
        fw.send(can.Message(arbitration_id=0x23, is_extended_id=False, is_remote_frame=True, dlc=8))

        seen_by_sniffer = frames(drain(sniffer))
        assert [(a, d) for a, d, _, _ in seen_by_sniffer] == port.traffic
        assert len(port.traffic) == 8
        # the simulator's inbox: the firmware's and the flood's frames, not its own
        rx = drain(port)
        assert frames(rx) == [f for f in seen_by_sniffer if f[0] != 0x21]
        assert [bytes(m.data) for m in rx[:5]] == sent_fw    # copies, not the reused buffer
        # the firmware receives the port's frame (and the flood's) as a VirtualBus delivers it
        got = drain(fw)
        assert frames(got) == [(0x21, hb, False, False),
                               (0x1ABCDE, b"\xff" * 8, True, False)]
        assert got[0].is_rx and got[0].channel == ch and got[0].timestamp > 0
        assert port.recv(timeout=0) is None
    finally:
        for b in (fw, sniffer, flood):
            b.shutdown()
        port.shutdown()
    from can.interfaces import virtual
    assert ch not in virtual.channels


def test_lockstep_traffic_is_reproducible_and_complete(cfg: Config) -> None:
    """Two runs with the same seed (frames dropped at random): identical frame logs from the
    SimPort-based sniffer, which hold the firmware's torque frames and the drivers' heartbeats."""
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    sc = load_scenario("can-drop")
    a = run_lockstep(cfg, sc, "abs", seed=5)
    b = run_lockstep(cfg, sc, "abs", seed=5)
    assert a.frame_log == b.frame_log and a.series.attitude_rad == b.series.attitude_rad
    assert any(arb & 0x1F == 0x0E for _t, _b, arb, _d in a.frame_log)      # Set_Input_Torque
    assert any(arb & 0x1F == 0x01 for _t, _b, arb, _d in a.frame_log)      # Heartbeat
    assert a.frames_received == len(a.frame_log)
