"""``agro hil serve`` without a real-time flight: URL mapping, node selection, the wire-side
state inference, the "firmware never appeared" report (exit 2), argument errors, the runner's
config and the broken import cycle."""

from __future__ import annotations

import os
import re
import socket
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
from hil.lockstep import unique_channel
from hil.realtime import runner_config
from hil.scenario import load_scenario
from hil.serve import FirmwareNotSeenError, ServeOptions, Server, infer_states, select_nodes
from hil.serve_link import served_url

REPO = Path(__file__).resolve().parent.parent
AGRO = str(Path(sys.executable).parent / "agro")


def _free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = int(s.getsockname()[1])
    s.close()
    return port


def _virtual_config(tmp_path: Path, port: int, heartbeat_timeout_ms: float | None = None
                    ) -> tuple[Path, dict[str, str]]:
    raw = load_raw()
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
    port = _free_udp_port()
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
    path, _ = _virtual_config(tmp_path, _free_udp_port())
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
    path, _ = _virtual_config(tmp_path, _free_udp_port())
    p = subprocess.run([AGRO, "hil", "serve", "--config", str(path), "--wait", "0.2", *args],
                       capture_output=True, text=True, timeout=60, check=False, cwd=REPO)
    assert p.returncode == 2
    assert needle in p.stderr
    assert "Traceback" not in p.stderr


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
    code = ("import sys, hil.realtime, hil.serve; "
            "assert 'hil.commands.hil' not in sys.modules, 'cycle'")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                       check=False, cwd=REPO, env={**os.environ})
    assert p.returncode == 0, p.stderr


@pytest.mark.parametrize(("name", "channels", "served"), [
    ("vcan.toml", ["socketcan:vcan0", "socketcan:vcan1"], "udpout:127.0.0.1:14550"),
    ("bench-hil.toml", ["socketcan:can0", "socketcan:can1"], "udpout:192.168.50.2:14550"),
])
def test_example_configs_serve_their_own_endpoints(name: str, channels: list[str], served: str) -> None:
    cfg = load_config(REPO / "config" / "examples" / name)
    base = load_config()
    assert [b.uri for b in cfg.can.buses] == channels
    assert served_url(cfg.imu.url) == served
    def motors(c: Any) -> list[tuple[str, str, int]]:
        return [(m.name, m.bus, m.node_id) for m in c.motors]

    assert motors(cfg) == motors(base)


def test_serve_ctrl_c_stops_cleanly(tmp_path: Path) -> None:
    import signal
    import time

    path, _ = _virtual_config(tmp_path, _free_udp_port())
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
    from hil.soak import format_soak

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
    from hil.odrive_sim import SimOdrive

    path, chans = _virtual_config(tmp_path, _free_udp_port(), heartbeat_timeout_ms=150.0)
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
    assert rc == 0
    assert "rt: (slow fake)" in out
    assert "no heartbeat within" not in out, out
