"""``agro``'s subcommands: the firmware's own, imported by firmware_py/cli.py, and plugins found
in the installed metadata's entry-point group ``agro.commands`` (the simulator's, declared in
pyproject.toml's ``[project.entry-points."agro.commands"]``).

Checked here: the group the metadata holds is the one pyproject.toml declares, and the CLI offers
exactly the built-in commands plus that group; the firmware package names the simulator nowhere
(so import-linter's layer contract sees all the firmware imports: ``make lint``); a plugin entry
point that is not ours is picked up; one that cannot be loaded costs one stderr line naming it and
exit status 2 when asked for, and nothing for the other commands; a robot without ``hil`` keeps
the firmware's commands.
"""

from __future__ import annotations

import argparse
import ast
import importlib.metadata
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import pytest

from firmware_py import cli

REPO = Path(__file__).resolve().parent.parent
CONFIG = str(REPO / "config" / "agro.toml")
BUILTIN_NAMES = {"check-config", "run", "replay"}
STALE = ("the installed metadata does not match pyproject.toml: reinstall (make setup, or "
         "pip install -e .) after a change to [project.entry-points]")


def _declared() -> dict[str, str]:
    """pyproject.toml's ``[project.entry-points."agro.commands"]``, read as TOML."""
    doc = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    return dict(doc["project"]["entry-points"][cli.ENTRY_POINT_GROUP])


def _choices(parser: argparse.ArgumentParser) -> set[str]:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return set(sub.choices)


