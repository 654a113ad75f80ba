"""Shared fixtures: the repository config and helpers to derive variants of it; the SocketCAN
tests' delivery barrier and bus list (``barrier``, ``buses``: tests/test_socketcan*.py); the per-file
time table (``--file-durations N``) and the real-time attempts' table at the end of a run."""

from __future__ import annotations

import copy
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from firmware_py.config import Config, load_config, load_raw
from tests.socketcan_env import Barrier

if TYPE_CHECKING:
    import can

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def cfg() -> Config:
    return load_config(REPO / "config" / "agro.toml")


@pytest.fixture()
def raw_cfg() -> dict[str, Any]:
    """A fresh deep copy of the TOML document, safe to mutate."""
    return copy.deepcopy(load_raw(REPO / "config" / "agro.toml"))


@pytest.fixture()
def barrier() -> Iterator[Barrier]:
    """A :class:`~tests.socketcan_env.Barrier` on vcan0, closed after the test."""
    b = Barrier()
    yield b
    b.close()


@pytest.fixture()
def buses() -> Iterator[list[can.BusABC]]:
    """A list the test appends the python-can buses it opens to; each is shut down after it."""
    opened: list[can.BusABC] = []
    yield opened
    for b in opened:
        b.shutdown()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Tests marked ``socketcan`` skip (or fail, under AGRO_REQUIRE_SOCKETCAN=1) without vcan0/vcan1."""
    from tests import socketcan_env

    marked = [item for item in items if item.get_closest_marker("socketcan")]
    why = socketcan_env.missing() if marked else ""
    if not why:
        return
    if socketcan_env.required():
        raise pytest.UsageError(f"AGRO_REQUIRE_SOCKETCAN=1 but SocketCAN is not usable here: {why}")
    mark = pytest.mark.skip(reason=socketcan_env.skip_reason(why))
    for item in marked:
        item.add_marker(mark)


# ------------------------------------------------------- time per test file ---
_FILE_S: Counter[str] = Counter()
_FILE_TESTS: Counter[str] = Counter()


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption("--file-durations", type=int, default=0, metavar="N",
                     help="after the run, the N test files that took longest (setup + call + teardown "
                          "of their tests, summed over the workers); 0 = off")


def pytest_runtest_logreport(report: pytest.TestReport) -> None:
    """Sum each phase's duration per file (on the controller too under xdist: reports come back)."""
    path = report.nodeid.split("::", 1)[0]
    _FILE_S[path] += report.duration
    if report.when == "call" or (report.when == "setup" and report.skipped):
        _FILE_TESTS[path] += 1


def file_durations_lines(seconds: Counter[str], tests: Counter[str], n: int) -> list[str]:
    """The table ``--file-durations N`` prints: the ``n`` slowest files, then the total."""
    lines = [f"{s:8.2f}s {tests[path]:5d} tests  {path}" for path, s in seconds.most_common(n)]
    total = sum(seconds.values())
    lines.append(f"{total:8.2f}s {sum(tests.values()):5d} tests  total over {len(seconds)} files "
                 f"(test time summed over the workers, not wall time)")
    return lines


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    from tests import rt_attempts

    n = config.getoption("--file-durations")
    if n and _FILE_S:
        terminalreporter.write_sep("=", f"slowest {min(n, len(_FILE_S))} test files")
        for line in file_durations_lines(_FILE_S, _FILE_TESTS, n):
            terminalreporter.write_line(line)
    lines = rt_attempts.table()
    if lines:
        terminalreporter.write_sep("=", "real-time attempts (verdict, cause)")
        for line in lines:
            terminalreporter.write_line(line)
