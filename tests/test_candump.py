"""can-utils interoperability on vcan0/vcan1 (marked ``socketcan``): ``candump -l`` records a
flight's traffic and ``agro replay`` decodes that file, and a recorded flight's ``can.log``
played back with ``canplayer`` is seen by ``candump`` frame for frame (our writer's format is
candump's)."""

from __future__ import annotations

import csv
import io
import os
import re
import shutil
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from drivers.logreader import parse_candump_line
from firmware_py.assembly import install_receive_filters, make_driver, motor_groups
from firmware_py.cli import main as cli_main
from firmware_py.config import load_config
from hil.robot.odrive_sim import SimOdrive

pytestmark = [pytest.mark.socketcan,
              pytest.mark.skipif(shutil.which("candump") is None or shutil.which("canplayer") is None,
                                 reason="needs can-utils (apt-get install can-utils)")]

ROOT = Path(__file__).resolve().parent.parent
RCVLIST = Path("/proc/net/can/rcvlist_all")
RCVBUF = str(8 << 20)
SO_RCVBUFFORCE = 33
QUIET_MS = "8000"           # candump -T: exit after this long without a frame (all read by then)


def _vcan_config(tmp_path: Path) -> Path:
    """config/agro.toml with its buses named and opened as vcan0 / vcan1."""
    text = (ROOT / "config" / "agro.toml").read_text()
    assert text.count('uri = "socketcan:can0"') == 1 and text.count('uri = "socketcan:can1"') == 1
    path = tmp_path / "vcan.toml"
    path.write_text(text.replace('can0"', 'vcan0"').replace('can1"', 'vcan1"'))
    return path


_ENTRY = re.compile(r"^\s+vcan\d\s+[0-9a-f]{3,8}\s", re.MULTILINE)


def _receivers() -> int:
    """Receiver entries on vcan* in the kernel's CAN receive lists (one per filter of a socket)."""
    return len(_ENTRY.findall(RCVLIST.read_text())) if RCVLIST.exists() else 0


def _start(cmd: list[str], cwd: Path,
           stdout: io.BufferedWriter | int = subprocess.DEVNULL) -> subprocess.Popen[bytes]:
    """Start a candump and wait (no deadline on its speed) until its sockets are registered."""
    before = _receivers()
    proc = subprocess.Popen(cmd, cwd=cwd, stdout=stdout, stderr=subprocess.PIPE)
    t_end = time.monotonic() + 60
    while _receivers() <= before and proc.poll() is None and time.monotonic() < t_end:
        time.sleep(0.01)
    assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
    return proc


def _stop(proc: subprocess.Popen[bytes]) -> None:
    """candump -T exits after its quiet period, having read everything queued."""
    try:
        proc.wait(timeout=120)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=10)
        raise AssertionError("candump did not exit after its -T quiet period") from None
    assert proc.returncode == 0, proc.stderr.read() if proc.stderr else ""


def _frames(lines: list[str]) -> list[tuple[str, int, bytes, bool]]:
    out = []
    for line in lines:
        p = parse_candump_line(line)
        assert not isinstance(p, str), f"{line!r}: {p}"
        _ns, channel, arb_id, data, _is_rx, remote = p
        out.append((channel, arb_id, data, remote))
    return out


@pytest.fixture()
def monitors() -> Iterator[dict[str, can.BusABC]]:
    """One independent python-can socket per interface: what really went over the bus."""
    mons = {n: can.Bus(interface="socketcan", channel=n) for n in ("vcan0", "vcan1")}
    for b in mons.values():     # read only after the flight: room for all of it (root: RCVBUFFORCE)
        b.socket.setsockopt(socket.SOL_SOCKET, SO_RCVBUFFORCE, int(RCVBUF))
    yield mons
    for b in mons.values():
        b.shutdown()


