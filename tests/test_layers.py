"""The layer rule ``hil -> firmware_py -> drivers`` is checked by ``make lint`` (import-linter).

The check is run on a temporary copy of the three packages with one import planted, so the
test shows that the command ``make lint`` runs really fails on an upward import or a cycle.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("drivers", "firmware_py", "hil")
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def _make_recipe(target: str) -> list[str]:
    """The command lines of one Makefile target."""
    lines = (ROOT / "Makefile").read_text(encoding="utf-8").splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith(f"{target}:"))
    recipe = []
    for line in lines[start + 1:]:
        if not line.startswith("\t"):
            break
        recipe.append(line.strip())
    return recipe


def _import_check_command() -> list[str]:
    """The import-linter line of ``make lint``, with ``$(BIN)`` pointing at this venv."""
    lines = [line for line in _make_recipe("lint") if "lint-imports" in line]
    assert len(lines) == 1, f"make lint has no single lint-imports line: {_make_recipe('lint')}"
    return lines[0].replace("$(BIN)", str(LINT_IMPORTS.parent)).split()


def _copy_tree(tmp_path: Path) -> Path:
    dst = tmp_path / "repo"
    dst.mkdir()
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy2(ROOT / "pyproject.toml", dst / "pyproject.toml")
    return dst


def _run_check(cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONPATH"] = str(cwd)        # the copy, not the installed tree, is what gets analysed
    return subprocess.run(_import_check_command(), cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=120, check=False)


def _plant(path: Path, line: str) -> None:
    text = path.read_text(encoding="utf-8")
    marker = "from __future__ import annotations\n"
    assert marker in text
    path.write_text(text.replace(marker, marker + line + "\n", 1), encoding="utf-8")


def test_lint_and_ci_run_the_import_check() -> None:
    assert any("lint-imports" in line for line in _make_recipe("lint"))
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert any(line.startswith(".venv/bin/lint-imports") for line in ci)


def test_the_repository_keeps_the_layers() -> None:
    res = _run_check(ROOT)
    assert res.returncode == 0, res.stdout + res.stderr
    assert [line for line in res.stdout.splitlines() if " BROKEN" in line] == []


@pytest.mark.parametrize(("module", "planted", "contract", "named"), [
    ("drivers/motor.py", "import firmware_py.errors  # noqa", "nothing imports upward", "drivers.motor"),
    ("drivers/can_bus.py", "from hil import plant  # noqa", "nothing imports upward", "drivers.can_bus"),
    ("firmware_py/limits.py", "import hil.robot.plant  # noqa", "nothing imports upward",
     "firmware_py.limits"),
    ("drivers/errors.py", "import drivers.specs  # noqa", "no import cycles", "allowed in drivers"),
    # the protocol registry's boundary: a protocol's module reached around drivers.protocols
    ("firmware_py/assembly.py", "from drivers import mit  # noqa", "through the registry", "drivers.mit"),
    ("drivers/busload.py", "import drivers.cansimple  # noqa", "through the registry", "drivers.busload"),
])
def test_a_planted_import_fails_the_check(tmp_path: Path, module: str, planted: str, contract: str,
                                          named: str) -> None:
    repo = _copy_tree(tmp_path)
    assert _run_check(repo).returncode == 0          # the copy itself is clean
    _plant(repo / module, planted)
    res = _run_check(repo)
    assert res.returncode != 0, res.stdout
    broken = [line for line in res.stdout.splitlines() if " BROKEN" in line]
    assert len(broken) == 1 and contract in broken[0], res.stdout
    assert named in res.stdout


def test_drivers_import_nothing_above_them() -> None:
    """An independent look at the source: no module of drivers/ names firmware_py or hil."""
    offenders = []
    for path in sorted((ROOT / "drivers").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.name}: {n}" for n in names if n.split(".")[0] in ("firmware_py", "hil")]
    assert offenders == []


def test_firmware_errors_are_the_drivers_errors() -> None:
    import drivers.errors as de
    import firmware_py.errors as fe

    for name in de.__all__:
        assert getattr(fe, name) is getattr(de, name)
    assert issubclass(de.BusError, fe.AgroError) and issubclass(de.BusError, OSError)
    with pytest.raises(fe.AgroError):
        from drivers.cansimple import parse_heartbeat
        parse_heartbeat(0x001, b"\x00")
