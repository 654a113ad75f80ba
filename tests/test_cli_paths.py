"""Every CLI number and path is checked before any work starts: one line naming the flag, the
value and what was expected, exit 2, no traceback, no hang."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.cli_run import agro

REPO = Path(__file__).resolve().parent.parent


def one_line(rc: int, err: str, *needles: str) -> None:
    assert rc == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)


@pytest.mark.parametrize("argv", [
    ["sim", "--seed", "-1"],
    ["hil", "--seed", "-1"],
    ["hil", "serve", "--seed", "-1"],
    ["sim", "--seed", str(2**64)],
])
def test_negative_or_huge_seed(argv: list[str]) -> None:
    rc, _, err = agro(*argv)
    one_line(rc, err, "--seed", argv[-1])


def test_run_duration_that_never_ends() -> None:
    rc, _, err = agro("run", "--duration", "1e30", "--no-rt", "--no-log")
    one_line(rc, err, "--duration", "1e30")


@pytest.mark.parametrize("url", ["udpout:127.0.0.1:99999", "udp://127.0.0.1:14550", "serial:ttyUSB0"])
def test_serve_mavlink_url_is_checked_as_imu_url(url: str) -> None:
    rc, _, err = agro("hil", "serve", "--mavlink", url)
    one_line(rc, err, "--mavlink", url)


@pytest.mark.parametrize("cmd", [["sim"], ["hil"], ["hil", "serve"], ["replay", str(REPO)]])
@pytest.mark.parametrize("name", ["x.txt", "plot"])
def test_plot_needs_a_format_matplotlib_writes_as_named(tmp_path: Path, cmd: list[str], name: str) -> None:
    out = tmp_path / name
    rc, _, err = agro(*cmd, "--plot", str(out))
    one_line(rc, err, "--plot", str(out), ".png")
    assert not out.exists() and not out.with_suffix(".png").exists()


def test_plot_into_a_missing_directory(tmp_path: Path) -> None:
    rc, _, err = agro("sim", "--plot", str(tmp_path / "nope" / "x.png"))
    one_line(rc, err, "--plot", "does not exist")


@pytest.mark.parametrize("argv", [
    ["check-config", "--config", ""],
    ["sim", "--plot", ""],
    ["hil", "--record", ""],
    ["run", "--log-dir", ""],
    ["hil", "serve", "--mavlink", ""],
    ["replay", ""],
])
def test_empty_string_options_are_refused_not_ignored(argv: list[str]) -> None:
    rc, _, err = agro(*argv)
    one_line(rc, err, "non-empty" if argv[-2] != "--config" else "''")


def _cli(*argv: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([sys.executable, "-m", "firmware_py.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=env, cwd=REPO)


@pytest.mark.parametrize("argv", [
    ["check-config", "--config", "{fifo}"],
    ["replay", "{fifo}"],
    ["replay", str(REPO), "--dbc", "{fifo}"],
    ["sim", "--plot", "{fifo}.png"],
])
def test_fifo_paths_do_not_block(tmp_path: Path, argv: list[str]) -> None:
    fifo = tmp_path / "pipe"
    os.mkfifo(fifo)
    os.mkfifo(str(fifo) + ".png")
    args = [a.replace("{fifo}", str(fifo)) for a in argv]
    t0 = time.monotonic()
    p = _cli(*args)                       # blocked forever before: the timeout raises
    assert time.monotonic() - t0 < 30.0
    one_line(p.returncode, p.stderr, "FIFO")


def test_serve_record_dir_is_checked_before_flying(tmp_path: Path) -> None:
    bad = tmp_path / "file"
    bad.write_text("x")
    rc, _, err = agro("hil", "serve", "--wait", "1", "--record", str(bad / "sub"))
    one_line(rc, err, "--record", str(bad / "sub"))
    assert "waiting up to" not in err         # nothing was started
