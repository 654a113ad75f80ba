"""One receive demultiplexer per bus (drivers/bus_fanout.py): an ODrive and an AK motor on one bus.

Unit tests of the routing (by the protocols' own filters), of the once-per-cycle drain and of
receive errors; the two real drivers on one virtual bus with simulated peers; the config check
that refuses a layout where one frame id would belong to both protocols; and the lockstep HIL
flying config/examples/mixed-bus.toml (before the fan-out: "steer2 (MIT id 6): no reply").
"""

from __future__ import annotations

import itertools
import subprocess
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import pytest

from drivers import cansimple as cs
from drivers import mit
from drivers.bus_fanout import BusFanout, filter_ids
from drivers.canid import CAN_ERR_BUSOFF
from drivers.errors import BusError
from drivers.mit import MitDriver
from drivers.odrive import OdriveDriver
from drivers.protocols import rx_filters
from firmware_py.config import Config, ConfigError, load_config, load_raw, parse_config
from tests.bus_helpers import drain

REPO = Path(__file__).resolve().parent.parent
MIXED = REPO / "config" / "examples" / "mixed-bus.toml"
MS = 1_000_000
_ch = itertools.count()


class ListBus(can.BusABC):
    """A bus whose receive queue the test fills; counts recv calls; can raise once."""

    def __init__(self) -> None:
        self.rx: list[can.Message] = []
        self.sent: list[can.Message] = []
        self.recv_calls = 0
        self.raise_at: int | None = None      # raise on the n-th recv call
        self._periodic_tasks = []
        self._filters = None
        self._is_shutdown = False
        self.channel_info = "list"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        self.recv_calls += 1
        if self.raise_at is not None and self.recv_calls == self.raise_at:
            raise OSError("not a CAN frame")
        return self.rx.pop(0) if self.rx else None

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), True

    def shutdown(self) -> None:
        self._is_shutdown = True

    def __del__(self) -> None:
        return None


def _msg(arb: int, data: bytes = bytes(8), **kw: Any) -> can.Message:
    return can.Message(arbitration_id=arb, is_extended_id=kw.pop("is_extended_id", False), data=data, **kw)



def test_filters_of_each_protocol_claim_exactly_its_ids() -> None:
    assert filter_ids(cs.rx_filters([2])) == list(range(64, 96))        # node 2: 2 << 5 | cmd
    assert filter_ids(mit.rx_filters([6, 8])) == [0, 6, 8]              # replies to 0, own command ids
    assert filter_ids([]) == []
    with pytest.raises(BusError, match="11-bit"):
        filter_ids([{"can_id": 0x1000, "can_mask": 0x1FFFFFFF, "extended": True}])


def test_each_view_gets_only_its_frames_error_frames_reach_all_unclaimed_go_to_the_first() -> None:
    real = ListBus()
    fan = BusFanout(real, "can1")
    od = fan.view("odrive", cs.rx_filters([2]))
    ak = fan.view("mit", mit.rx_filters([6]))
    hb = _msg(cs.arbitration_id(2, cs.Cmd.HEARTBEAT))
    enc = _msg(cs.arbitration_id(2, cs.Cmd.GET_ENCODER_ESTIMATES))
    reply = _msg(mit.DEFAULT_MASTER_ID, mit.encode_reply(6, mit.MitRanges(), 0.1, 0.0, 0.0))
    echo = _msg(6, mit.ENTER_MOTOR_MODE)
    unknown = _msg(0x7F0)
    ext = _msg(0x1234567, is_extended_id=True)
    err = can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True, is_extended_id=True, data=bytes(8))
    real.rx[:] = [hb, reply, unknown, enc, echo, err, ext]
    assert drain(ak) == [reply, echo, err]
    assert drain(od) == [hb, unknown, enc, err, ext]
    assert fan.stats.unclaimed == 2 and fan.stats.frames == 7 and fan.stats.overflow == 0
    od.send(hb)
    assert real.sent == [hb]