def _hil_names(path: Path) -> list[str]:
    """String constants and imports in ``path`` that name the hil package."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Constant) and isinstance(node.value, str) \
                and (node.value == "hil" or node.value.startswith("hil.")):
            out.append(node.value)
        elif isinstance(node, ast.Import):
            out += [a.name for a in node.names if a.name.split(".")[0] == "hil"]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "hil":
            out.append(node.module or "")
    return out


def test_the_group_is_the_declared_one_and_the_cli_offers_exactly_it() -> None:
    declared = _declared()
    installed = {ep.name: ep.value for ep in cli.plugin_entry_points()}
    assert installed == declared, STALE
    assert set(declared) == {"sim", "hil", "bench", "campaign"}
    for name, value in declared.items():
        module, _, attr = value.partition(":")
        assert module.startswith("hil.commands.") and attr == "register", (name, value)
    parser, unavailable = cli.build_parser_and_unavailable()
    assert unavailable == {}
    assert _choices(parser) == BUILTIN_NAMES | set(declared)


def test_the_firmware_names_the_simulator_nowhere() -> None:
    """No import of hil and no 'hil.…' string in firmware_py: what the firmware imports is what
    import-linter sees (the hil commands are found through the metadata, not by name)."""
    found = {p.relative_to(REPO).as_posix(): names for p in sorted((REPO / "firmware_py").rglob("*.py"))
             if (names := _hil_names(p))}
    assert found == {}


# ----------------------------------------------------------- plugins ---
@pytest.fixture()
def plugin_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """A folder on sys.path for throw-away plugin modules; they leave sys.modules afterwards."""
    monkeypatch.syspath_prepend(str(tmp_path))
    before = set(sys.modules)
    yield tmp_path
    for name in set(sys.modules) - before:
        if name.startswith("agro_tp"):
            del sys.modules[name]


def _use_entry_points(monkeypatch: pytest.MonkeyPatch, extra: dict[str, str]) -> None:
    """The installed group plus ``extra`` (name -> "module:attr") as importlib.metadata answers."""
    real = list(importlib.metadata.entry_points(group=cli.ENTRY_POINT_GROUP))
    fake = [importlib.metadata.EntryPoint(name, value, cli.ENTRY_POINT_GROUP)
            for name, value in extra.items()]

    def entry_points(*, group: str | None = None) -> importlib.metadata.EntryPoints:
        return importlib.metadata.EntryPoints(real + fake if group == cli.ENTRY_POINT_GROUP else [])

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)


def test_a_third_party_entry_point_is_picked_up(plugin_dir: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    (plugin_dir / "agro_tp_ok.py").write_text(
        "def register(sub):\n"
        "    p = sub.add_parser('fake', help='a command from another package')\n"
        "    p.add_argument('--code', type=int, required=True)\n"
        "    p.set_defaults(func=lambda args: args.code)\n", encoding="utf-8")
    _use_entry_points(monkeypatch, {"fake": "agro_tp_ok:register"})
    parser, unavailable = cli.build_parser_and_unavailable()
    assert unavailable == {}
    assert _choices(parser) == BUILTIN_NAMES | set(_declared()) | {"fake"}
    assert cli.main(["fake", "--code", "7"]) == 7          # its func ran with its own flag
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize(("module_text", "value", "why"), [
    (None, "agro_tp_absent:register", "ModuleNotFoundError: No module named 'agro_tp_absent'"),
    ("raise RuntimeError('needs a GPU')\n", "agro_tp_raises:register", "RuntimeError: needs a GPU"),
    ("register = 3\n", "agro_tp_int:register", "expected a register(subparsers) function, found int"),
    ("def other(sub): pass\n", "agro_tp_attr:register", "AttributeError"),
    ("def register(sub):\n    sub.add_parser('other-name')\n", "agro_tp_name:register",
     "register() added no command named 'broken'"),
    ("def register(sub):\n    raise KeyError('x')\n", "agro_tp_reg:register", "register() failed: KeyError"),
])
def test_a_broken_entry_point_is_one_line_and_the_rest_works(
        plugin_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        module_text: str | None, value: str, why: str) -> None:
    if module_text is not None:
        (plugin_dir / f"{value.partition(':')[0]}.py").write_text(module_text, encoding="utf-8")
    _use_entry_points(monkeypatch, {"broken": value})
    assert cli.main(["broken", "--any", "flag"]) == cli.EXIT_UNAVAILABLE == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith("agro broken: error: ") and value in err and cli.ENTRY_POINT_GROUP in err \
        and why in err, err
    # The other commands, built-in and plugin, are untouched by it.
    assert cli.main(["check-config", "--config", CONFIG]) == 0
    assert "sim" in _choices(cli.build_parser())
    assert "Traceback" not in capsys.readouterr().err


def test_an_entry_point_named_like_a_command_is_ignored_with_a_warning(
        plugin_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    (plugin_dir / "agro_tp_run.py").write_text(
        "def register(sub):\n    raise AssertionError('must not be called')\n", encoding="utf-8")
    _use_entry_points(monkeypatch, {"run": "agro_tp_run:register"})
    assert cli.main(["check-config", "--config", CONFIG]) == 0
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "agro_tp_run:register" in err[0] and "ignored" in err[0], err
    parser, unavailable = cli.build_parser_and_unavailable()
    assert "run" not in unavailable
    assert parser.parse_args(["run", "--config", CONFIG]).func.__module__ == "firmware_py.commands.run"


def test_an_empty_group_says_the_metadata_is_stale(monkeypatch: pytest.MonkeyPatch,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(importlib.metadata, "entry_points",
                        lambda *, group=None: importlib.metadata.EntryPoints([]))
    assert cli.main(["sim"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'sim'" in err and cli.ENTRY_POINT_GROUP in err and "reinstall" in err
    assert cli.main(["check-config", "--config", CONFIG]) == 0       # the firmware's own still run
    with pytest.raises(SystemExit) as exc:                             # a typo stays argparse's error
        cli.main(["-x"])
    assert exc.value.code == 2


def test_without_hil_the_firmware_commands_remain() -> None:
    """A robot install: ``hil`` cannot be imported. The firmware's commands parse and run; asking
    for a simulator command is one line naming its entry point and the missing package."""
    code = ("import sys; sys.modules['hil'] = None\n"   # None in sys.modules: ModuleNotFoundError
            "from firmware_py.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    env_cmd = [sys.executable, "-c", code]
    ok = subprocess.run([*env_cmd, "check-config", "--config", CONFIG],
                        cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert ok.returncode == 0 and ": OK" in ok.stdout and ok.stderr == "", ok.stderr
    gone = subprocess.run([*env_cmd, "sim", "--seed", "1"], cwd=REPO, capture_output=True, text=True,
                          timeout=120, check=False)
    assert gone.returncode == 2 and gone.stderr.count("\n") == 1, gone.stderr
    assert "hil.commands.sim:register" in gone.stderr and "No module named 'hil" in gone.stderr, gone.stderr
