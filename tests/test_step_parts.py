"""The step split into its parts (firmware_py/stats.StepParts, Firmware.parts): percentiles, which part
a cost lands in, and which receive/send path build_firmware picks per backend. No timing thresholds
on the machine's speed: the slow part is made slow on purpose (real time burnt inside it), and the
assertions compare parts with each other."""

from __future__ import annotations

import time

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.assembly import build_firmware
from firmware_py.clock import SimClock
from firmware_py.config import Config
from firmware_py.stats import StepParts
from hil.robot.sim_io import SimImu
from hil.runners.lockstep import unique_channels, virtual_bus
from tests.test_firmware_fakes import make_rig


@settings(max_examples=200, deadline=None)
@given(values=st.lists(st.integers(0, 10**9), min_size=1, max_size=300), capacity=st.integers(1, 128))
def test_part_percentiles_are_nearest_rank_over_the_window(values: list[int], capacity: int) -> None:
    parts = StepParts(("a",), ("n",), capacity)
    for v in values:
        parts.part_ns[0] = v
        parts.count[0] = v % 7
        parts.record()
    window = np.array(values[-capacity:], dtype=np.int64)
    s = parts.summary()
    a = s["parts_us"]["a"]  # type: ignore[index]
    for q in (50, 99):
        want = int(np.percentile(window, q, method="inverted_cdf"))
        assert a[f"p{q}"] == round(want / 1000.0, 3)
    assert a["max"] == round(max(values) / 1000.0, 3)          # max over the whole run
    assert s["frames_per_step"]["n"]["max"] == max(v % 7 for v in values)  # type: ignore[index]
    assert s["steps"] == min(len(values), capacity)


def _burn(ns: int) -> None:
    end = time.perf_counter_ns() + ns
    while time.perf_counter_ns() < end:
        pass


def test_a_slow_receive_is_reported_as_its_drain(cfg: Config) -> None:
    fw, _imu, _hubs, steer, _clock = make_rig(cfg)
    inner = steer.poll

    def slow_poll(now_ns: int) -> int:
        _burn(1_000_000)
        return inner(now_ns)

    steer.poll = slow_poll  # type: ignore[method-assign]
    fw.run(max_cycles=30)
    parts = fw.parts.summary()["parts_us"]
    assert isinstance(parts, dict)
    drain = parts["drain.SimDriver"]
    assert drain["p50"] >= 1000.0
    for name in ("mavlink_poll", "send", "capture", "telemetry", "compute"):
        assert parts[name]["p50"] < drain["p50"], (name, parts)


def test_a_slow_send_is_reported_as_send_not_compute(cfg: Config) -> None:
    fw, _imu, hubs, _steer, _clock = make_rig(cfg)
    hubs.on_send = lambda now_ns: _burn(1_000_000)
    fw.run(max_cycles=30)
    parts = fw.parts.summary()["parts_us"]
    assert isinstance(parts, dict)
    assert parts["send"]["p50"] >= 1000.0 > parts["compute"]["p50"]
    assert fw.parts.one_line().startswith("step parts p50/p99/max us: mavlink_poll ")


def test_virtual_buses_keep_python_cans_generic_path(cfg: Config) -> None:
    """No direct socket for the virtual backend: no drain, no prebuilt frames; the drivers read
    their bus themselves (lockstep stays as it was)."""
    buses = {n: virtual_bus(c) for n, c in unique_channels(cfg, "parts").items()}
    try:
        fw = build_firmware(cfg, SimClock(), buses=buses, imu=SimImu(), law="pd")
        assert fw.rx_drains == ()
        assert all(getattr(d, "fast_tx", "n/a") is None for d in fw.drivers)
        assert not any(getattr(d, "external_rx", True) for d in fw.drivers)
        assert [n for n in fw.parts.part_names if n.startswith("drain.")] == [f"drain.{b}" for b in buses]
    finally:
        for b in buses.values():
            b.shutdown()
