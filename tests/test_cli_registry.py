"""``agro``'s subcommands come from the registry ``firmware_py.cli.COMMAND_MODULES``.

The hil commands are imported by name (importlib), which import-linter cannot see; these tests
are the check instead: the registry is the only place the firmware names the simulator, every
entry is a command module with ``register``, and without the hil package (a robot install) the
firmware's own commands still work while the simulator's are absent, not broken.
"""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
from pathlib import Path

from firmware_py import cli

REPO = Path(__file__).resolve().parent.parent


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


def test_the_registry_is_the_only_place_the_firmware_names_hil() -> None:
    found = {p.relative_to(REPO).as_posix(): names for p in sorted((REPO / "firmware_py").rglob("*.py"))
             if (names := _hil_names(p))}
    hil_entries = [m for m in cli.COMMAND_MODULES if m.startswith("hil.")]
    assert found == {"firmware_py/cli.py": hil_entries}
    assert hil_entries, "the simulator's commands are registered"


def test_every_entry_is_a_command_module_in_its_layer() -> None:
    for name in cli.COMMAND_MODULES:
        assert name.split(".")[0] in ("firmware_py", "hil") and ".commands." in name, name
        mod = importlib.import_module(name)
        assert callable(getattr(mod, "register", None)), name
    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert {"check-config", "run", "replay", "sim", "hil", "bench"} <= set(sub.choices)


def test_without_hil_the_firmware_commands_remain(tmp_path: Path) -> None:
    """A robot install: ``hil`` cannot be imported. The firmware's commands parse and run; the
    simulator's are absent (argparse's one-line 'invalid choice'), not a traceback."""
    code = ("import sys; sys.modules['hil'] = None\n"   # None in sys.modules: ModuleNotFoundError
            "from firmware_py.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    env_cmd = [sys.executable, "-c", code]
    ok = subprocess.run([*env_cmd, "check-config", "--config", str(REPO / "config" / "agro.toml")],
                        cwd=REPO, capture_output=True, text=True, timeout=120, check=False)
    assert ok.returncode == 0 and ": OK" in ok.stdout, ok.stderr
    gone = subprocess.run([*env_cmd, "sim"], cwd=REPO, capture_output=True, text=True, timeout=120,
                          check=False)
    assert gone.returncode == 2 and "invalid choice: 'sim'" in gone.stderr and "Traceback" not in gone.stderr
