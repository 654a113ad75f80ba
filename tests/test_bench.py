"""``agro bench``: the JSON contract of a quick run, and the measurement helpers (never timings)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_py.config import Config
from firmware_py.control import LAW_FACTORIES
from hil.bench.common import percentiles_us
from hil.bench.control import flight_states
from hil.bench.loop import LatencyProbe
from tests.conftest import REPO

AGRO = [sys.executable, "-m", "firmware_py.cli"]
KEYS = ("control_step_us", "loop_period_error_us_p99", "loop_overruns", "imu_to_can_latency_us_p99",
        "lockstep_realtime_factor", "monte_carlo_10k_s", "monte_carlo_success")


def _ordered(d: dict[str, float | None]) -> None:
    assert d["p50"] is not None and d["p99"] is not None and d["max"] is not None
    assert 0.0 <= d["p50"] <= d["p99"] <= d["max"]


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, object], Path]:
    out = tmp_path_factory.mktemp("bench")
    p = subprocess.run([*AGRO, "bench", "--quick", "--json", "--plot-dir", str(out), "--loop-seconds", "1"],
                       capture_output=True, text=True, cwd=REPO, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "agro bench:" not in p.stderr  # progress only on a terminal (a real-time warning may appear)
    return json.loads(p.stdout), out  # exactly one JSON document


@pytest.mark.slow        # a whole `agro bench --quick`: ~50 s; make test-slow / CI
def test_quick_json_keys_and_sanity(quick: tuple[dict[str, object], Path]) -> None:
    r, out = quick
    for k in KEYS:
        assert r[k] is not None, k
    cs = r["control_step_us"]
    assert isinstance(cs, dict) and set(LAW_FACTORIES) <= set(cs)
    for per in cs.values():
        _ordered(per["float"])
        if per["fixed"] is not None:
            _ordered(per["fixed"])
    for law in ("pd", "fl", "bs", "abs"):
        assert cs[law]["fixed"] is not None, f"{law} has a fixed-point law"
    assert isinstance(r["loop_overruns"], int) and r["loop_overruns"] >= 0
    _ordered(r["loop_period_error_us"])  # type: ignore[arg-type]
    _ordered(r["imu_to_can_latency_us"])  # type: ignore[arg-type]
    assert isinstance(r["loop_setup"], str) and r["loop_setup"]
    lockstep = r["lockstep_realtime_factor"]
    assert isinstance(lockstep, float) and lockstep > 0
    mc = r["monte_carlo_success"]
    assert isinstance(mc, dict) and {"pd", "fl", "bs", "abs"} <= set(mc)
    assert all(0.0 <= v <= 1.0 for v in mc.values())
    assert isinstance(r["monte_carlo_10k_s"], float) and r["monte_carlo_10k_s"] > 0
    assert r["monte_carlo_throws"] == 500
    png = Path(str(r["monte_carlo_map_png"]))
    assert png.parent == out and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow        # a Monte Carlo section of agro bench: ~30 s; make test-slow / CI
def test_only_runs_the_named_sections() -> None:
    p = subprocess.run([*AGRO, "bench", "--quick", "--json", "--only", "montecarlo"], capture_output=True,
                       text=True, cwd=REPO, timeout=300)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert r["sections"] == ["montecarlo"]
    for k in ("control_step_us", "loop_overruns", "lockstep_realtime_factor"):
        assert r[k] is None
    assert r["monte_carlo_map_png"] is None  # --quick without --plot-dir writes no file
    assert set(r["monte_carlo_success"]) >= {"pd", "bs"}
    real = r["monte_carlo_realistic"]
    assert real["throws"] == 4 and set(real["laws"]) >= {"bs", "sbs"}
    for v in real["laws"].values():
        assert 0.0 <= v["success_rate"] <= 1.0
        assert v["tv_nm_per_ms"]["p50"] <= v["tv_nm_per_ms"]["p90"] <= v["tv_nm_per_ms"]["max"]


def test_bad_arguments_are_one_line_errors() -> None:
    p = subprocess.run([*AGRO, "bench", "--only", "nope"], capture_output=True, text=True, cwd=REPO,
                       timeout=60)
    assert p.returncode == 2 and "invalid choice" in p.stderr and p.stderr.count("\n") <= 2
    p = subprocess.run([*AGRO, "bench", "--workers", "0"], capture_output=True, text=True, cwd=REPO,
                       timeout=60)
    assert p.returncode == 2 and "--workers" in p.stderr and p.stdout == ""


def test_percentiles_nearest_rank() -> None:
    ns = np.arange(1, 101) * 1000  # 1..100 µs
    assert percentiles_us(ns) == {"p50": 50.0, "p99": 99.0, "max": 100.0, "n": 100}
    assert percentiles_us([7000]) == {"p50": 7.0, "p99": 7.0, "max": 7.0, "n": 1}
    assert percentiles_us([]) == {"p50": None, "p99": None, "max": None, "n": 0}


def test_latency_probe_pairs_samples_with_the_frames_that_carry_them() -> None:
    p = LatencyProbe(8)
    p.torque_sent(50)               # before any sample: answers nothing
    p.sample_consumed(100, 400)     # sample of t=100 read by the poll at 400
    p.torque_sent(1000)
    p.torque_sent(1100)
    p.sample_consumed(2000, 2005)
    p.torque_sent(2300)
    p.torque_sent(3300)             # next step, no new sample: still carries the 2000 sample
    p.sample_consumed(4000, 4001)   # consumed, but no frame left before finish: not counted
    p.finish()
    assert p.n == 2
    assert list(p.first_ns[:2]) == [900, 300]
    assert list(p.last_ns[:2]) == [1000, 1300]
    assert list(p.wait_ns[:2]) == [300, 5]
    s = p.summary()
    assert s["imu_to_can_poll_to_frame_us"]["max"] == 0.6   # 1000 − 400 ns
    assert s["imu_to_can_latency_us"]["n"] == 2


def test_probed_imu_reports_new_samples_only() -> None:
    from drivers.imu import ImuSample, ImuSource, ImuStats
    from hil.bench.loop import ProbedImu

    class Scripted(ImuSource):
        def __init__(self) -> None:
            self.stats = ImuStats()
            self.script = [(1, 5), (0, 5), (1, 5), (2, 7)]   # (messages accepted, time_boot_ms)

        def open(self) -> None: ...

        def poll(self, now_ns: int, sample: ImuSample) -> int:
            n, ms = self.script.pop(0)
            if n:
                sample.attitude_boot_ms = ms
                sample.updates += 1
            return n

        def fault_reason(self) -> str:
            return ""

        def close(self) -> None: ...

    probe = LatencyProbe(8)
    imu = ProbedImu(Scripted(), probe, origin_ns=1_000_000_000)
    s = ImuSample()
    seen = []
    for _ in range(4):
        imu.poll(0, s)
        seen.append(probe._sample)
    # a new sample at 5 ms, nothing new, the same stamp again, then 7 ms
    assert seen == [1_005_000_000, 1_005_000_000, 1_005_000_000, 1_007_000_000]


def test_flight_states_are_closed_loop_trajectories(cfg: Config) -> None:
    xs, ws = flight_states(cfg, "bs", throws=2)
    assert len(xs) == len(ws) == 2 * 1001
    # each throw starts inside the envelope and ends near level (bs lands these)
    assert all(abs(v) <= math.radians(45.0) for v in xs[0])
    assert all(abs(v) <= 3.0 for v in ws[0])
    assert max(abs(v) for v in xs[1000][:2]) < math.radians(1.0)
    assert isinstance(xs[0], list) and isinstance(xs[0][0], float)


def test_the_command_only_parses_calls_and_prints() -> None:
    """Harness classes, section runners, the child entry point and the report live in hil/bench_*.py;
    the command module defines none of them."""
    import ast

    tree = ast.parse((REPO / "hil" / "commands" / "bench.py").read_text(encoding="utf-8"))
    defs = {n.name for n in tree.body if isinstance(n, ast.FunctionDef | ast.ClassDef)}
    assert defs == {"Progress", "register", "run", "run_soak_cli"}
    assert "__main__" not in (REPO / "hil" / "commands" / "bench.py").read_text(encoding="utf-8")


def test_realtime_child_entry_point_refuses_outside_the_namespace() -> None:
    """``python -m hil.bench.loop --realtime-child S``: outside a private namespace a one-line error."""
    p = subprocess.run([sys.executable, "-m", "hil.bench.loop", "--realtime-child", "0.1"],
                       capture_output=True, text=True, cwd=REPO, timeout=60)
    assert p.returncode != 0 and "private network namespace" in p.stderr