def test_the_real_bus_is_drained_once_per_cycle() -> None:
    """Two drivers, each reading its view until None: per cycle one drain (frames + 1 recv calls)."""
    real = ListBus()
    fan = BusFanout(real)
    views = [fan.view("odrive", cs.rx_filters([2])), fan.view("mit", mit.rx_filters([6]))]
    for cycle in range(5):
        real.rx[:] = [_msg(cs.arbitration_id(2, cs.Cmd.HEARTBEAT)), _msg(0, bytes(8))]
        before = real.recv_calls
        got = [len(drain(v)) for v in views]
        assert got == [1, 1], cycle
        assert real.recv_calls - before == 3, cycle
    assert fan.stats.drains == 5


def test_a_receive_error_reaches_the_reader_and_the_drain_goes_on() -> None:
    real = ListBus()
    fan = BusFanout(real)
    od = fan.view("odrive", cs.rx_filters([2]))
    ak = fan.view("mit", mit.rx_filters([6]))
    a, b = _msg(0, bytes(8)), _msg(cs.arbitration_id(2, cs.Cmd.HEARTBEAT))
    real.rx[:] = [a, b]
    real.raise_at = 2                       # after the first frame
    with pytest.raises(OSError, match="not a CAN frame"):
        od.recv(timeout=0)
    assert od.recv(timeout=0) is b          # the drain continued
    assert od.recv(timeout=0) is None
    assert drain(ak) == [a]


def test_two_views_may_not_claim_one_id() -> None:
    fan = BusFanout(ListBus(), "can1")
    fan.view("odrive", cs.rx_filters([0]))          # ids 0..31, the master id 0 among them
    with pytest.raises(BusError, match=r"can1.*0x000.*'odrive'.*'mit'"):
        fan.view("mit", mit.rx_filters([6]))


def test_view_shutdown_leaves_the_real_bus_open() -> None:
    real = ListBus()
    v = BusFanout(real).view("odrive", cs.rx_filters([2]))
    v.shutdown()
    assert not real._is_shutdown


def _motor(cfg: Config, name: str, **kw: Any) -> Any:
    return replace(next(m for m in cfg.motors if m.name == name), **kw)


def test_odrive_and_mit_driver_on_one_bus_both_start(cfg: Config) -> None:
    """The two real drivers on views of one virtual bus, simulated ODrive + AK on the other end:
    both confirm start-up and get their own feedback; neither sees the other's frames as unknown."""
    from hil.robot.mit_sim import SimMit
    from hil.robot.odrive_sim import SimOdrive
    from hil.runners.rig import SharedBus

    ch = f"fanout_{next(_ch)}"
    fw_bus = can.Bus(interface="virtual", channel=ch)
    sim_shared = SharedBus(can.Bus(interface="virtual", channel=ch))
    od_m = _motor(cfg, "steer1", bus="can1", protocol="odrive", node_id=2)
    ak_m = _motor(cfg, "steer2", bus="can1", protocol="mit", node_id=6)
    try:
        fan = BusFanout(fw_bus, "can1")
        od = OdriveDriver(fan.view("odrive", rx_filters("odrive", [od_m])), [od_m], cfg.can)
        ak = MitDriver(fan.view("mit", rx_filters("mit", [ak_m])), [ak_m], cfg.can)
        sod = SimOdrive(sim_shared.port(), [2])
        sak = SimMit(sim_shared.port(), [6])
        sod.set_feedback(0, 0.25, 0.0)
        sak.set_feedback(0, -0.5, 0.0)
        od.start(0)
        ak.start(0)
        for k in range(100):
            t = k * MS
            od.poll(t)
            ak.poll(t)
            od.send_torques([0.0], t)
            ak.send_torques([0.0], t)
            sod.process(t)
            sak.process(t)
        t = 100 * MS
        assert od.ready and ak.ready
        assert od.fault_reason(t) == "" and ak.fault_reason(t) == ""
        assert od.feedback[0].pos_rad == pytest.approx(0.25 * 2 * 3.141592653589793, abs=1e-5)
        assert ak.feedback[0].pos_rad == pytest.approx(-0.5, abs=1e-3)
        assert od.stats.unknown_frames == 0 and ak.stats.unknown_frames == 0
        assert od.stats.garbage_frames == 0 and ak.stats.garbage_frames == 0
    finally:
        fw_bus.shutdown()
        sim_shared.bus.shutdown()


