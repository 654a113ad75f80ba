"""A private network namespace with only ``lo``, for real-time HIL over UDP multicast (docs/design.md §12).

python-can's ``udp_multicast`` bus must never put CAN frames on the host's network. Real-time
HIL therefore runs in a namespace of its own (``unshare -n``) whose only interface is the
loopback, configured for multicast::

    ip link set lo up
    ip link set lo multicast on
    ip route add 224.0.0.0/4 dev lo

:func:`ensure_private_netns` is what ``agro hil --mode realtime`` calls first: inside such a
namespace (marked by :data:`ENV_MARK` *and* verified: no interface but ``lo``) it configures
``lo`` and returns; as root outside one it re-executes the same command under ``unshare -n``;
otherwise it refuses with :class:`NetnsError` (nothing is ever sent on the host's network).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from collections.abc import Sequence

from firmware_py.errors import AgroError

ENV_MARK = "AGRO_HIL_NETNS"
LO_SETUP = (("ip", "link", "set", "lo", "up"), ("ip", "link", "set", "lo", "multicast", "on"),
            ("ip", "route", "replace", "224.0.0.0/4", "dev", "lo"))


class NetnsError(AgroError):
    """The private network namespace cannot be created or is not private."""


def interfaces() -> list[str]:
    return [name for _i, name in socket.if_nameindex()]


def only_loopback() -> bool:
    """True when this process's network namespace has no interface but ``lo``."""
    return all(n == "lo" for n in interfaces())


def in_private_netns() -> bool:
    return os.environ.get(ENV_MARK) == "1" and only_loopback()


def can_create() -> tuple[bool, str]:
    """(possible, why not): root and the ``unshare`` and ``ip`` tools are needed."""
    if os.geteuid() != 0:
        return False, "needs root to create a private network namespace (unshare -n)"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return False, f"the {tool!r} tool is not installed"
    return True, ""


def setup_loopback() -> None:
    """Configure ``lo`` for multicast inside the namespace; refuse if any other interface exists."""
    if not only_loopback():
        raise NetnsError(f"refusing to set up multicast: this network namespace has interfaces "
                         f"{', '.join(interfaces())} (only 'lo' is allowed)")
    for cmd in LO_SETUP:
        p = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if p.returncode != 0:
            raise NetnsError(f"{' '.join(cmd)} failed: {p.stderr.strip() or p.returncode}")


def reexec_argv(argv: Sequence[str]) -> list[str]:
    """``unshare -n -- python -m firmware_py.cli <argv>``."""
    return ["unshare", "-n", "--", sys.executable, "-m", "firmware_py.cli", *argv]


def ensure_private_netns(argv: Sequence[str]) -> None:
    """Return inside a configured private namespace, or re-exec this command in a new one.

    ``argv``: the ``agro`` arguments (without the program name) to run again in the namespace.
    """
    if in_private_netns():
        setup_loopback()
        return
    ok, why = can_create()
    if not ok:
        raise NetnsError(f"--mode realtime {why}; it runs firmware, drivers and IMU over UDP multicast "
                         f"and must not send it on the host network. Run as root, or use --mode lockstep")
    env = dict(os.environ)
    env[ENV_MARK] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execvpe("unshare", reexec_argv(argv), env)
