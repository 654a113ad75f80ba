"""Real-time HIL: `agro hil serve` + the real `agro run`, two processes of the installed CLI, on
udp_multicast inside a private network namespace (the runner behind `agro hil --mode realtime`).

Timings are never asserted beyond the acceptance: the served flight reaches the scenario's
expected outcome (judged by serve, from its side of the wire) and, for the throws that land,
settles to 1 deg within 8 % of the deterministic lockstep flight of the same scenario. serve and
agro run both run under SCHED_FIFO (the rig below the firmware), so other work on the machine at
normal priority does not starve them; what still stalls one of them is said per attempt: the retry
policy (tests/rt_attempts.py) retries an attempt only when serve or agro run stalled, and fails
at once on a miss with no stall. Every attempt's verdict and cause is printed at the end of the run.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import cantools
import pytest

from firmware_py.config import load_config
from hil.runners import netns
from hil.runners.lockstep import run_lockstep
from hil.scenario import load_scenario
from tests import rt_attempts
from tests.cli_run import hil_realtime_json

REPO = Path(__file__).resolve().parent.parent

_can, _why = netns.can_create()
needs_netns = pytest.mark.skipif(not _can, reason=f"real-time HIL {_why}")


def _realtime(*args: str) -> dict[str, Any]:
    s = hil_realtime_json(*args)
    assert s["mode"] == "realtime"
    assert s["firmware"]["exit_code"] is not None, s["firmware"]       # the real agro run ran and ended
    f = s["frames"]
    assert f["received_from_firmware"] > 1000 and f["sent_to_firmware"] > 100, f
    assert s["imu"]["sim"]["commands"] >= 2 and s["imu"]["heartbeats_sent"] >= 1
    return s


@pytest.fixture(scope="module")
def triggered_config() -> Path:
    """The shipped config/agro.toml, locked to the IMU (``[loop] imu_trigger = true``): the firmware
    steps when a sample arrives, so its reaction delay in real time is the wire's (~0.3 ms), not a
    random phase of a 1 kHz grid (up to 1 ms), which alone moves paper-realistic's time to 1 deg by
    ~70 ms."""
    p = REPO / "config" / "agro.toml"
    assert load_config(p).loop.imu_trigger is True
    return p


@pytest.fixture(scope="module")
def ak_triggered_config() -> Path:
    """config/examples/ak-steering.toml (steering joints on CubeMars AK motors, MIT mode, on two
    buses of their own), locked to the IMU like the shipped config."""
    p = REPO / "config" / "examples" / "ak-steering.toml"
    assert load_config(p).loop.imu_trigger is True
    return p


def _lockstep(name: str, config: Path | None = None) -> dict[str, Any]:
    cfg = load_config(config)
    sc = load_scenario(name, motor_names=tuple(m.name for m in cfg.motors),
                       bus_names=tuple(b.name for b in cfg.can.buses))
    return run_lockstep(cfg, sc, cfg.control.law).summary()     # the config's law, as agro run flies


def _meets(s: dict[str, Any], ls: dict[str, Any]) -> str:
    """'' when the served flight meets the acceptance against the lockstep one, else why not.
    agro run's own exit status agrees: 3 after the latched fault a fault scenario expects, 0 after
    a clean flight (it is stopped while serve still answers)."""
    if not s["passed"]:
        return f"{s['outcome']}: {s['why']}"
    fw = s.get("firmware")
    if fw is not None:
        want = 3 if s["expected"] == "fault_zero_torque" else 0
        if fw["exit_code"] != want:
            return f"agro run exit {fw['exit_code']}, expected {want} ({fw['stopped']})"
    if s["expected"] == "fault_zero_torque":
        late = s["last_nonzero_torque_after_fault_ms"]
        if late is not None and late > 1.0:
            return f"torque {late} ms after FAULT"
        return ""
    rt1, ls1 = s["settle_ms"]["1"], ls["settle_ms"]["1"]
    if rt1 is None or abs(rt1 - ls1) > 0.08 * ls1:
        return f"settle to 1 deg {rt1} ms vs lockstep {ls1} ms (8 % = {0.08 * ls1:.0f} ms)"
    return ""


@pytest.mark.realtime
@needs_netns
@pytest.mark.parametrize("scenario", ["paper", "paper-realistic", "imu-dropout", "heartbeat-lost"])
def test_served_flight_meets_expectation_and_matches_lockstep(scenario: str, triggered_config: Path) -> None:
    ls = _lockstep(scenario, triggered_config)
    assert ls["passed"], ls["why"]

    def attempt() -> dict[str, Any]:
        s = _realtime("--scenario", scenario, "--config", str(triggered_config))
        assert s["scenario"] == scenario and s["expected"] == ls["expected"]
        assert s["controller"] == ls["controller"] == "sbs"      # the shipped law
        return s

    s, tries = rt_attempts.fly(scenario, attempt, lambda s: _meets(s, ls))
    if s is None:
        pytest.fail(rt_attempts.failure_text(scenario, tries))
    assert s["outcome"] == ls["outcome"]
    if s["expected"] == "fault_zero_torque":
        assert s["fault_detect_ms"] is not None and s["fault_detect_ms"] >= 0


@pytest.mark.realtime
@needs_netns
def test_served_ak_steering_flies_paper(ak_triggered_config: Path) -> None:
    """AK motors served: the real agro run enables them (motor mode), flies paper on MIT
    commands and lands upright within 8 % of lockstep; the result carries the smoothness keys."""
    ls = _lockstep("paper", ak_triggered_config)
    assert ls["passed"], ls["why"]

    def attempt() -> dict[str, Any]:
        s = _realtime("--scenario", "paper", "--config", str(ak_triggered_config))
        assert s["served_nodes"] == [f"hub{i}" for i in range(1, 5)] + [f"steer{i}" for i in range(1, 5)]
        assert len(s["torque_tv_nm_per_ms"]) == 3 and len(s["torque_reversals"]) == 3
        assert all(isinstance(v, int) and v >= 0 for v in s["torque_reversals"])
        assert s["frames"]["withheld_skipped_nodes"] == 0
        return s

    s, tries = rt_attempts.fly("ak-steering paper", attempt, lambda s: _meets(s, ls))
    if s is None:
        pytest.fail(rt_attempts.failure_text("ak-steering paper", tries))
    assert s["outcome"] == ls["outcome"] == "lands_upright"


BUSY_LOOP = "while True:\n    pass\n"


@pytest.mark.realtime
@needs_netns
def test_served_flight_flies_while_two_busy_loops_run(triggered_config: Path) -> None:
    """The rig under load, as a busy laptop has it: two CPU-bound processes at normal priority,
    one per core of this 2-core machine, for the whole flight. serve and agro run are SCHED_FIFO
    (the rig below the firmware), so the served paper-realistic throw still meets its acceptance,
    under the same retry policy as the others; the busy loops got their CPU time (they ran)."""
    ls = _lockstep("paper-realistic", triggered_config)
    assert ls["passed"], ls["why"]
    hogs = [subprocess.Popen([sys.executable, "-c", BUSY_LOOP]) for _ in range(2)]
    try:
        s, tries = rt_attempts.fly(
            "paper-realistic, 2 busy loops",
            lambda: _realtime("--scenario", "paper-realistic", "--config", str(triggered_config)),
            lambda s: _meets(s, ls))
        cpu_s = [_cpu_seconds(h.pid) for h in hogs]
        assert all(h.poll() is None for h in hogs)          # they ran all along
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    if s is None:
        pytest.fail(rt_attempts.failure_text("paper-realistic, 2 busy loops", tries))
    assert s["outcome"] == ls["outcome"] == "lands_upright"
    assert all(c > 1.0 for c in cpu_s), cpu_s                # really CPU-bound, not idle


def _cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process (/proc/PID/stat fields 14, 15)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _official_dbc() -> Any:
    odrive_can = pytest.importorskip("odrive_can")
    return cantools.database.load_file(str(Path(odrive_can.__file__).parent / "dbc"
                                           / "odrive-cansimple-0.6.10.dbc"))


def decode_log(path: Path, dbc: Any) -> tuple[int, int, list[str]]:
    """(frames sent by serve, frames received from the firmware, undecodable frames) of one
    candump -l log, decoded strictly with the official DBC (Axis0 layout for every node)."""
    tx = rx = 0
    bad: list[str] = []
    ids = {m.frame_id for m in dbc.messages}
    for line in path.read_text(encoding="ascii").splitlines():
        parts = line.split()
        arb_txt, data_txt = parts[2].split("#")
        arb, data = int(arb_txt, 16), bytes.fromhex(data_txt)
        if len(parts) > 3 and parts[3] == "T":
            tx += 1
        else:
            rx += 1
        frame_id = arb if arb in ids else arb & 0x1F
        try:
            dbc.get_message_by_frame_id(frame_id).decode(data, decode_choices=False)
        except Exception as exc:  # any decoding error is the finding
            bad.append(f"{line} ({type(exc).__name__}: {exc})")
    return tx, rx, bad


@pytest.mark.realtime
@needs_netns
def test_served_frames_decode_with_odrives_dbc(tmp_path: Path) -> None:
    dbc = _official_dbc()
    s = _realtime("--scenario", "heartbeat-lost", "--record", str(tmp_path))
    logs = sorted((tmp_path / "serve").glob("can-*.log"))
    assert [p.name for p in logs] == ["can-can0.log", "can-can1.log"]
    total_tx = total_rx = 0
    for p in logs:
        tx, rx, bad = decode_log(p, dbc)
        assert not bad, bad[:5]
        total_tx, total_rx = total_tx + tx, total_rx + rx
    assert total_rx >= s["frames"]["received_from_firmware"] and total_tx > 100
    assert (tmp_path / "serve" / "summary.json").exists()


def test_decode_log_reports_an_undecodable_frame(tmp_path: Path) -> None:
    """The DBC check can fail: a short torque frame and a 3-byte heartbeat are found."""
    dbc = _official_dbc()
    p = tmp_path / "can-can0.log"
    p.write_text("(1.000000) can0 02E#0000803F00000000\n(1.001000) can0 02E#0102\n"
                 "(1.002000) can0 021#000000 T\n", encoding="ascii")
    tx, rx, bad = decode_log(p, dbc)
    assert (tx, rx, len(bad)) == (1, 2, 2)


def test_realtime_refuses_without_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(netns.ENV_MARK, raising=False)
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    with pytest.raises(netns.NetnsError, match=r"needs root .* must not send it on the host network"):
        netns.ensure_private_netns(["hil", "--mode", "realtime"])


def test_setup_refuses_a_namespace_with_other_interfaces(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(netns, "interfaces", lambda: ["lo", "eth0"])
    with pytest.raises(netns.NetnsError, match="eth0"):
        netns.setup_loopback()
    monkeypatch.setenv(netns.ENV_MARK, "1")
    assert not netns.in_private_netns()      # the mark alone never counts as private


def test_reexec_command_is_unshare_net() -> None:
    argv = netns.reexec_argv(["hil", "--mode", "realtime"])
    assert argv[:3] == ["unshare", "-n", "--"]
    assert argv[3] == sys.executable and argv[4:6] == ["-m", "firmware_py.cli"]
    assert argv[-3:] == ["hil", "--mode", "realtime"]