def _raw() -> dict[str, Any]:
    return load_raw(MIXED)              # the overlay merged on config/agro.toml


def test_config_refuses_an_odrive_node_whose_ids_hold_an_ak_id() -> None:
    raw = _raw()
    for m in raw["motor"]:
        if m["name"] == "steer1":
            m["node_id"] = 0                # ids 0..31: the master id 0 and AK id 6
    with pytest.raises(ConfigError, match=r"motor 'steer1': ODrive node 0 on bus 'can1' uses frame ids "
                                          r"0x000\.\.0x01F, which include AK motor 'steer2' \(MIT id 6\)"):
        parse_config(raw, "mixed.toml")
    for m in raw["motor"]:
        if m["name"] == "steer2":
            m["node_id"] = 40               # node 0 still holds the master id 0
    with pytest.raises(ConfigError, match="the MIT master id 0"):
        parse_config(raw, "mixed.toml")


def test_check_config_exits_2_with_one_line_on_a_conflict(tmp_path: Path) -> None:
    text = MIXED.read_text(encoding="utf-8")
    head, sep, rest = text.partition('name = "steer1"')
    rest = rest.replace("node_id = 2", "node_id = 1", 1)          # steer1: ODrive node 1, ids 32..63
    head2, sep2, rest2 = rest.partition('name = "steer2"')
    rest2 = rest2.replace("node_id = 6", "node_id = 40", 1)       # steer2: AK id 40
    text = (head + sep + head2 + sep2 + rest2).replace('base = "../agro.toml"',
                                                       f'base = "{REPO / "config" / "agro.toml"}"')
    bad = tmp_path / "bad.toml"
    bad.write_text(text, encoding="utf-8")
    r = subprocess.run([sys.executable, "-m", "firmware_py.cli", "check-config", "--config", str(bad)],
                       cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    assert "AK motor 'steer2' (MIT id 40)" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_mixed_bus_example_is_within_the_ceiling_and_mixes_protocols_per_bus() -> None:
    cfg = load_config(MIXED)
    for bus in ("can1", "can2"):
        assert sorted(m.protocol for m in cfg.motors if m.bus == bus) == ["mit", "odrive"]


@pytest.mark.slow    # 3 s (measured 2026-12-23, load 3-5): make test-slow / CI
def test_mixed_bus_example_flies_in_lockstep_hil_and_reruns_all_eight_motors(tmp_path: Path) -> None:
    """An ODrive joint and an AK joint on each of can1 and can2: arms, flies, lands upright; the
    recorded flight re-runs with 0 mismatches on every motor's torque frames."""
    from drivers.flightlog import FlightRecorder
    from drivers.logreader import load_flight
    from firmware_py.rerun import rerun_flight
    from hil.runners.lockstep import run_lockstep
    from hil.scenario import load_scenario

    cfg = load_config(MIXED)
    made: list[FlightRecorder] = []

    def factory(now_ns: Any, fw_cfg: Config, law: str) -> FlightRecorder:
        rec = FlightRecorder(tmp_path, fw_cfg.log, config=fw_cfg, law=law, clock_now_ns=now_ns)
        made.append(rec)
        return rec

    res = run_lockstep(cfg, load_scenario("paper"), "bs", recorder_factory=factory)
    s = res.summary()
    assert s["passed"] and s["outcome"] == "lands_upright", s
    assert s["fault_reason"] == "" and s["driver_unknown_frames"] == 0 and s["driver_garbage_frames"] == 0, s
    made[0].close()
    assert made[0].path is not None
    rr = rerun_flight(load_flight(made[0].path))
    assert rr.mismatches == 0
    assert sorted(rr.by_motor) == sorted(m.name for m in cfg.motors)
    assert all(c["frames"] > 100 and c["mismatches"] == 0 for c in rr.by_motor.values()), rr.by_motor
