"""`agro run` end to end: one clear error line without SocketCAN; on virtual buses it runs,
prints its counters, obeys SIGUSR1/SIGTERM, and leaves every axis at zero torque and idle
(checked in the recorded can.log). Plus assembly: buses opened, wrapped for recording, closed."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import can
import pytest

from drivers.tap import RecordingBus
from firmware_py import cli
from firmware_py.assembly import build_firmware, open_buses
from firmware_py.clock import SimClock
from firmware_py.commands.run import EXIT_FAULT
from firmware_py.config import Config, parse_config
from firmware_py.errors import BusError
from tests.test_firmware_fakes import FakeImu

REPO = Path(__file__).resolve().parent.parent
TOML = (REPO / "config" / "agro.toml").read_text()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def virtual_config(tmp_path: Path, tag: str) -> Path:
    text = (TOML.replace("socketcan:can0", f"virtual:{tag}-a").replace("socketcan:can1", f"virtual:{tag}-b")
            .replace("udpin:127.0.0.1:14550", f"udpin:127.0.0.1:{free_udp_port()}"))
    p = tmp_path / "agro.toml"
    p.write_text(text)
    return p


def test_default_config_fails_with_one_bus_error_line(capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(["run", "--config", str(REPO / "config" / "agro.toml"), "--no-log", "--no-rt"])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cannot open CAN bus 'socketcan:can0'" in lines[0], err


def _frames_by_node(can_log: Path) -> dict[int, list[tuple[int, str]]]:
    """node id → [(cmd, payload hex)] of transmitted frames, in order."""
    out: dict[int, list[tuple[int, str]]] = {}
    for line in can_log.read_text().splitlines():
        m = re.match(r"\(\S+\) (\S+) ([0-9A-F]+)#([0-9A-F]*) ([RT])", line)
        assert m, line
        if m.group(4) != "T":
            continue
        arb = int(m.group(2), 16)
        out.setdefault(arb >> 5, []).append((arb & 0x1F, m.group(3)))
    return out


def _assert_zero_then_idle(can_log: Path) -> None:
    meta_path = can_log.parent / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    # a recorder that dropped or stopped cannot prove anything about the last frames
    assert meta.get("closed_utc") and not any(meta.get("dropped", {}).values()) and not meta.get("stopped"), \
        {k: meta.get(k) for k in ("counts", "dropped", "stopped", "closed_utc")}
    frames = _frames_by_node(can_log)
    assert sorted(frames) == list(range(0, 8))
    for node, seq in frames.items():
        # the last two frames to every node: Set_Input_Torque(0.0), Set_Axis_State(IDLE = 1)
        assert seq[-2] == (0x0E, "0000000000000000"), (node, seq[-3:])
        assert seq[-1] == (0x07, "0100000000000000"), (node, seq[-3:])
        assert all(payload == "0000000000000000" for cmd, payload in seq if cmd == 0x0E)


def _agro(*args: str) -> list[str]:
    return [sys.executable, "-m", "firmware_py.cli", *args]


def test_run_on_virtual_buses_prints_counters_and_stops_safely(tmp_path: Path) -> None:
    cfg_path = virtual_config(tmp_path, f"run{os.getpid()}")
    p = subprocess.run(_agro("run", "--config", str(cfg_path), "--duration", "0.3", "--no-rt",
                             "--log-dir", str(tmp_path / "logs")),
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    # no ODrive answers on these buses: the drivers' start-up heartbeat check faults → exit 3
    assert p.returncode == EXIT_FAULT, p.stderr
    assert re.search(r"^cycles \d+, overruns \d+, period error p50/p99/max ", p.stdout, re.M), p.stdout
    assert "step p50/p99/max" in p.stdout and "imu age n/a (no sample)" in p.stdout
    # the closing line splits the step into its parts, per bus, as `agro bench --only io` does
    assert re.search(r"^agro run: step parts p50/p99/max us: mavlink_poll [\d.]+/[\d.]+/[\d.]+, send .*"
                     r"drain\.can0 .*drain\.can1 .*; frames/step p50/max: rx\.can0 \d+/\d+, "
                     r"rx\.can1 \d+/\d+, tx 8/8$", p.stdout, re.M), p.stdout
    assert "stopped in state FAULT (fault DRIVER: hub1 (node 0): no heartbeat" in p.stdout
    assert f"agro run: exit {EXIT_FAULT}: stopped in FAULT (DRIVER: hub1 (node 0)" in p.stderr
    (flight,) = (tmp_path / "logs").iterdir()
    _assert_zero_then_idle(flight / "can.log")


def test_signals_arm_and_terminate(tmp_path: Path) -> None:
    cfg_path = virtual_config(tmp_path, f"sig{os.getpid()}")
    cmd = _agro("run", "--config", str(cfg_path), "--no-rt", "--log-dir", str(tmp_path / "logs"))
    proc = subprocess.Popen(cmd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert proc.stdout is not None
        out: list[str] = []
        for line in proc.stdout:           # wait for the loop to start (no sleeps)
            out.append(line)
            if line.startswith("agro run: law"):
                break
        proc.send_signal(signal.SIGUSR1)   # arm: refused in FAULT, must not kill the process
        proc.send_signal(signal.SIGUSR2)   # clear: restarts the drivers, faults again later
        proc.send_signal(signal.SIGTERM)
        rest, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    text = "".join(out) + rest
    # no ODrive answers: FAULT once the start-up window has passed (exit 3), else a clean stop
    assert proc.returncode == (EXIT_FAULT if "stopped in state FAULT" in text else 0), (text, err)
    assert "agro run: stopped in state" in text and re.search(r"^cycles \d+, overruns", text, re.M)
    (flight,) = (tmp_path / "logs").iterdir()
    _assert_zero_then_idle(flight / "can.log")


# -------------------------------------------------------------- assembly ---
def _virtual_cfg(cfg: Config, tag: str) -> Config:
    import tomllib

    data: dict[str, Any] = tomllib.loads(TOML)
    data["can"]["bus"][0]["uri"] = f"virtual:{tag}-a"
    data["can"]["bus"][1]["uri"] = f"virtual:{tag}-b"
    return parse_config(data)


def test_build_firmware_opens_wraps_and_closes_buses(cfg: Config) -> None:
    vcfg = _virtual_cfg(cfg, f"asm{os.getpid()}")

    class Rec:
        def __init__(self) -> None:
            self.frames: list[tuple[int, str, int, bytes, bool]] = []

        def can_frame(self, t_ns: int, bus: str, arbitration_id: int, data: bytes, is_rx: bool) -> None:
            self.frames.append((t_ns, bus, arbitration_id, bytes(data), is_rx))

        def mavlink(self, t_ns: int, raw: bytes) -> None:
            pass

        def cycle(self, rec: object) -> None:
            pass

        def close(self) -> None:
            pass

    rec = Rec()
    clock = SimClock(5_000)
    fw = build_firmware(vcfg, clock, imu=FakeImu(), recorder=rec, law="pd")
    buses = [d.bus for d in fw.drivers]  # type: ignore[attr-defined]
    assert all(isinstance(b, RecordingBus) for b in buses)
    assert [b.name for b in buses] == ["can0", "can1"]
    fw.step()
    tx = [f for f in rec.frames if not f[4]]
    assert {f[1] for f in tx} == {"can0", "can1"} and all(f[0] == 5_000 for f in tx)
    assert {f[2] for f in tx if f[1] == "can0"} >= {(n << 5) | 0x0E for n in (0, 1, 2, 3)}
    fw.shutdown()
    assert all(b.wrapped._is_shutdown for b in buses)  # type: ignore[attr-defined]


def test_open_buses_closes_what_it_opened_when_one_fails(cfg: Config,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import tomllib

    data: dict[str, Any] = tomllib.loads(TOML)
    data["can"]["bus"][0]["uri"] = f"virtual:ob{os.getpid()}"
    vcfg = parse_config(data)            # can1 stays socketcan: fails here
    opened: list[can.BusABC] = []
    import firmware_py.assembly as asm

    real = asm.open_bus

    def spy(uri: str, bitrate: int = 1_000_000) -> can.BusABC:
        b = real(uri, bitrate)
        opened.append(b)
        return b

    monkeypatch.setattr(asm, "open_bus", spy)
    with pytest.raises(BusError, match="socketcan:can1"):
        open_buses(vcfg)
    assert len(opened) == 1 and opened[0]._is_shutdown
