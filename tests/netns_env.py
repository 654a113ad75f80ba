"""A private network namespace with multicast on its loopback, for tests that run python-can's
udp_multicast backend where no other process can hear it (``unshare -n``, as root or in a user
namespace). Tests that need one call :func:`run_in_multicast_netns`; it skips them where
``unshare``/``ip`` are missing or the namespace cannot be made."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
MULTICAST_LO = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def skip_without_multicast_netns() -> None:
    """Skip the calling test unless a private namespace with multicast on lo can be made here."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        pytest.skip("needs unshare and ip")
    probe = subprocess.run(["unshare", "-n", "sh", "-c", MULTICAST_LO], capture_output=True, text=True,
                           check=False)
    if probe.returncode != 0:
        pytest.skip(f"cannot create a private network namespace: {probe.stderr.strip()}")


def run_in_multicast_netns(script: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    """``python -c script`` (this interpreter, from the repository root) in a fresh private
    namespace with multicast on lo; the script is passed as ``$0``, so it needs no shell quoting."""
    skip_without_multicast_netns()
    cmd = f"{MULTICAST_LO} && exec {sys.executable} -c \"$0\""
    return subprocess.run(["unshare", "-n", "sh", "-c", cmd, script], capture_output=True, text=True,
                          check=False, cwd=ROOT, timeout=timeout_s)
