"""``agro hil serve`` without a real-time flight: URL mapping, node selection, the wire-side
state inference, the "firmware never appeared" report (exit 2), argument errors, the runner's
config and the broken import cycle."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from drivers import cansimple as cs
from firmware_py.config import config_to_toml, load_config, load_raw, parse_config
from firmware_py.errors import ConfigError
from firmware_py.state_machine import State
from hil.runners.lockstep import unique_channel
from hil.runners.realtime import runner_config
from hil.runners.serve import FirmwareNotSeenError, ServeOptions, Server, infer_states, select_nodes
from hil.runners.serve_link import served_url
from hil.scenario import load_scenario
from tests.bus_helpers import free_udp_port

REPO = Path(__file__).resolve().parent.parent
AGRO = str(Path(sys.executable).parent / "agro")



AK_CONFIG = REPO / "config" / "examples" / "ak-steering.toml"


def _virtual_config(tmp_path: Path, port: int, heartbeat_timeout_ms: float | None = None,
                    base: Path | None = None) -> tuple[Path, dict[str, str]]:
    raw = load_raw(base)
    if heartbeat_timeout_ms is not None:
        raw["can"]["heartbeat_timeout_ms"] = heartbeat_timeout_ms
    chans = {}
    for b in raw["can"]["bus"]:
        chans[b["name"]] = unique_channel(f"serve-{b['name']}")
        b["uri"] = f"virtual:{chans[b['name']]}"
    raw["imu"]["url"] = f"udpin:127.0.0.1:{port}"
    p = tmp_path / "robot.toml"
    p.write_text(config_to_toml(raw), encoding="utf-8")
    return p, chans


# ------------------------------------------------------------------ MAVLink URL ---
def test_served_url_is_the_other_end() -> None:
    assert served_url("udpin:127.0.0.1:14550") == "udpout:127.0.0.1:14550"
    assert served_url("udpout:127.0.0.1:14551") == "udpin:127.0.0.1:14551"
    assert served_url("udpout:192.168.1.20:14550") == "udpin:0.0.0.0:14550"   # listen on P
    assert served_url("/dev/ttyUSB0,921600") == "/dev/ttyUSB0,921600"
    want = re.escape("imu.url: expected 'udpin:HOST:PORT', found 'udpin:14550'")
    with pytest.raises(ConfigError, match=want):
        served_url("udpin:14550")
    with pytest.raises(ConfigError, match="--mavlink"):
        served_url("tcp:127.0.0.1:5760")


# ------------------------------------------------------------------ node choice ---
def test_select_nodes_only_skip_and_errors() -> None:
    cfg = load_config()
    names = tuple(m.name for m in cfg.motors)
    assert select_nodes(cfg, (), ()) == names
    assert select_nodes(cfg, (), ("steer3",)) == tuple(n for n in names if n != "steer3")
    assert select_nodes(cfg, ("hub1", "hub2"), ()) == ("hub1", "hub2")
    with pytest.raises(ValueError, match=r"--skip-nodes: expected motor names .*found 'steer9'"):
        select_nodes(cfg, (), ("steer9",))
    with pytest.raises(ValueError, match="leaves no motor"):
        select_nodes(cfg, (), names)


# ------------------------------------------------------------ wire-side states ---
def _series(torques: list[float]) -> tuple[list[int], list[tuple[float, ...]]]:
    t = [k * 1_000_000 for k in range(len(torques))]
    return t, [(v,) + (0.0,) * 7 for v in torques]


def test_infer_states_control_start_fault_and_landing() -> None:
    A, R, L, F = int(State.ARMED), int(State.AIRBORNE), int(State.LANDED), int(State.FAULT)
    # release at 2 ms, impact at 8 ms; torque from 4 ms to the end -> no fault
    t, a = _series([0, 0, 0, 0, 1, 1, 1, 1, 1, 0])
    assert infer_states(t, a, 2_000_000, 8_000_000) == [A, A, A, A, R, R, R, R, L, L]
    # torque stops at 6 ms and stays zero through impact -> FAULT from 6 ms
    t, a = _series([0, 0, 0, 0, 1, 1, 0, 0, 0, 0])
    assert infer_states(t, a, 2_000_000, 8_000_000) == [A, A, A, A, R, R, F, F, F, F]
    # a zero dip that recovers is no fault
    t, a = _series([0, 0, 0, 1, 0, 1, 1, 1, 0, 0])
    assert F not in infer_states(t, a, 2_000_000, 8_000_000)
    # never any torque: never AIRBORNE, and no FAULT inferred either (a silent firmware fails)
    t, a = _series([0.0] * 10)
    assert set(infer_states(t, a, 2_000_000, 8_000_000)) == {A, L}
    # torque before the release is not a control start
    t, a = _series([1, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    assert R not in infer_states(t, a, 2_000_000, 8_000_000)


# --------------------------------------------------- the firmware never appeared ---
def test_wait_names_the_missing_parts(tmp_path: Path) -> None:
    """CAN start-up frames on can0 for all but one node, nothing on can1, no MAVLink at all."""
    port = free_udp_port()
    path, chans = _virtual_config(tmp_path, port)
    cfg = load_config(path)
    sc = load_scenario("paper")
    server = Server(cfg, sc, ServeOptions(wait_s=0.05, realtime=False))   # < the 100 ms watchdog
    fw = can.Bus(interface="virtual", channel=chans["can0"], receive_own_messages=False)
    try:
        for m in cfg.motors:
            if m.bus == "can0" and m.name != "hub3":
                fw.send(can.Message(arbitration_id=cs.arbitration_id(m.node_id, cs.Cmd.SET_AXIS_STATE),
                                    is_extended_id=False,
                                    data=cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL)))
        with pytest.raises(FirmwareNotSeenError) as ei:
            server.run()
    finally:
        fw.shutdown()
        server.close()
    text = str(ei.value)
    hub3 = next(m.node_id for m in cfg.motors if m.name == "hub3")
    assert f"hub3 (node {hub3}) never commanded to closed loop" in text
    assert "hub1" not in text and "no CAN start-up frames on bus can0" not in text
    assert f"no CAN start-up frames on bus can1 (virtual:{chans['can1']})" in text
    assert f"no MAVLink from the firmware on udpout:127.0.0.1:{port}" in text


def test_serve_cli_exit_2_when_no_firmware(tmp_path: Path) -> None:
    path, _ = _virtual_config(tmp_path, free_udp_port())
    p = subprocess.run([AGRO, "hil", "serve", "--config", str(path), "--wait", "0.3", "--json"],
                       capture_output=True, text=True, timeout=60, check=False, cwd=REPO)
    assert p.returncode == 2, p.stderr
    err = p.stderr.strip().splitlines()[-1]
    assert err.startswith("agro hil: error: no firmware within --wait 0.3 s: "
                          "no CAN start-up frames on bus can0")
    assert "no MAVLink from the firmware" in err
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize(("args", "needle"), [
    (["--repeat", "0"], "--repeat: expected an integer >= 1, found '0'"),
    (["--wait", "-1"], "--wait: expected seconds in (0, 3600], found '-1'"),
    (["--skip-nodes", "steer9"], "--skip-nodes: expected motor names"),
    (["--only-nodes", "hub1", "--skip-nodes", "hub2"], "not allowed with argument"),
    (["--scenario", "imu-dropout", "--repeat", "2"], "ends in a latched FAULT"),
    (["--scenario", "bus-off"], "cannot be served"),
])
def test_serve_cli_bad_arguments_one_line(tmp_path: Path, args: list[str], needle: str) -> None:
    path, _ = _virtual_config(tmp_path, free_udp_port())
    p = subprocess.run([AGRO, "hil", "serve", "--config", str(path), "--wait", "0.2", *args],
                       capture_output=True, text=True, timeout=60, check=False, cwd=REPO)
    assert p.returncode == 2
    assert needle in p.stderr
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize(("flag", "expires_ms"), [
    ([], 100.0),                                   # the default: an ODrive's watchdog as before
    (["--watchdog-ms", "250"], 250.0),
    (["--watchdog-ms", "0"], None),                # off
])
def test_serve_watchdog_ms_reaches_the_simulated_drives(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                        flag: list[str], expires_ms: float | None) -> None:
    """Through the CLI: an axis commanded to closed loop and then sent no torque expires
    (WATCHDOG_TIMER_EXPIRED, IDLE) after exactly --watchdog-ms of the drive's clock, never with 0."""
    from firmware_py.cli import main

    path, chans = _virtual_config(tmp_path, free_udp_port())
    seen: dict[str, Any] = {}

    def probe(self: Server) -> list[Any]:          # instead of the real-time loop, with the buses open
        node = next(m.node_id for m in self.cfg.motors if m.bus == "can0")
        sim = self.rig.sims["can0"]
        i = sim.node_ids.index(node)
        with can.Bus(interface="virtual", channel=chans["can0"]) as host:
            host.send(can.Message(arbitration_id=cs.arbitration_id(node, cs.Cmd.SET_AXIS_STATE),
                                  data=cs.encode_axis_state(cs.AxisState.CLOSED_LOOP_CONTROL),
                                  is_extended_id=False))
            sim.process(1_000_000)                 # the request arrives at t = 1 ms
        states = []
        for t_ms in (1.0, 1.0 + (expires_ms or 100.0) - 1.0, 1.0 + (expires_ms or 100.0) + 1.0, 60_000.0):
            sim.process(round(t_ms * 1e6))
            states.append((sim.axis_state(i), sim.axes[i].axis_error))
        seen["states"] = states
        return []

    monkeypatch.setattr(Server, "run", probe)
    rc = main(["hil", "serve", "--config", str(path), "--wait", "1", *flag])
    assert rc == 1                                  # no throw flown: nothing met the outcome
    cl, idle = int(cs.AxisState.CLOSED_LOOP_CONTROL), int(cs.AxisState.IDLE)
    expired = (idle, int(cs.AxisError.WATCHDOG_TIMER_EXPIRED))
    if expires_ms is None:
        assert seen["states"] == [(cl, 0)] * 4
    else:
        assert seen["states"] == [(cl, 0), (cl, 0), expired, expired]


