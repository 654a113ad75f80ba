"""Real-time HIL: three processes on udp_multicast inside a private network namespace.

Timings are never asserted (shared, noisy machine). What is asserted, on every run:
- CAN frames lost on the wire ≤ 1 % of the frames sent (plus 8 frames of start/stop slack);
- the firmware never sends a non-zero torque later than one period after entering FAULT;
- the IMU stream and both CAN directions really carried traffic.
and, over at most two attempts, that the paper throw lands upright (a run whose IMU
process was descheduled past imu.max_age_ms faults to zero torque instead — correct
firmware behaviour, reported by the summary, retried once).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from hil import netns

REPO = Path(__file__).resolve().parent.parent

_can, _why = netns.can_create()
needs_netns = pytest.mark.skipif(not _can, reason=f"real-time HIL {_why}")


def _realtime(*args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != netns.ENV_MARK}
    cmd = [sys.executable, "-m", "firmware_py.cli", "hil", "--mode", "realtime", "--json", *args]
    return subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, timeout=180, env=env, check=False)


def _check_wire_and_safety(s: dict[str, Any]) -> None:
    f = s["frames"]
    assert f["firmware_sent"] > 1000 and f["plant_sent"] > 100
    assert s["frames_lost"] - s["frames_lost_injected"] <= 0.01 * s["frames_sent"] + 8, f
    assert s["imu"]["firmware"]["received"] > 500
    if s.get("last_nonzero_torque_after_fault_ms") is not None:
        assert s["last_nonzero_torque_after_fault_ms"] <= 1.0


@pytest.mark.realtime
@needs_netns
def test_realtime_paper_throw_in_namespace() -> None:
    outcomes = []
    for _attempt in range(2):
        p = _realtime("--scenario", "paper", "--controller", "bs", "--duration", "2.0")
        assert p.returncode in (0, 1), p.stderr
        s = json.loads(p.stdout.strip().splitlines()[-1])
        assert s["mode"] == "realtime" and s["scenario"] == "paper"
        _check_wire_and_safety(s)
        outcomes.append((s["outcome"], s["why"]))
        if s["passed"]:
            assert s["outcome"] == "lands_upright"
            assert s["impact_tilt_deg"] <= 0.5
            break
    else:
        pytest.fail(f"paper throw did not land upright in real time in 2 attempts: {outcomes}")


@pytest.mark.realtime
@needs_netns
def test_realtime_driver_fault_zero_torque() -> None:
    p = _realtime("--scenario", "driver-error")
    assert p.returncode in (0, 1), p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    _check_wire_and_safety(s)
    assert s["applied_torque_zero_after_fault_ms"] is not None
    if "steer3" in s["fault_reason"]:       # not an earlier, load-induced IMU-stale fault
        # detection latency is a timing (reported, not asserted); that it was detected is not
        assert s["fault_detect_ms"] is not None and s["fault_detect_ms"] >= 0
        assert "DRV_FAULT" in s["fault_reason"]
    else:
        assert "imu" in s["fault_reason"], s["fault_reason"]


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
