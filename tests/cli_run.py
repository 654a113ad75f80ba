"""Run the ``agro`` command line in this process and capture what it prints, or as a process."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

from firmware_py.cli import main
from hil.runners import netns

REPO = Path(__file__).resolve().parent.parent
AGRO = str(Path(sys.executable).parent / "agro")


def agro(*argv: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``agro ARGV...``; argparse's SystemExit becomes the status."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(argv))
        except SystemExit as exc:
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()


def hil_realtime_json(*args: str, timeout_s: float = 240.0) -> dict[str, Any]:
    """The JSON line of ``agro hil --mode realtime --json ARGS``, run as its own process (the venv's
    ``agro``, from the repository root) outside this process's private namespace mark, so it makes
    its own; exit status 0 or 1 (the scenario's outcome met or not), anything else fails the test."""
    env = {k: v for k, v in os.environ.items() if k != netns.ENV_MARK}
    p = subprocess.run([AGRO, "hil", "--mode", "realtime", "--json", *args], capture_output=True, text=True,
                       cwd=REPO, timeout=timeout_s, env=env, check=False)
    assert p.returncode in (0, 1), p.stderr
    out: dict[str, Any] = json.loads(p.stdout.strip().splitlines()[-1])
    return out