@pytest.mark.parametrize("value", ["-1", "abc", "nan", "1e9"])
def test_serve_watchdog_ms_bad_value_one_line(tmp_path: Path, value: str) -> None:
    path, _ = _virtual_config(tmp_path, free_udp_port())
    p = subprocess.run([AGRO, "hil", "serve", "--config", str(path), "--wait", "0.2", "--watchdog-ms", value],
                       capture_output=True, text=True, timeout=60, check=False, cwd=REPO)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == [
        f"agro hil serve: error: argument --watchdog-ms: expected milliseconds in [0, 3600000] (0 = off), "
        f"found {value!r}"]


# ------------------------------------------------------------------- the runner ---
def test_runner_config_moves_the_endpoints_and_applies_the_scenario() -> None:
    raw = load_raw()
    sc = load_scenario("paper")
    doc = runner_config(raw, sc, law="pd", imu_port=14600, log_dir="/tmp/x")
    cfg = parse_config(doc)
    assert [b.uri.split(":")[0] for b in cfg.can.buses] == ["udp_multicast"] * len(cfg.can.buses)
    assert len({b.uri for b in cfg.can.buses}) == len(cfg.can.buses)
    assert cfg.imu.url == "udpin:127.0.0.1:14600"
    assert cfg.robot.wheel_speed_limit_rad_s == sc.firmware_wheel_speed_limit_rad_s == 1.0e6
    assert cfg.control.law == "pd" and cfg.log.dir == "/tmp/x"
    assert raw["can"]["bus"][0]["uri"] == "socketcan:can0"            # the input is not changed
    assert [m.node_id for m in cfg.motors] == [m["node_id"] for m in raw["motor"]]


