"""Real-time setup (with the OS calls replaced: tests never change this process's scheduling)
and the step's allocation behaviour (a count, not a timing)."""

from __future__ import annotations

import gc
import logging
import sys
from dataclasses import replace
from typing import Any

import pytest

import firmware_py.rt as rt
from firmware_py.clock import SimClock
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.firmware import Firmware
from firmware_py.state_machine import State
from hil.bench.firmware_loop import measure_garbage
from hil.robot.sim_io import sim_io


class FakeOs:
    def __init__(self, fail: bool) -> None:
        self.fail = fail
        self.calls: list[tuple[str, Any]] = []
        self.SCHED_FIFO = 1

    def sched_getscheduler(self, pid: int) -> int:
        return 0

    def sched_getparam(self, pid: int) -> Any:
        return type("P", (), {"sched_priority": 0})()

    def sched_param(self, prio: int) -> int:
        return prio

    def sched_setscheduler(self, pid: int, policy: int, param: int) -> None:
        self.calls.append(("sched", (policy, param)))
        if self.fail and policy == self.SCHED_FIFO:
            raise PermissionError(1, "Operation not permitted")

    def sched_getaffinity(self, pid: int) -> set[int]:
        return {0, 1}

    def sched_setaffinity(self, pid: int, cpus: Any) -> None:
        self.calls.append(("affinity", tuple(cpus)))
        if self.fail and tuple(cpus) != (0, 1):
            raise OSError(22, "Invalid argument")

    def strerror(self, e: int) -> str:
        return "Cannot allocate memory"


def test_not_permitted_gives_one_warning_and_carries_on(cfg: Config, monkeypatch: pytest.MonkeyPatch,
                                                        caplog: pytest.LogCaptureFixture) -> None:
    fake = FakeOs(fail=True)
    monkeypatch.setattr(rt, "os", fake)
    monkeypatch.setattr(rt, "_mlockall", lambda: "mlockall: Cannot allocate memory (errno 12)")
    loop = replace(cfg.loop, sched_priority=80, cpu_affinity=(3,))
    with caplog.at_level(logging.WARNING, logger="agro.rt"):
        rep = rt.apply_realtime(loop)
    assert len(caplog.records) == 1
    msg = caplog.records[0].getMessage()
    assert "SCHED_FIFO 80" in msg and "mlockall" in msg and "cpu affinity [3]" in msg
    assert rep.sched_fifo_priority == 0 and not rep.mlocked and rep.affinity == ()
    assert len(rep.problems) == 3
    assert "SCHED_OTHER" in rep.summary()


def test_permitted_applies_everything_and_restores(cfg: Config, monkeypatch: pytest.MonkeyPatch,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    fake = FakeOs(fail=False)
    monkeypatch.setattr(rt, "os", fake)
    monkeypatch.setattr(rt, "_mlockall", lambda: "")
    monkeypatch.setattr(rt, "_libc_fn", lambda name: (lambda: 0))
    loop = replace(cfg.loop, sched_priority=80, cpu_affinity=(1,))
    with caplog.at_level(logging.WARNING, logger="agro.rt"):
        rep = rt.apply_realtime(loop)
    assert caplog.records == []
    assert rep.sched_fifo_priority == 80 and rep.mlocked and rep.affinity == (1,)
    assert fake.calls == [("sched", (1, 80)), ("affinity", (1,))]
    rep.restore()
    assert fake.calls[-2:] == [("sched", (0, 0)), ("affinity", (0, 1))]
    assert rep.sched_fifo_priority == 0 and not rep.mlocked


def test_priority_zero_means_do_not_ask(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    fake = FakeOs(fail=True)
    monkeypatch.setattr(rt, "os", fake)
    rep = rt.apply_realtime(replace(cfg.loop, sched_priority=0, cpu_affinity=()), lock_memory=False)
    assert fake.calls == [] and rep.problems == []


def test_freeze_gc_reports_frozen_objects() -> None:
    try:
        rep = rt.RtReport()
        n = rt.freeze_gc(rep)
        assert n == gc.get_freeze_count() > 0 and rep.gc_frozen == n
    finally:
        gc.unfreeze()


def test_the_step_leaves_nothing_behind(cfg: Config) -> None:
    """Net live objects after 10 000 AIRBORNE steps (law, allocation, limits, telemetry)."""
    c = replace(cfg, state_machine=replace(cfg.state_machine, airborne_timeout_s=1e6))
    imu, drivers = sim_io(c)
    fw = Firmware(c, imu, drivers, SimClock(), make_law("abs", c))
    fw.arm()
    fw.step()
    fw.launch()
    fw.step()
    assert fw.state is State.AIRBORNE
    g = measure_garbage(fw, steps=10_000, windows=2)
    assert fw.state is State.AIRBORNE
    # A leak of one object per step would be ~10 000 per window; allow a handful of
    # interpreter-internal blocks (caches, int objects of growing counters).
    assert abs(g["gc_tracked_net"]) <= 20
    assert all(abs(b) <= 50 for b in g["allocated_blocks_net"]), g
    assert sys.getallocatedblocks() > 0
