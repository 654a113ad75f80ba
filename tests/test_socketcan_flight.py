"""The served flight on ``socketcan:vcan0`` / ``socketcan:vcan1``, and the firmware's receive-drop count.

One flight (marked ``socketcan``, run by ``make vcan-test``): ``agro hil serve`` and ``agro run``,
two subprocesses of the installed CLI, on vcan0/vcan1 with the config of
:func:`slow_machine_config`, while ``candump -L`` (an independent reader, C, keeps up under
emulation) records both buses. The scenario is ``imu-dropout`` with the dropout lasting to the
end of the throw, so the IMU stops mid-air for longer than the loosened ``imu.max_age_ms``;
serve's simulated drives run with ``--watchdog-ms`` :data:`DRIVE_WATCHDOG_MS`.
Checked from the candump file and the firmware's own lines, never from timings:

- agro run's sockets carry its drivers' kernel receive filters (``/proc/net/can/rcvlist_fil``);
- start-up: every configured axis got a Set_Axis_State(CLOSED_LOOP_CONTROL) request;
- torque frames on both buses, for every axis, non-zero ones during the flight;
- FAULT (IMU_STALE) when the IMU stopped, and every torque frame after the flight is zero;
- the firmware stopped (SIGSTOP) while a python-can socket floods its vcan0 socket with frames
  its kernel filter passes: after SIGCONT its status line and exit line report ``rx_dropped``
  for can0, at least what a control socket with the same filter and buffer lost to the flood;
- SIGTERM: the last frames on each bus are the firmware's zero-torque commands and axis-state
  IDLE requests, per axis, in config order.
"""

from __future__ import annotations

import contextlib
import copy
import itertools
import json
import os
import queue
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import IO, Any

import pytest

from drivers import cansimple as cs
from drivers.logreader import parse_candump_line
from firmware_py.commands.run import rx_dropped_text, status_line
from firmware_py.config import config_to_toml, load_raw, parse_config
from tests.bus_helpers import free_udp_port

REPO = Path(__file__).resolve().parent.parent
AGRO = str(Path(sys.executable).parent / "agro")
RCVBUF = str(8 << 20)                  # candump's receive buffer (root: SO_RCVBUFFORCE)
FLOOD_FRAMES = 2000                    # far more than a default receive buffer holds (~300 frames)
SENTINEL_ID = 0x7FF                    # passes none of the drivers' filters
DRIVE_WATCHDOG_MS = 5000.0             # agro hil serve --watchdog-ms: the loosened can.heartbeat_timeout_ms
RELEASE_S = 2.0                        # the scenario's hold before release: the firmware arms meanwhile
DROPS_RX = re.compile(r"rx_dropped \d+ \(can0 (\d+), can1 (\d+)\)")
PROC_TIMEOUT_S = 240.0                 # safety limits only: nothing here is timed


def _note(text: str) -> None:
    """Progress on stderr (seen live with ``pytest -s`` on the VM's console)."""
    print(f"flight: {time.strftime('%H:%M:%S')} {text}", file=sys.stderr, flush=True)