def _fly(cfg_path: Path, cycles: int) -> None:
    """The firmware's drivers on vcan0/vcan1 (kernel filters as in the firmware) against simulated
    ODrives: start-up, then torque frames every cycle, then safe stop."""
    cfg = load_config(cfg_path)
    opened: list[can.BusABC] = []
    try:
        fw_buses = {b.name: can.Bus(interface="socketcan", channel=b.name) for b in cfg.can.buses}
        opened += fw_buses.values()
        drivers = [make_driver(proto, fw_buses[bus], motors, cfg)
                   for (bus, proto), motors in motor_groups(cfg).items()]
        install_receive_filters(fw_buses, drivers)
        sims = []
        for (bus, _proto), motors in motor_groups(cfg).items():
            sb = can.Bus(interface="socketcan", channel=bus)
            opened.append(sb)
            sims.append(SimOdrive(sb, [m.node_id for m in motors]))
        now = 0
        for d in drivers:
            d.start(now)
        for k in range(cycles):
            for d in drivers:
                d.poll(now)
                d.send_torques([0.1 * (k % 7)] * len(d.names), now)
            for s in sims:
                s.process(now)
            now += 1_000_000
        assert all(d.ready for d in drivers), [d.fault_reason(now) for d in drivers]
        for d in drivers:
            d.safe_stop()
    finally:
        for b in opened:
            b.shutdown()


def _drain(mons: dict[str, can.BusABC]) -> list[tuple[str, int, bytes, bool]]:
    got = []
    for name, bus in mons.items():
        while (m := bus.recv(timeout=0)) is not None:
            got.append((name, m.arbitration_id, bytes(m.data) if not m.is_remote_frame else b"",
                        m.is_remote_frame))
    return got


def _by_bus(frames: list[tuple[str, int, bytes, bool]]) -> dict[str, list[tuple[str, int, bytes, bool]]]:
    out: dict[str, list[tuple[str, int, bytes, bool]]] = {}
    for f in frames:
        out.setdefault(f[0], []).append(f)
    return out


def test_candump_log_of_a_flight_decodes_with_every_motor_mapped(
        tmp_path: Path, monitors: dict[str, can.BusABC], capsys: pytest.CaptureFixture[str]) -> None:
    cfg_path = _vcan_config(tmp_path)
    dump = _start(["candump", "-l", "-r", RCVBUF, "-T", QUIET_MS, "vcan0", "vcan1"], tmp_path)
    _fly(cfg_path, 60)
    sent = _drain(monitors)
    _stop(dump)
    logs = list(tmp_path.glob("candump-*.log"))
    assert len(logs) == 1
    recorded = _frames(logs[0].read_text().splitlines())
    # what candump wrote is what went over each bus, frame for frame, in order
    assert _by_bus(recorded) == _by_bus(sent)
    assert {f[0] for f in recorded} == {"vcan0", "vcan1"}
    # and agro replay decodes it with the config naming the buses after the interfaces
    # (in-process: a second interpreter start-up over 9p costs tens of seconds in the VM)
    capsys.readouterr()
    rc = cli_main(["replay", str(logs[0]), "--config", str(cfg_path), "--format", "csv"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "no configured motor" not in err and "do not decode" not in err, err
    rows = [r for r in csv.DictReader(io.StringIO(out)) if r["source"] == "can"]
    assert len(rows) == len(recorded)
    cfg = load_config(cfg_path)
    assert {r["motor"] for r in rows} == {m.name for m in cfg.motors}
    assert all(r["motor"] for r in rows)


def _record_flight(tmp_path: Path) -> Path:
    rc = cli_main(["hil", "--mode", "lockstep", "--scenario", "paper", "--duration", "0.1",
                   "--record", str(tmp_path / "rec")])
    # 0 or 1: a flight cut at 0.1 s may not reach the scenario's expected outcome; its log is whole
    assert rc in (0, 1)
    logs = list((tmp_path / "rec").glob("flight-*/can.log"))
    assert len(logs) == 1
    return logs[0]


def test_canplayer_replays_our_can_log_frame_for_frame(tmp_path: Path) -> None:
    can_log = _record_flight(tmp_path)
    ours = _frames(can_log.read_text().splitlines())
    assert len(ours) > 100 and {f[0] for f in ours} == {"can0", "can1"}
    out = tmp_path / "candump.txt"
    with out.open("wb") as fh:
        dump = _start(["candump", "-L", "-r", RCVBUF, "-T", QUIET_MS, "vcan0", "vcan1"], tmp_path, fh)
        play = subprocess.run(["canplayer", "-t", "-g", "1", "-I", str(can_log), "vcan0=can0", "vcan1=can1"],
                              capture_output=True, text=True, timeout=900, check=False)
        assert play.returncode == 0, play.stderr
        _stop(dump)
    seen = _frames(out.read_text().splitlines())
    rename = {"can0": "vcan0", "can1": "vcan1"}
    # per bus, frame for frame; across the two buses candump's order is its read order of two sockets
    assert _by_bus(seen) == _by_bus([(rename[c], i, d, r) for c, i, d, r in ours])
    assert os.path.getsize(out) > 0
