"""Run the ``agro`` command line in this process and capture what it prints."""

from __future__ import annotations

import contextlib
import io

from firmware_py.cli import main


def agro(*argv: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``agro ARGV...``; argparse's SystemExit becomes the status."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main(list(argv))
        except SystemExit as exc:
            rc = int(exc.code or 0)
    return rc, out.getvalue(), err.getvalue()
