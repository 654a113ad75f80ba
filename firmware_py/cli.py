"""The ``agro`` command line: one parser, subcommands contributed by modules.

Each command module defines ``register(subparsers)``, which adds its subparser and sets ``func``
to a callable ``(args) -> int``. The firmware's own commands (:data:`BUILTIN_COMMANDS`) are
imported here as any module is. Commands that need the simulator live in :mod:`hil` and are
found as plugins, the way python-can finds third-party interfaces: each is an entry point in the
group :data:`ENTRY_POINT_GROUP` (``[project.entry-points."agro.commands"]`` in pyproject.toml,
``sim = "hil.commands.sim:register"``), read from the installed package metadata with
``importlib.metadata.entry_points(group=...)``. The firmware package never names the simulator,
so import-linter's layer contract sees every import the firmware makes.

A plugin that cannot be loaded (the ``hil`` package absent on a robot, a module that fails to
import, an entry point that is no ``register`` callable or clashes with a command) is left out
of the parser; asking for it by name prints one line saying which entry point failed and why,
exit status 2. The other commands are unaffected.

Errors the firmware raises on purpose (:class:`~firmware_py.errors.AgroError`), I/O errors
on a file the user named (``OSError`` with a file name) and bad arguments are printed as one
line on stderr, exit status 2. Anything else (a plain ``ValueError``, ``IndexError``, ...) is
a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, NoReturn, cast

from firmware_py import __version__
from firmware_py.commands import check_config, replay, run
from firmware_py.errors import AgroError

if TYPE_CHECKING:                 # argparse's action is generic only to the type checker
    Subparsers = argparse._SubParsersAction[argparse.ArgumentParser]
    Register = Callable[[Subparsers], None]

#: The firmware's own commands, in the order ``agro --help`` lists them.
BUILTIN_COMMANDS: tuple[Register, ...] = (check_config.register, run.register, replay.register)

#: The entry-point group of the commands contributed by other packages (the simulator's).
ENTRY_POINT_GROUP = "agro.commands"

#: Exit status for a command that is offered but cannot be loaded (as for any bad argument).
EXIT_UNAVAILABLE = 2


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a usage error as a single line (and exit status 2), and refuses an
    empty value for any option or argument (``--record ""`` would otherwise be silently off)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}\n")

    def _get_values(self, action: argparse.Action, arg_strings: list[str]) -> Any:
        if not isinstance(action, argparse._SubParsersAction) and any(a == "" for a in arg_strings):
            name = "/".join(action.option_strings) or action.metavar or action.dest
            self.error(f"argument {name}: expected a non-empty value, found ''")
        return super()._get_values(action, arg_strings)


@dataclass(frozen=True)
class Unavailable:
    """A plugin command that could not be loaded: its entry point and why."""

    name: str
    target: str        # the entry point's value, "module:attr"
    reason: str        # "ModuleNotFoundError: No module named 'hil'"

    def line(self) -> str:
        return (f"agro {self.name}: error: the command cannot be loaded: entry point {self.name} = "
                f"{self.target!r} in group {ENTRY_POINT_GROUP}: {self.reason}")


def plugin_entry_points() -> list[importlib.metadata.EntryPoint]:
    """The installed entry points of :data:`ENTRY_POINT_GROUP`, sorted by name (the metadata's
    order depends on the installer)."""
    return sorted(importlib.metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda ep: ep.name)


def _register_plugin(sub: Subparsers, ep: importlib.metadata.EntryPoint) -> str | None:
    """Load and register one plugin; None when it worked, else why not (one line)."""
    try:
        register = ep.load()
    except Exception as exc:     # the plugin's own fault, whatever it is: one line, not a traceback
        return f"{type(exc).__name__}: {exc}"
    if not callable(register):
        return f"expected a register(subparsers) function, found {type(register).__name__}"
    try:
        register(sub)
    except Exception as exc:
        return f"register() failed: {type(exc).__name__}: {exc}"
    if ep.name not in sub.choices:
        return f"register() added no command named {ep.name!r}"
    return None


def build_parser_and_unavailable() -> tuple[argparse.ArgumentParser, dict[str, Unavailable]]:
    """The parser with the built-in and every loadable plugin command, and the plugins that
    could not be loaded, by name."""
    parser = OneLineParser(prog="agro", description="AGRO airborne-attitude firmware and simulated robot.")
    parser.add_argument("--version", action="version", version=f"agro {__version__}")
    # The commands take the action as argparse types it for a plain ArgumentParser; the subparsers
    # are OneLineParsers, which are ArgumentParsers (the generic is invariant, hence the cast).
    sub = cast("Subparsers", parser.add_subparsers(dest="command", metavar="COMMAND",
                                                   parser_class=OneLineParser))
    sub.required = True
    for register in BUILTIN_COMMANDS:
        register(sub)
    unavailable: dict[str, Unavailable] = {}
    for ep in plugin_entry_points():
        if ep.name in sub.choices:
            # The command that is there keeps its name; the second one is said, not silently lost.
            print(f"agro: warning: entry point {ep.name} = {ep.value!r} in group {ENTRY_POINT_GROUP} "
                  f"ignored: a command {ep.name!r} is already registered", file=sys.stderr)
            continue
        reason = _register_plugin(sub, ep)
        if reason is not None:
            unavailable[ep.name] = Unavailable(ep.name, ep.value, reason)
    return parser, unavailable


def build_parser() -> argparse.ArgumentParser:
    return build_parser_and_unavailable()[0]


def _command_names(parser: argparse.ArgumentParser) -> set[str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices)


def user_file_error(exc: OSError) -> bool:
    """True for an I/O error on a named file or directory (the user's config, log, output path):
    one line is enough. An OSError without a file name is an internal fault and keeps its traceback."""
    return exc.filename is not None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, unavailable = build_parser_and_unavailable()
    # Top-level options come first and are only -h/--version, so argv[0] names the command.
    if argv and argv[0] in unavailable:
        print(unavailable[argv[0]].line(), file=sys.stderr)
        return EXIT_UNAVAILABLE
    if argv and not argv[0].startswith("-") and argv[0] not in _command_names(parser) \
            and not plugin_entry_points():
        # No plugin at all: the installed metadata predates the group (a checkout whose
        # pyproject.toml changed since `pip install -e .`), not a typo of the user's.
        print(f"agro: error: argument COMMAND: invalid choice: {argv[0]!r} (no commands are installed "
              f"in the entry-point group {ENTRY_POINT_GROUP}: the package metadata is stale or missing; "
              f"reinstall: make setup, or pip install -e .)", file=sys.stderr)
        return EXIT_UNAVAILABLE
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