def slow_machine_config(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` (the TOML document of config/agro.toml) for a flight on vcan under TCG emulation.

    The buses become socketcan:vcan0 / vcan1 (same bus names, so motors stay mapped) and the limits
    that assume a real-time 1 kHz machine are loosened. Measured in the VM: Python work per 1 ms
    tick exceeds the period (serve's ticks fell up to 15 s behind at 1 kHz); at 100 Hz serve's
    tick takes up to ~31 ms, runs up to ~75 ms late and catches up, and one axis' torque frames
    came up to ~750 ms apart (the drives' 100 ms watchdog would expire; serve gets
    ``--watchdog-ms``, :data:`DRIVE_WATCHDOG_MS`).

    - ``control.rate_hz`` 1000 → 100 (the lowest allowed, RATE_HZ_RANGE): serve runs at the
      config's rate too, and at 1 kHz neither side keeps up under emulation;
    - ``imu.attitude_rate_hz`` / ``imu.accel_rate_hz`` 1000 → 100: one sample per cycle, a fifth of
      the MAVLink parsing on both sides;
    - ``can.feedback_rate_hz`` / ``can.heartbeat_rate_hz`` 100 → 20: python-can's socketcan receive
      costs ~0.5 ms per frame under TCG; 8 drives at 100 + 100 Hz were 1 600 frames/s per side,
      most of a vCPU (the firmware's sockets lost ~19 000 frames per bus);
    - ``can.heartbeat_timeout_ms`` 50 → 5000: feedback frames arrive in bursts, seconds apart at worst;
    - ``imu.max_age_ms`` 5 → 200: an IMU sample is "old" after a scheduling hiccup, not a fault;
    - ``imu.max_sample_age_ms`` 40 → 200: the same for the sample's own age (autopilot clock via
      TIMESYNC): under emulation a sample reached the firmware 96 ms after it was taken, while ARMED
      and before the release, and faulted "imu sample too old" with the stock 40 ms;
    - ``imu.seq_gap_fault`` 20 → 1000: the IMU's stop is a hole of ``max_age_ms`` in a 200 msg/s
      stream (40 messages at 200 ms); when the autopilot's 1 Hz HEARTBEAT lands in that hole its
      sequence jump is a loss burst over 20, and the firmware reported IMU_INVALID (seq gap) before
      IMU_STALE. Above any gap of this flight, so the stop shows as staleness, the check tested
      (``imu.seq_gap_window`` 1000 with it: the schema refuses a fault count above the window);
    - ``loop.overrun_fault_count`` 10 → 100000: missed deadlines are the emulator's, not the law's;
    - ``loop.sched_priority`` 0 and ``loop.cpu_affinity`` []: no SCHED_FIFO / pinning in the guest.
    """
    out = copy.deepcopy(raw)
    for bus in out["can"]["bus"]:
        bus["uri"] = f"socketcan:v{bus['name']}"
    out["can"]["heartbeat_timeout_ms"] = 5000.0
    out["imu"]["max_age_ms"] = 200.0
    out["imu"]["max_sample_age_ms"] = 200.0
    out["loop"]["overrun_fault_count"] = 100000
    out["loop"]["sched_priority"] = 0
    out["loop"]["cpu_affinity"] = []
    out["control"]["rate_hz"] = 100.0
    out["imu"]["attitude_rate_hz"] = 100.0
    out["imu"]["accel_rate_hz"] = 100.0
    out["can"]["feedback_rate_hz"] = 20.0
    out["can"]["heartbeat_rate_hz"] = 20.0
    out["can"]["feedback_timeout_ms"] = 150.0          # 3 feedback periods at 20 Hz (>= 2.5 is checked)
    out["imu"]["seq_gap_fault"] = 1000
    out["imu"]["seq_gap_window"] = 1000      # a fault count above the window could never fault: refused
    return out


def test_slow_machine_config_keeps_motors_mapped(raw_cfg: dict[str, Any]) -> None:
    slow = slow_machine_config(raw_cfg)
    assert [b["uri"] for b in slow["can"]["bus"]] == ["socketcan:vcan0", "socketcan:vcan1"]
    assert [b["name"] for b in slow["can"]["bus"]] == [b["name"] for b in raw_cfg["can"]["bus"]]
    assert slow["can"]["heartbeat_timeout_ms"] > raw_cfg["can"]["heartbeat_timeout_ms"]
    assert raw_cfg["can"]["bus"][0]["uri"] == "socketcan:can0"      # the input is not modified
    cfg = parse_config(slow, "slow")                                  # the loosened values validate
    assert cfg.can.heartbeat_timeout_ms == 5000.0 and cfg.imu.max_age_ms == 200.0 == cfg.imu.max_sample_age_ms
    assert cfg.control.rate_hz == 100.0 == cfg.imu.attitude_rate_hz == cfg.imu.accel_rate_hz
    assert cfg.can.feedback_rate_hz == 20.0 == cfg.can.heartbeat_rate_hz
    assert cfg.imu.seq_gap_fault == 1000


# ------------------------------------------------------- rx_dropped reporting (host) ---
def test_rx_dropped_text_sums_and_names_every_bus() -> None:
    assert rx_dropped_text({}) == ""
    assert rx_dropped_text({"can0": 7, "can1": 0}) == "rx_dropped 7 (can0 7, can1 0)"


def test_status_line_carries_rx_dropped_only_where_known(cfg: Any) -> None:
    from firmware_py.assembly import build_firmware
    from firmware_py.clock import SimClock
    from firmware_py.commands.run import rx_dropped_by_bus
    from hil.runners.lockstep import unique_channels, virtual_bus
    from tests.test_firmware_fakes import FakeImu

    buses = {name: virtual_bus(ch) for name, ch in unique_channels(cfg, "rxdrop").items()}
    fw = build_firmware(cfg, SimClock(5_000), buses=buses, imu=FakeImu(), law="pd")
    try:
        assert "rx_dropped" not in status_line(fw, 0, 1.0)
        assert "rx_dropped 5 (can0 5)" in status_line(fw, 0, 1.0, {"can0": 5})
        assert rx_dropped_by_bus(fw) == {}          # virtual buses cannot tell: left out
        assert all(d.stats.rx_dropped is None for d in fw.drivers)
    finally:
        fw.shutdown()
        for b in buses.values():
            b.shutdown()


# ------------------------------------------------------------ the flight (vcan) ---
def _other_cpu() -> Callable[[], None] | None:
    """For serve: run on a CPU other than this test's (and agro run's). serve takes SCHED_FIFO for
    its 1 kHz loop; under emulation it is always late, never sleeps, and on the one CPU that
    ``make vcan-test`` pins pytest (and so its children) to it starved ``agro run`` of all but the
    kernel's RT-throttling share (no output at all within minutes)."""
    mine = os.sched_getaffinity(0)
    others = set(range(os.cpu_count() or 1)) - mine
    if not others:
        return None
    return lambda: os.sched_setaffinity(0, others)



class _Lines:
    """A subprocess's text stream read by a thread, so the pipe never fills."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._t.start()

    def _run(self, stream: IO[str]) -> None:
        for line in stream:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line)

    def wait_for(self, pattern: str, timeout_s: float = PROC_TIMEOUT_S, start: int = 0,
                 accept: Callable[[re.Match[str]], bool] | None = None) -> re.Match[str]:
        """The first line from index ``start`` on that matches ``pattern`` (and ``accept``)."""
        rx = re.compile(pattern)
        seen = start
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for line in self.lines[seen:]:
                m = rx.search(line)
                if m and (accept is None or accept(m)):
                    return m
            seen = len(self.lines)
            with contextlib.suppress(queue.Empty):
                self._q.get(timeout=0.5)
        raise AssertionError(f"no line matching {pattern!r} within {timeout_s} s: {self.lines[-10:]}")

    def join(self) -> None:
        self._t.join(30)


def _process_state(pid: int) -> str:
    text = Path(f"/proc/{pid}/stat").read_text()
    return text[text.rindex(")") + 2]


def _candump_receivers() -> int:
    p = Path("/proc/net/can/rcvlist_all")
    return len(re.findall(r"^\s+vcan\d\s+[0-9a-f]{3,8}\s", p.read_text(), re.MULTILINE)) if p.exists() else 0


def _kernel_filters() -> dict[str, set[int]]:
    """Per vcan interface, the standard ids of the filters with mask 0x7E0 (an ODrive node each)
    in the kernel's receive lists: only the firmware's sockets install those here."""
    p = Path("/proc/net/can/rcvlist_fil")
    out: dict[str, set[int]] = {}
    for dev, ident, mask in re.findall(r"^\s+(vcan\d)\s+([0-9a-f]{3})\s+([0-9a-f]{8})\s", p.read_text(),
                                       re.MULTILINE):
        if int(mask, 16) & 0x7FF == 0x7E0:
            out.setdefault(dev, set()).add(int(ident, 16) >> cs.CMD_BITS)
    return out


def _sentinel(tag: int) -> None:
    """A tagged 0x7FF frame on each bus: once candump printed both, it printed all before them."""
    import can

    for ch in ("vcan0", "vcan1"):
        with can.Bus(interface="socketcan", channel=ch) as b:
            b.send(can.Message(arbitration_id=SENTINEL_ID, is_extended_id=False, data=tag.to_bytes(8, "big")))


@pytest.fixture()
def flight_config(tmp_path: Path) -> Path:
    raw = slow_machine_config(load_raw(REPO / "config" / "agro.toml"))
    raw["imu"]["url"] = f"udpin:127.0.0.1:{free_udp_port()}"
    path = tmp_path / "slow-vcan.toml"
    path.write_text(config_to_toml(raw), encoding="utf-8")
    return path


@pytest.fixture()
def candump(tmp_path: Path) -> Iterator[Path]:
    out = tmp_path / "candump.txt"
    with out.open("wb") as fh:
        before = _candump_receivers()
        proc = subprocess.Popen(["candump", "-L", "-r", RCVBUF, "vcan0", "vcan1"], stdout=fh,
                                stderr=subprocess.PIPE)
        deadline = time.monotonic() + PROC_TIMEOUT_S
        while _candump_receivers() <= before and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        try:
            yield out
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(timeout=30)


def _wait_sentinels(dump: Path, tag: int) -> None:
    want = [f"vcan0 7FF#{tag:016X}", f"vcan1 7FF#{tag:016X}"]
    deadline = time.monotonic() + PROC_TIMEOUT_S
    while time.monotonic() < deadline:
        text = dump.read_text(encoding="ascii", errors="replace")
        if all(w in text for w in want):
            return
        time.sleep(0.2)
    raise AssertionError(f"candump never printed the sentinels {want}")


def _wait_heartbeats(dump: Path, nodes: dict[str, list[int]], serve: subprocess.Popen[str]) -> None:
    """Until candump printed a heartbeat of every configured node (serve is answering)."""
    want = {f"v{bus} {n << cs.CMD_BITS | cs.Cmd.HEARTBEAT:03X}#" for bus, ids in nodes.items() for n in ids}
    deadline = time.monotonic() + PROC_TIMEOUT_S
    while time.monotonic() < deadline and serve.poll() is None:
        text = dump.read_text(encoding="ascii", errors="replace")
        if all(w in text for w in want):
            return
        time.sleep(0.2)
    err = serve.stderr.read() if serve.poll() is not None and serve.stderr else ""
    raise AssertionError(f"serve's heartbeats never all appeared on vcan0/vcan1 {err[-2000:]}")


def _fw_frames(dump: Path, nodes: dict[str, list[int]]) -> dict[str, list[tuple[int, int, int, bytes]]]:
    """Per bus name: the firmware's frames (wall ns, node, cmd, data) — Set_Axis_State and
    Set_Input_Torque of a configured node (serve never sends those)."""
    out: dict[str, list[tuple[int, int, int, bytes]]] = {b: [] for b in nodes}
    for line in dump.read_text(encoding="ascii").splitlines():
        p = parse_candump_line(line)
        assert not isinstance(p, str), f"{line!r}: {p}"
        wall_ns, chan, arb, data, _rx, _remote = p
        bus = chan[1:]                                      # vcan0 -> can0
        node, cmd = arb >> cs.CMD_BITS, arb & cs.CMD_MASK
        if bus in nodes and node in nodes[bus] and cmd in (cs.Cmd.SET_AXIS_STATE, cs.Cmd.SET_INPUT_TORQUE):
            out[bus].append((wall_ns, node, cmd, data))
    return out


def _torque(data: bytes) -> float:
    return float(struct.unpack_from("<f", data)[0])


def _axis_state(data: bytes) -> int:
    return int(struct.unpack_from("<I", data)[0])


@pytest.mark.socketcan
@pytest.mark.skipif(sys.platform != "linux", reason="SocketCAN is Linux only")
def test_served_flight_on_vcan(tmp_path: Path, flight_config: Path, candump: Path) -> None:
    import can

    from drivers.can_filters import rx_drops
    from drivers.cansimple import rx_filters as odrive_filters

    cfg = parse_config(load_raw(flight_config), str(flight_config))
    nodes: dict[str, list[int]] = {}
    for m in cfg.motors:
        nodes.setdefault(m.bus, []).append(m.node_id)
    assert sorted(nodes) == ["can0", "can1"]
    scenario = tmp_path / "imu-stops.toml"
    # the IMU stops 100 ms after release, for good (duration 0: to the end); the robot is held still
    # RELEASE_S before release (stock 0.05 s): serve throws a fixed time after it saw every axis
    # in closed loop, and the emulated firmware, slower to confirm its drives and steering
    # feedback, once armed only after the release and never flew
    scenario.write_text((REPO / "hil" / "scenarios" / "imu-dropout.toml").read_text()
                        .replace("duration_ms = 100.0", "duration_ms = 0.0")
                        .replace("[throw]\n", f"[throw]\nrelease_s = {RELEASE_S}\n"))
    text = scenario.read_text()
    assert "duration_ms = 0.0" in text and f"release_s = {RELEASE_S}" in text

    serve = subprocess.Popen([AGRO, "hil", "serve", "--config", str(flight_config), "--scenario",
                              str(scenario), "--json", "--wait", str(PROC_TIMEOUT_S / 2),
                              "--watchdog-ms", str(DRIVE_WATCHDOG_MS)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                             preexec_fn=_other_cpu())
    _note("serve started")
    _wait_heartbeats(candump, nodes, serve)         # serve first: agro run gives drives a start-up window
    _note("serve's heartbeats seen, starting agro run")
    fw = subprocess.Popen([AGRO, "run", "--config", str(flight_config), "--arm", "--no-log", "--no-rt"],
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    assert fw.stdout is not None and fw.stderr is not None
    fw_out, fw_err = _Lines(fw.stdout), _Lines(fw.stderr)
    try:
        s_out, s_err = serve.communicate(timeout=PROC_TIMEOUT_S)
        t_flight_end_ns = time.time_ns()
        _note(f"serve exit {serve.returncode}: {s_out.strip().splitlines()[-1:]} {s_err[-300:]}")
        assert serve.returncode in (0, 1), f"serve exit {serve.returncode}: {s_err[-2000:]}"
        summary = json.loads(s_out.strip().splitlines()[-1])
        assert summary["frames"]["received_from_firmware"] > 0, summary["frames"]
        # the IMU stopped mid-air for good: the firmware is in FAULT, IMU_STALE
        fw_out.wait_for(r"^state FAULT .*fault IMU_STALE")
        _note("firmware in FAULT (IMU_STALE)")
        # agro run installed its drivers' kernel receive filters: one per node, on its own bus
        assert _kernel_filters() == {f"v{b}": set(ids) for b, ids in nodes.items()}

        # receive overflow: stop the firmware, flood its can0 socket with frames its filter passes
        pid = fw.pid
        # the count is cumulative since the socket opened (frames lost while agro run started up)
        before = [int(m.group(1)) for ln in fw_out.lines if (m := DROPS_RX.search(ln))]
        drops_before = before[-1] if before else 0
        fw.send_signal(signal.SIGSTOP)
        deadline = time.monotonic() + PROC_TIMEOUT_S
        while _process_state(pid) != "T" and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _process_state(pid) == "T"
        node = nodes["can0"][0]
        control = can.Bus(interface="socketcan", channel="vcan0", can_filters=odrive_filters(nodes["can0"]))
        heartbeat = can.Message(arbitration_id=node << cs.CMD_BITS | cs.Cmd.HEARTBEAT, is_extended_id=False,
                                data=bytes([0, 0, 0, 0, 1, 0, 0, 0]))            # no error, IDLE
        try:
            with can.Bus(interface="socketcan", channel="vcan0") as flood:
                for _ in range(FLOOD_FRAMES):
                    flood.send(heartbeat)
            _sentinel(1)
            _wait_sentinels(candump, 1)                 # every flood frame has been delivered
            control_drops = rx_drops(control)
        finally:
            control.shutdown()
        assert control_drops is not None and 0 < control_drops < FLOOD_FRAMES, control_drops
        resumed_at = len(fw_out.lines)
        fw.send_signal(signal.SIGCONT)
        _note(f"flood sent, control socket dropped {control_drops}")
        # a status line after SIGCONT reports the flood (the firmware's socket lost at least what the
        # never-read control socket lost); one already formatted when SIGSTOP hit may come first
        m = fw_out.wait_for(r"rx_dropped (\d+) \(can0 (\d+), can1 (\d+)\)", start=resumed_at,
                            accept=lambda m: int(m.group(2)) >= control_drops)
        status_can0 = int(m.group(2))
        assert control_drops <= status_can0 <= drops_before + FLOOD_FRAMES, (control_drops, status_can0,
                                                                            drops_before)

        _note(f"status line: {m.group(0)}")
        t_stop_ns = time.time_ns()
        fw.send_signal(signal.SIGTERM)
        fw.wait(timeout=PROC_TIMEOUT_S)
    finally:
        for p in (serve, fw):
            if p.poll() is None:
                p.kill()
                p.wait(30)
        _note(f"firmware stdout tail: {fw_out.lines[-8:]}")
        _note(f"firmware stderr tail: {fw_err.lines[-8:]}")
    fw_out.join()
    fw_err.join()
    _note(f"agro run exit {fw.returncode}: {fw_out.lines[-4:]} {fw_err.lines[-3:]}")
    assert fw.returncode == 3, (fw.returncode, fw_out.lines[-5:], fw_err.lines[-5:])   # a fault latched
    assert any("stopped in state FAULT (fault IMU_STALE" in ln for ln in fw_out.lines), fw_out.lines[-5:]
    exit_drops = next(re.search(r"rx_dropped \d+ \(can0 (\d+), can1 (\d+)\)", ln)
                      for ln in fw_out.lines if ln.startswith("agro run: rx_dropped"))
    assert exit_drops is not None and int(exit_drops.group(1)) >= status_can0

    _sentinel(2)
    _wait_sentinels(candump, 2)
    frames = _fw_frames(candump, nodes)
    for bus, ids in nodes.items():
        fr = frames[bus]
        # start-up: every axis asked for closed loop
        closed = {n for _t, n, c, d in fr if c == cs.Cmd.SET_AXIS_STATE
                  and _axis_state(d) == cs.AxisState.CLOSED_LOOP_CONTROL}
        assert closed == set(ids), (bus, closed)
        # torque frames for every axis, non-zero ones while flying
        torques = [(t, n, _torque(d)) for t, n, c, d in fr if c == cs.Cmd.SET_INPUT_TORQUE]
        assert {n for _t, n, _q in torques} == set(ids), bus
        gaps = [b - a for n in ids for a, b in itertools.pairwise([t for t, m, _q in torques
                                                                  if m == n and t < t_flight_end_ns])]
        _note(f"{bus}: largest gap between one axis' torque frames up to the end of the flight "
              f"{max(gaps, default=0) / 1e6:.0f} ms (a figure, not checked)")
        assert any(q != 0.0 for t, _n, q in torques if t < t_flight_end_ns), f"{bus}: never a torque"
        # FAULT: after the flight (IMU gone) every torque command is zero, up to the stop
        after = [q for t, _n, q in torques if t > t_flight_end_ns]
        assert after and all(q == 0.0 for q in after), (bus, len(after), max(map(abs, after or [0.0])))
        # SIGTERM: the bus ends with zero torque + IDLE request per axis, in config order
        tail = fr[-2 * len(ids):]
        expect = [(n, c) for n in ids for c in (cs.Cmd.SET_INPUT_TORQUE, cs.Cmd.SET_AXIS_STATE)]
        assert [(n, c) for _t, n, c, _d in tail] == expect, (bus, [(n, c) for _t, n, c, _d in tail])
        for _t, _n, c, d in tail:
            if c == cs.Cmd.SET_INPUT_TORQUE:
                assert _torque(d) == 0.0
            else:
                assert _axis_state(d) == cs.AxisState.IDLE
        assert all(t >= t_stop_ns for t, _n, _c, _d in tail), f"{bus}: stop frames before SIGTERM"
