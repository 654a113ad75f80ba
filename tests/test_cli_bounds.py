"""CLI misuse: bounded flags with one clear line, diverged simulations reported as such, valid
JSON always, --record that cannot record, --node that matches nothing, and real bugs keeping
their traceback."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py import cli
from firmware_py.cli import main
from firmware_py.commands.common import json_safe
from firmware_py.config import load_config
from tests.cli_run import agro
from tests.test_replay import make_flight

REPO = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------- cli.py ---
def test_a_plain_value_error_is_a_bug_and_keeps_its_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    import firmware_py.commands.check_config as cc

    def boom(args: Any) -> int:
        raise ValueError("internal: bad index arithmetic")

    monkeypatch.setattr(cc, "run", boom)
    with pytest.raises(ValueError, match="internal"):
        main(["check-config"])


def test_an_oserror_without_a_file_is_a_bug(monkeypatch: pytest.MonkeyPatch) -> None:
    import firmware_py.commands.check_config as cc

    def boom(args: Any) -> int:
        raise OSError(22, "Invalid argument")

    monkeypatch.setattr(cc, "run", boom)
    with pytest.raises(OSError):
        main(["check-config"])


def test_an_io_error_on_a_named_file_is_one_line(tmp_path: Path) -> None:
    err = OSError(13, "Permission denied", str(tmp_path / "x"))
    assert cli.user_file_error(err)
    rc, _, text = agro("check-config", "--config", str(tmp_path / "missing.toml"))
    assert rc == 2 and "missing.toml" in text and "Traceback" not in text


# -------------------------------------------------------------- agro sim ---
@pytest.mark.parametrize("argv, needle", [
    (["--duration", "1e9"], "--duration"),
    (["--duration", "0.0004"], "--duration"),
    (["--substeps", "100000000"], "--substeps"),
    (["--substeps", "1e8"], "--substeps"),
    (["--substeps", "0"], "--substeps"),
    (["--duration", "60", "--substeps", "1000"], "plant steps"),
    (["--x0", "1e300", "0", "0"], "--x0"),
    (["--rates", "1e6", "0", "0"], "--rates"),
])
def test_sim_flags_are_bounded(argv: list[str], needle: str) -> None:
    rc, out, err = agro("sim", *argv)
    assert rc == 2
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert out == ""


def test_diverged_sim_says_so_in_json_and_text() -> None:
    argv = ["sim", "--rates", "1e4", "1e4", "1e4", "--substeps", "1", "--duration", "0.2"]
    rc, out, err = agro(*argv, "--json")
    assert rc == 0, err
    d = json.loads(out)                                  # valid JSON: no NaN
    assert d["diverged"] is True
    assert d["final_error_deg"] is None
    assert all(v is None for v in d["settle_ms"].values())   # never "settled at 1 ms"
    rc, out, _ = agro(*argv)
    assert "DIVERGED" in out and "1 ms" not in out


def test_a_normal_sim_is_not_diverged() -> None:
    rc, out, _ = agro("sim", "--duration", "0.3", "--json")
    d = json.loads(out)
    assert rc == 0 and d["diverged"] is False and math.isfinite(d["final_error_deg"])


@settings(max_examples=40, deadline=None)
@given(st.recursive(st.floats() | st.integers() | st.text(max_size=3) | st.none(),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=3), c, max_size=3),
                    max_leaves=10))
def test_json_safe_always_gives_strict_json(v: Any) -> None:
    text = json.dumps(json_safe(v), allow_nan=False)   # raises ValueError on a non-finite float

    def no_constants(c: str) -> Any:
        raise AssertionError(f"non-standard JSON constant {c}")

    json.loads(text, parse_constant=no_constants)


# -------------------------------------------------------------- agro hil ---
@pytest.mark.parametrize("where", ["proc", "under_file"])
def test_hil_record_into_an_uncreatable_dir_fails(tmp_path: Path, where: str) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    target = "/proc/agro-no-such-dir" if where == "proc" else str(f / "sub")
    rc, out, err = agro("hil", "--scenario", "paper", "--duration", "0.05", "--record", target, "--json")
    assert rc == 2
    assert target in err and "cannot create" in err and "Traceback" not in err
    assert out == ""                                     # refused before flying


# ----------------------------------------------------------- agro replay ---
@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_flight(tmp_path_factory.mktemp("fl"), load_config(REPO / "config" / "agro.toml"))


@pytest.mark.parametrize("node", ["nosuchmotor", "-5", "63"])
def test_replay_node_that_matches_nothing_warns(flight: Path, node: str) -> None:
    rc, out, err = agro("replay", str(flight), "--node", node)
    assert rc == 1
    assert f"--node {node}" in err and "no frame matches" in err
    assert "hub1" in err                                 # says what the flight has instead
    assert out == ""


def test_replay_node_that_matches_still_prints(flight: Path) -> None:
    rc, out, err = agro("replay", str(flight), "--node", "hub1")
    assert rc == 0 and "hub1" in out and "no frame matches" not in err