def test_realtime_runner_does_not_import_the_command() -> None:
    code = ("import sys, hil.runners.realtime, hil.runners.serve; "
            "assert 'hil.commands.hil' not in sys.modules, 'cycle'")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       check=False, cwd=REPO, env={**os.environ})
    assert p.returncode == 0, p.stderr


@pytest.mark.parametrize(("name", "channels", "served"), [
    ("vcan.toml", ["socketcan:vcan0", "socketcan:vcan1"], "udpout:127.0.0.1:14550"),
    ("bench-hil.toml", ["socketcan:can0", "socketcan:can1"], "udpout:192.168.50.2:14550"),
])
def test_example_configs_serve_their_own_endpoints(name: str, channels: list[str], served: str) -> None:
    """serve opens the example's own buses and serves its MAVLink URL from the other end (that the
    rest equals config/agro.toml is tests/test_example_configs.py's)."""
    cfg = load_config(REPO / "config" / "examples" / name)
    assert [b.uri for b in cfg.can.buses] == channels
    assert served_url(cfg.imu.url) == served


def test_serve_ctrl_c_stops_cleanly(tmp_path: Path) -> None:
    import signal
    import time

    path, _ = _virtual_config(tmp_path, free_udp_port())
    p = subprocess.Popen([AGRO, "hil", "serve", "--config", str(path), "--wait", "60", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    assert p.stderr is not None
    line = p.stderr.readline()
    while line and "for the firmware" not in line:  # the "waiting ... for the firmware" line: loop runs
        line = p.stderr.readline()
    assert "for the firmware" in line
    time.sleep(0.3)
    p.send_signal(signal.SIGINT)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 130, err
    assert "interrupted after 0 of 1 throws" in err and "Traceback" not in err
    assert '"throws": []' in out


def test_bench_soak_rejects_bad_minutes() -> None:
    p = subprocess.run([AGRO, "bench", "--soak", "0"], capture_output=True, text=True, timeout=60,
                       check=False, cwd=REPO)
    assert p.returncode == 2
    assert "--soak: expected minutes in (0, 1440], found 0" in p.stderr and "Traceback" not in p.stderr


def test_format_soak_names_every_figure() -> None:
    from hil.bench.soak import format_soak

    r = {"soak_minutes": 1.5, "wall_s": 94.5, "scenario": "paper-realistic", "throws_flown": 59,
         "throws_planned": 59, "throws_passed": 45, "outcomes": ["failed", "lands_upright"],
         "firmware_overruns": 559, "clock_only_stalls": 549, "clock_only_ticks": 94465,
         "clock_only_max_late_ms": 19.476, "serve_late_ticks": 202, "frames_lost": 0,
         "frames_from_firmware": 243480, "loadavg_1min": 14.53}
    text = format_soak(r)
    for needle in ("59 of 59 throws flown, 45 passed", "firmware overruns 559", "549 of 94465 ticks",
                   "frames lost 0 of 243480"):
        assert needle in text


def test_agro_run_starts_its_drivers_after_the_realtime_setup(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A slow RT set-up (mlockall of a large process) must not eat the drives' start-up window:
    with simulated ODrives answering from the start, agro run does not fault on a missing heartbeat.
    (Window 150 ms here so a loaded machine's scheduling jitter is no fault; the set-up takes 400.)"""
    import threading
    import time

    from firmware_py import cli
    from firmware_py.commands import run as run_cmd
    from hil.robot.odrive_sim import SimOdrive

    path, chans = _virtual_config(tmp_path, free_udp_port(), heartbeat_timeout_ms=150.0)
    cfg = load_config(path)

    class SlowReport:
        gc_frozen = 0

        def summary(self) -> str:
            return "rt: (slow fake)"

        def restore(self) -> None:
            return None

        def as_dict(self) -> dict[str, Any]:
            return {}

    def slow_rt(_loop: Any) -> SlowReport:
        time.sleep(0.4)                  # more than two heartbeat timeouts
        return SlowReport()

    monkeypatch.setattr(run_cmd, "apply_realtime", slow_rt)
    stop = threading.Event()

    def drives() -> None:
        buses = {n: can.Bus(interface="virtual", channel=c, receive_own_messages=False)
                 for n, c in chans.items()}
        sims = [SimOdrive(buses[b.name], [m.node_id for m in cfg.motors if m.bus == b.name], watchdog_ms=0)
                for b in cfg.can.buses]
        try:
            while not stop.is_set():
                for s in sims:
                    s.process(time.monotonic_ns())
                time.sleep(0.001)
        finally:
            for b in buses.values():
                b.shutdown()

    th = threading.Thread(target=drives, daemon=True)
    th.start()
    time.sleep(0.05)
    try:
        rc = cli.main(["run", "--config", str(path), "--duration", "0.2", "--no-log"])
    finally:
        stop.set()
        th.join(5.0)
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "rt: (slow fake)" in out
    assert "no heartbeat within" not in out, out


# ------------------------------------------------------- AK (MIT) motors served ---
def _bus_with(tmp_path: Path, bus: str, skip: tuple[str, ...]) -> tuple[Any, Any, Any]:
    from hil.runners.serve import WireBus

    path, chans = _virtual_config(tmp_path, free_udp_port(), base=AK_CONFIG)
    cfg = load_config(path)
    raw_end = can.Bus(interface="virtual", channel=chans[bus], receive_own_messages=False)
    fw = can.Bus(interface="virtual", channel=chans[bus], receive_own_messages=False)
    wb = WireBus(raw_end, bus, f"virtual:{chans[bus]}", cfg.motors, frozenset(skip), lambda: 0, False)
    return cfg, wb, fw


def test_wire_bus_tells_ak_frames_apart_and_withholds_a_skipped_ak_motor(tmp_path: Path) -> None:
    """On an AK bus (motor ids 5, 6): every frame to a motor id is the firmware's, MIT torque
    commands are counted per motor, and a skipped motor's replies (master id, byte 0 = its id)
    are not sent while the other motor's are."""
    from drivers import mit

    cfg, wb, fw = _bus_with(tmp_path, "can1", ("steer2",))
    try:
        ids = {m.name: m.node_id for m in cfg.motors}
        rng = mit.MitRanges()
        wb.torque_log = []
        for arb, data in ((ids["steer1"], mit.ENTER_MOTOR_MODE), (ids["steer1"], mit.encode_command(
                rng, 0.0, 0.0, 0.0, 0.0, 1.5)), (ids["steer2"], mit.encode_command(rng, 0, 0, 0, 0, -2.0)),
                (ids["steer2"], mit.EXIT_MOTOR_MODE)):
            fw.send(can.Message(arbitration_id=arb, is_extended_id=False, data=data))
        got = [wb.recv(0.1) for _ in range(4)]
        assert all(m is not None for m in got)
        assert wb.rx_host == 4 and wb.rx_other == 0
        assert dict(wb.torque_per_motor) == {"steer1": 1, "steer2": 1}
        assert len(wb.torque_log) == 2
        for name in ("steer1", "steer2"):
            wb.send(can.Message(arbitration_id=mit.DEFAULT_MASTER_ID, is_extended_id=False,
                                data=mit.encode_reply(ids[name], rng, 0.1, 0.0, 0.0)))
        assert (wb.tx, wb.withheld) == (1, 1)
        heard = fw.recv(0.1)
        assert heard is not None and heard.data[0] == ids["steer1"]
        assert fw.recv(0.05) is None
    finally:
        wb.shutdown()
        fw.shutdown()


def test_wire_bus_withholds_a_skipped_odrive_only(tmp_path: Path) -> None:
    cfg, wb, fw = _bus_with(tmp_path, "can0", ("hub3",))
    try:
        ids = {m.name: m.node_id for m in cfg.motors}
        for name in ("hub2", "hub3"):
            wb.send(can.Message(arbitration_id=cs.arbitration_id(ids[name], cs.Cmd.HEARTBEAT),
                                is_extended_id=False, data=bytes(8)))
        assert (wb.tx, wb.withheld) == (1, 1)
        fw.send(can.Message(arbitration_id=cs.arbitration_id(ids["hub3"], cs.Cmd.SET_INPUT_TORQUE),
                            is_extended_id=False, data=cs.encode_input_torque(0.5)))
        assert wb.recv(0.1) is not None
        assert wb.torque_per_motor["hub3"] == 1 and wb.rx_host == 1
    finally:
        wb.shutdown()
        fw.shutdown()


def test_zero_torque_of_an_ak_motor_is_its_zero_command() -> None:
    """The firmware's MIT zero command decodes to −½ LSB: that is no torque (no control start,
    a FAULT is still seen), while an ODrive axis keeps the exact-zero rule."""
    from drivers import mit
    from hil.runners.serve import zero_torque_nm

    cfg = load_config(AK_CONFIG)
    zero = zero_torque_nm(cfg)
    m4 = cfg.motors[4]
    rng = mit.MitRanges(m4.mit_p_max_rad, m4.mit_v_max_rad_s, m4.mit_t_max_nm)
    assert zero[:4] == (0.0,) * 4 and zero[4:] == pytest.approx((2 * 18.0 / 4095,) * 4)
    z = mit.decode_torque_command(5, mit.encode_command(rng, 0, 0, 0, 0, 0.0), rng)
    assert z != 0.0 and abs(z) <= zero[4]
    A, R, L, F = int(State.ARMED), int(State.AIRBORNE), int(State.LANDED), int(State.FAULT)
    hold = (0.0,) * 4 + (z,) * 4
    push = (1.0,) + (0.0,) * 3 + (z,) * 4
    applied = [hold, hold, hold, push, push, hold, hold, hold, hold, hold]
    t = [k * 1_000_000 for k in range(10)]
    assert infer_states(t, applied, 2_000_000, 8_000_000, zero) == [A, A, A, R, R, F, F, F, F, F]
    # the exact-zero rule alone would take the zero command for torque: control at release, no FAULT
    assert infer_states(t, applied, 2_000_000, 8_000_000) == [A, A, R, R, R, R, R, R, L, L]


def test_wait_names_an_ak_motor_never_put_in_motor_mode(tmp_path: Path) -> None:
    """AK motors count as closed loop once in motor mode; the one never enabled is named, and
    the simulated motors answered the firmware's enter-motor-mode frames."""
    from drivers import mit

    path, chans = _virtual_config(tmp_path, free_udp_port(), base=AK_CONFIG)
    cfg = load_config(path)
    server = Server(cfg, load_scenario("paper"), ServeOptions(wait_s=0.05, realtime=False))
    fw = {b: can.Bus(interface="virtual", channel=chans[b], receive_own_messages=False)
          for b in ("can1", "can2")}
    try:
        for m in cfg.motors:
            if m.protocol == "mit" and m.name != "steer4":
                fw[m.bus].send(can.Message(arbitration_id=m.node_id, is_extended_id=False,
                                           data=mit.ENTER_MOTOR_MODE))
        with pytest.raises(FirmwareNotSeenError) as ei:
            server.run()
        replies = [msg for b in fw.values() for msg in iter(lambda b=b: b.recv(0.01), None)]
    finally:
        for b in fw.values():
            b.shutdown()
        server.close()
    text = str(ei.value)
    steer4 = next(m for m in cfg.motors if m.name == "steer4")
    assert (f"bus can2 (virtual:{chans['can2']}): steer4 (motor id {steer4.node_id}) never put in "
            f"motor mode") in text
    assert "steer1" not in text and "steer3" not in text and "no CAN start-up frames on bus can1" not in text
    assert "no CAN start-up frames on bus can0" in text
    assert sorted(r.data[0] for r in replies if r.arbitration_id == mit.DEFAULT_MASTER_ID) == [
        m.node_id for m in cfg.motors if m.protocol == "mit" and m.name != "steer4"]


def test_served_result_carries_the_smoothness_keys_with_the_body_torque_limit(tmp_path: Path) -> None:
    """A served throw's summary has torque_tv_nm_per_ms and torque_reversals, the reversals
    counted in the ±25 % band of the config's robot.body_torque_limit_nm (not of 0)."""
    import numpy as np

    from hil.metrics import torque_reversals, torque_tv_nm_per_ms
    from hil.runners.serve import _Throw

    path, _ = _virtual_config(tmp_path, free_udp_port())
    cfg = load_config(path)
    sc = load_scenario("paper")
    server = Server(cfg, sc, ServeOptions(realtime=False))
    lim = cfg.robot.body_torque_limit_nm
    try:
        th = _Throw(0, 0, server.rig.robot)
        server._begin(th)
        release, impact = round(sc.throw.release_s * 1e9), round(sc.throw.impact_time_s * 1e9)
        ser = th.series
        for k, t in enumerate(range(0, impact + 20_000_000, 1_000_000)):
            fly = release < t < impact
            x = (0.3 if k % 2 else -0.3) * lim if fly else 0.0     # outside the band: a reversal each tick
            y = (0.2 if k % 2 else -0.2) * lim if fly else 0.0     # inside the band: none
            ser.t_ns.append(t)
            ser.attitude_rad.append((0.0, 0.0, 0.0))
            ser.rates_rad_s.append((0.0, 0.0, 0.0))
            ser.applied_nm.append((1.0 if fly else 0.0,) + (0.0,) * 7)
            ser.wheel_speed_rad_s.append((0.0,) * 4)
            ser.delta_rad.append((0.0, 0.0))
            ser.body_cmd_nm.append((x, y, 0.0))
        server._finish(th, ser.t_ns[-1])
        server._settle()
    finally:
        server.close()
    res = server.throws[0]
    assert res.torque_limit_nm == lim
    s = res.summary()
    _ts, _att, body, _k0 = res.flight_arrays()
    assert s["torque_reversals"] == torque_reversals(body, lim)
    assert s["torque_reversals"][0] == len(body) - 1 > 100 and s["torque_reversals"][1] == 0
    assert torque_reversals(body, 0.0)[1] == len(body) - 1      # what an unset limit would report
    assert s["torque_tv_nm_per_ms"] == pytest.approx(torque_tv_nm_per_ms(body, 1e-3), abs=1e-6)
    assert s["torque_tv_nm_per_ms"][0] == pytest.approx(0.6 * lim, rel=1e-6)
    assert np.all(np.abs(body[:, 0]) == pytest.approx(0.3 * lim))


def test_runner_stops_the_firmware_at_the_last_throw_only() -> None:
    """The runner's SIGINT to agro run comes at serve's "throw N of N flown" line, not earlier."""
    import io

    from hil.runners.realtime import _read_serve

    class Serve:
        stderr = io.StringIO("agro hil serve: waiting for the firmware\nagro hil serve: throw 1 of 2 flown\n"
                             "agro hil serve: throw 2 of 2 flown\nagro hil serve: done\n")

    err: list[str] = []
    at: list[int] = []
    _read_serve(Serve(), 2, lambda: at.append(len(err)), err)  # type: ignore[arg-type]
    assert at == [3] and len(err) == 4


def test_the_end_of_a_throw_computes_nothing_inside_the_loop(tmp_path: Path, monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    """The firmware is still armed when a throw ends: serve's loop only snapshots the counters there
    (a result built in the loop took 4-6 ms here, past imu.max_age_ms = 5: the armed firmware
    faulted IMU_STALE after every clean served flight). The states, frames and result come after
    the loop, with the counters as they were at the end of the throw; on_flown runs in the loop."""
    import hil.runners.serve as serve_mod
    from hil.runners.serve import _Throw

    path, _ = _virtual_config(tmp_path, free_udp_port())
    cfg = load_config(path)
    sc = load_scenario("paper")
    flown: list[int] = []
    results: list[Any] = []
    server = Server(cfg, sc, ServeOptions(realtime=False), on_throw=results.append, on_flown=flown.append)
    calls: list[str] = []
    real_infer = serve_mod.infer_states

    def infer(*a: Any, **k: Any) -> Any:
        calls.append("infer_states")
        return real_infer(*a, **k)

    monkeypatch.setattr(serve_mod, "infer_states", infer)
    try:
        th = _Throw(0, 0, server.rig.robot)
        server._begin(th)
        bus = next(iter(server.buses.values()))
        for k in range(5):
            th.series.t_ns.append(k * 1_000_000)
            th.series.applied_nm.append((0.0,) * 8)
            assert bus.torque_log is not None
            bus.torque_log.append((k * 1_000_000, 0x0C, bytes(8)))
        bus.rx_host += 5
        server._finish(th, 4_000_000)
        assert calls == [] and server.throws == [] and results == [] and flown == [1]
        assert server.throws_flown == 1            # what the loop counts to --repeat
        bus.rx_host += 1000                      # after the throw: not this throw's frames
        server._settle()
    finally:
        server.close()
    assert calls == ["infer_states"] and len(server.throws) == 1 and results == server.throws
    res = server.throws[0]
    assert res.extra["frames"]["received_from_firmware"] == 5 and len(res.frame_log) == 5
    assert res.sim_s == pytest.approx(4e-3)
