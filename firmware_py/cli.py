"""The ``agro`` command line: one parser, subcommands contributed by modules.

Each module in :data:`COMMAND_MODULES` defines ``register(subparsers)``, which adds its
subparser and sets ``func`` to a callable ``(args) -> int``. Commands that need the
simulator live in :mod:`hil` and are imported by name, so the firmware package never
imports the simulator; on a robot installed without ``hil`` those commands are absent.

Errors the firmware raises on purpose (:class:`~firmware_py.errors.AgroError`), I/O errors
on a file the user named (``OSError`` with a file name) and bad arguments are printed as one
line on stderr, exit status 2. Anything else (a plain ``ValueError``, ``IndexError``, ...) is
a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from firmware_py import __version__
from firmware_py.errors import AgroError

COMMAND_MODULES = (
    "firmware_py.commands.check_config",
    "firmware_py.commands.run",
    "firmware_py.commands.replay",
    "hil.commands.sim",
    "hil.commands.hil",
    "hil.commands.bench",
    "hil.commands.campaign",
)


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as a single line (and exit status 2)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")


def _available_modules() -> list[ModuleType]:
    mods: list[ModuleType] = []
    for name in COMMAND_MODULES:
        try:
            mods.append(importlib.import_module(name))
        except ModuleNotFoundError as exc:
            # Absent on purpose: the simulator package on a robot, or a command module
            # not shipped in this build. Anything else missing is a real error.
            if exc.name is not None and (name == exc.name or name.startswith(exc.name + ".")):
                continue
            raise
    return mods


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="agro", description="AGRO airborne-attitude firmware and simulated robot.")
    parser.add_argument("--version", action="version", version=f"agro {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True
    for mod in _available_modules():
        mod.register(sub)
    return parser


def user_file_error(exc: OSError) -> bool:
    """True for an I/O error on a named file or directory (the user's config, log, output path):
    one line is enough. An OSError without a file name is an internal fault and keeps its traceback."""
    return exc.filename is not None


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except AgroError as exc:
        print(f"agro {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        if not user_file_error(exc):
            raise                       # a real bug keeps its traceback
        print(f"agro {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
