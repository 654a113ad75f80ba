"""``agro campaign``: rows, resume, Ctrl-C, bad flags, the Ray executor, and the feasibility oracle."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_py.config import Config
from hil.campaigns.campaign import (
    COLUMNS,
    ROWS_FILE,
    TIMING_COLUMNS,
    CampaignError,
    CampaignSpec,
    fly_throw,
    read_rows,
    run_campaign,
)
from hil.campaigns.feasibility import reach_interval_rad, rest_to_rest_time_s, throw_feasibility
from hil.campaigns.realistic import RealThrow, fly_one, sample_real_throws, throw_scenario
from hil.robot.body import _axle

REPO = Path(__file__).resolve().parent.parent
AGRO = str(Path(sys.executable).parent / "agro")


def _no_timing(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS}
            for r in sorted(rows, key=lambda r: r["throw"])]


# ------------------------------------------------------------------ rows ---
def test_a_row_is_the_realistic_monte_carlo_throw(cfg: Config) -> None:
    """Throw i of a campaign is throw i of hil.campaigns.realistic (same draw, same flight, same verdict)."""
    spec = CampaignSpec(throws=3, seed=4)
    t = spec.throw_list()[2]
    assert t == sample_real_throws(3, 4)[2]
    row = fly_throw(cfg, spec, 2, t)
    ref = fly_one(cfg, "sbs", t)
    assert set(row) == set(COLUMNS)
    assert row["success"] == ref["success"] and row["tv_nm_per_ms"] == ref["tv"]
    assert row["reversals"] == ref["reversals"] and row["roll0_deg"] == t.x0_deg[0]
    assert row["time_to_impact_s"] == throw_scenario(cfg, t).throw.impact_time_s
    assert row["sim_s"] > row["time_to_impact_s"] and row["cpu_s"] > 0


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_resume_flies_only_the_missing_throws_and_cuts_a_partial_line(cfg: Config, tmp_path: Path) -> None:
    spec = CampaignSpec(throws=3, seed=1)
    first = run_campaign(cfg, spec, tmp_path)
    assert first["complete"] and first["throws_done"] == 3
    path = tmp_path / ROWS_FILE
    rows = read_rows(path)
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(lines[:3]) + lines[3][:25])        # header, 2 rows, half a row
    with pytest.raises(CampaignError, match="already holds a campaign"):
        run_campaign(cfg, spec, tmp_path)
    seen: list[int] = []
    more = run_campaign(cfg, CampaignSpec(throws=4, seed=1), tmp_path, resume=True,
                        on_row=lambda r, done, ok: seen.append(r["throw"]))
    assert sorted(seen) == [2, 3] and more["throws_done"] == 4 and more["complete"]
    again = read_rows(path)
    assert [r["throw"] for r in again] == [0, 1, 2, 3]          # no duplicate, no partial line
    assert _no_timing(again[:3]) == _no_timing(rows)            # the re-flown throw 2 is the same row
    with pytest.raises(CampaignError, match="seed = 2 differs"):
        run_campaign(cfg, CampaignSpec(throws=4, seed=2), tmp_path, resume=True)
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["throws_done"] == 4 and summary["success"] == sum(r["success"] for r in again)


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_pool_rows_equal_in_process_rows(cfg: Config, tmp_path: Path) -> None:
    spec = CampaignSpec(throws=3, seed=9)
    run_campaign(cfg, spec, tmp_path / "one", workers=1)
    run_campaign(cfg, spec, tmp_path / "two", workers=2)
    one, two = read_rows(tmp_path / "one" / ROWS_FILE), read_rows(tmp_path / "two" / ROWS_FILE)
    assert _no_timing(one) == _no_timing(two)


@pytest.mark.parametrize(("args", "needle"), [
    (["--throws", "0"], "argument --throws: expected an integer in [1, 10000000], found '0'"),
    (["--throws", "2", "--workers", "x"], "argument --workers: expected an integer in [1, 4096], found 'x'"),
    (["--throws", "2", "--executor", "dask"], "argument --executor: invalid choice: 'dask'"),
    (["--throws", "2", "--rate-rad-s", "nan"],
     "argument --rate-rad-s: expected a number in [0, 50], found 'nan'"),
    (["--throws", "2", "--address", "1.2.3.4:6379"], "--address: only with --executor ray"),
    (["--throws", "2", "--scenario", "nope"], "--scenario: expected one of"),
    (["--throws", "2", "--inertia-scale-min", "1.5"], "--inertia-scale-min: expected <= --inertia-scale-max"),
    (["--throws", "2", "--law", "magic"], "argument --law: invalid choice: 'magic'"),
])
def test_bad_flags_one_line_exit_2(tmp_path: Path, args: list[str], needle: str) -> None:
    p = subprocess.run([AGRO, "campaign", *args, "--out", str(tmp_path / "c")], capture_output=True,
                       text=True, cwd=REPO, timeout=60, check=False)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_out_is_a_file_one_line_exit_2(tmp_path: Path) -> None:
    f = tmp_path / "file"
    f.write_text("x")
    p = subprocess.run([AGRO, "campaign", "--throws", "1", "--out", str(f)], capture_output=True, text=True,
                       cwd=REPO, timeout=60, check=False)
    assert p.returncode == 2 and p.stderr.strip().splitlines() == [
        f"agro campaign: error: --out: expected a directory, found the file {str(f)!r}"]


def _children(pid: int) -> set[int]:
    """Every live descendant of ``pid`` (from /proc)."""
    out: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = (task / "children").read_text().split()
            except OSError:
                continue
            for k in kids:
                out.add(int(k))
                todo.append(int(k))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_stops_cleanly_without_orphan_workers(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "c"
    # SIGINT back to its default in the child: a shell's background job starts with it ignored, and
    # Python then installs no KeyboardInterrupt handler (the campaign would never see the signal)
    p = subprocess.Popen([AGRO, "campaign", "--throws", "200", "--workers", "2", "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 120
        workers: set[int] = set()
        while time.monotonic() < deadline:
            workers |= _children(p.pid)
            rows = out / ROWS_FILE
            if rows.exists() and len(rows.read_text().splitlines()) >= 2 and len(workers) >= 2:
                break
            time.sleep(0.1)
        assert len(workers) >= 2, "no pool workers seen"
        p.send_signal(sig)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130, err
    assert "Traceback" not in err and "continue with --resume" in err
    time.sleep(0.5)
    assert [w for w in workers if _alive(w)] == []
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is False and summary["interrupted"] is True
    kept = read_rows(out / ROWS_FILE)
    assert summary["throws_done"] == len(kept) >= 1
    assert (out / ROWS_FILE).read_bytes().endswith(b"\n")          # whole rows only


@pytest.mark.slow
def test_ray_executor_gives_the_local_rows(cfg: Config, tmp_path: Path) -> None:
    pytest.importorskip("ray")
    spec = CampaignSpec(throws=3, seed=5)
    run_campaign(cfg, spec, tmp_path / "local", workers=1)
    run_campaign(cfg, spec, tmp_path / "ray", executor="ray", workers=2)
    ray_rows, local = read_rows(tmp_path / "ray" / ROWS_FILE), read_rows(tmp_path / "local" / ROWS_FILE)
    assert _no_timing(ray_rows) == _no_timing(local)


# ------------------------------------------------------------------ oracle ---
def _simulate_bang(x0: float, v0: float, a: float, arcs: list[tuple[float, float]]) -> tuple[float, float]:
    """Exact piecewise-constant integration of ẍ = u over arcs (duration, u)."""
    x, v = x0, v0
    for dur, u in arcs:
        x, v = x + v * dur + 0.5 * u * dur * dur, v + u * dur
    return x, v


@settings(max_examples=200, deadline=None)
@given(x0=st.floats(-1.5, 1.5), v0=st.floats(-5.0, 5.0), a=st.floats(1.0, 80.0))
def test_rest_to_rest_time_is_bang_bang_to_rest(x0: float, v0: float, a: float) -> None:
    t = rest_to_rest_time_s(x0, v0, a)
    s = x0 + v0 * abs(v0) / (2 * a)
    sigma = -math.copysign(1.0, s) if s != 0 else -math.copysign(1.0, v0)
    v_sw = math.sqrt(max(0.0, 0.5 * v0 * v0 - sigma * a * x0))
    t1 = (v_sw - sigma * v0) / a
    assert t1 >= -1e-12 and abs(t - (t1 + v_sw / a)) < 1e-12
    x, v = _simulate_bang(x0, v0, a, [(t1, sigma * a), (t - t1, -sigma * a)])
    assert abs(x) < 1e-9 * max(1.0, abs(x0) + v0 * v0 / a) and abs(v) < 1e-9 * max(1.0, abs(v0))
    if v0 == 0.0:
        assert abs(t - 2 * math.sqrt(abs(x0) / a)) < 1e-12        # the textbook rest-to-rest time


@settings(max_examples=100, deadline=None)
@given(x0=st.floats(-1.0, 1.0), v0=st.floats(-4.0, 4.0), a=st.floats(2.0, 60.0), cap=st.floats(0.5, 6.0),
       t=st.floats(0.05, 1.2), seed=st.integers(0, 2**31 - 1))
def test_reach_interval_holds_every_admissible_trajectory(x0: float, v0: float, a: float, cap: float,
                                                          t: float, seed: int) -> None:
    """Random bang-bang controls within |u| <= a and |v| <= cap (independent Euler integration) end
    inside the interval, and the interval's ends are reached by the push-and-coast controls."""
    v_lo, v_hi = -cap, cap
    v0 = min(max(v0, v_lo), v_hi)
    lo, hi = reach_interval_rad(x0, v0, a, v_lo, v_hi, t)
    rng = np.random.default_rng(seed)
    n = 2000
    dt = t / n
    for _ in range(5):
        u = rng.choice([-a, a], size=n // 50).repeat(50)
        x, v = x0, v0
        for k in range(n):
            v_new = min(max(v + u[k] * dt, v_lo), v_hi)
            x += 0.5 * (v + v_new) * dt
            v = v_new
        assert lo - 1e-6 <= x <= hi + 1e-6
    for u_sign, end in ((1.0, hi), (-1.0, lo)):
        x, v = x0, v0
        for _ in range(n):
            v_new = min(max(v + u_sign * a * dt, v_lo), v_hi)
            x += 0.5 * (v + v_new) * dt
            v = v_new
        assert abs(x - end) < 1e-6 + 1e-3 * abs(end - x0)


def test_momentum_ratio_through_the_plants_own_axles(cfg: Config) -> None:
    """The oracle's per-pair momentum is what the plant's wheel axles need: solve the 4-wheel
    problem with hil.robot.body's a_i (least squares, pairs opposite) independently."""
    p = cfg.robot
    d = [math.radians(p.steer_deg[0]), math.radians(p.steer_deg[1])] * 2
    a = np.array([_axle(i, d[i]) for i in range(4)]).T               # 2 × 4, body torque per hub
    for rates, scale in (((1.0, -2.0, 0.3), 1.0), ((-2.5, 2.9, 1.0), 1.15), ((0.2, 0.1, 0.0), 0.85)):
        f = throw_feasibility(p, (0.1, -0.2, 0.0), rates, scale, 1.0, math.radians(1.0))
        j1x = (p.J_B_kgm2[0] + p.J_mW_kgm2[0] + p.J_W_kgm2[0] * sum(math.cos(v) for v in d)) * scale
        j1y = (p.J_B_kgm2[1] + p.J_mW_kgm2[1] + p.J_W_kgm2[1 - 1] * sum(math.sin(v) for v in d)) * scale
        h = np.array([j1x * rates[0], j1y * rates[1]])
        # minimum-norm wheel momenta (per wheel) absorbing h: the pairs share equally
        hw, *_ = np.linalg.lstsq(a, h, rcond=None)
        need = float(np.max(np.abs(hw)))
        cap = p.J_W_kgm2[1] * scale * p.wheel_speed_limit_rad_s
        assert abs(f.momentum_ratio - need / cap) < 1e-9


def test_oracle_says_infeasible_and_the_firmware_agrees(cfg: Config) -> None:
    """A throw spinning 9 rad/s about roll: the wheels cannot stop it (rate floor above zero for
    the whole flight), so neither upright nor rest is feasible, and the firmware indeed fails it."""
    t = RealThrow((20.0, -10.0, 0.0), (9.0, 0.5, 0.0), 1.0, (0.0, 0.0, 0.0), 7)
    spec = CampaignSpec(throws=1)
    row = fly_throw(cfg, spec, 0, t)
    assert row["feasible"] is False and row["feasible_rest"] is False and row["momentum_ratio"] > 1.0
    assert row["success"] is False


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_a_landed_throw_is_never_marked_infeasible(cfg: Config) -> None:
    """Property over campaign rows: every throw the firmware landed is feasible (upright oracle).
    The sample mixes the realistic draw with throws near the wheel-momentum limit."""
    spec = CampaignSpec(throws=6, seed=17, rate_rad_s=4.0)
    throws = spec.throw_list()
    throws += [RealThrow((-30.0, 25.0, 10.0), (3.5, -3.5, 1.0), 1.2, (0.0, 0.0, 0.0), 3),
               RealThrow((5.0, 40.0, 0.0), (-2.0, 4.5, 2.0), 0.8, (0.0, 0.0, 0.0), 4)]
    rows = [fly_throw(cfg, spec, i, t) for i, t in enumerate(throws)]
    assert any(r["success"] for r in rows)
    for r in rows:
        if r["success"]:
            assert r["feasible"], r
    assert {r["feasible_rest"] for r in rows} == {True, False}        # the rest bound does bite here


def test_campaign_rows_from_the_csv_round_trip(tmp_path: Path) -> None:
    from hil.campaigns.campaign import RowWriter

    row: dict[str, Any] = dict.fromkeys(COLUMNS, 1.0)
    row.update(throw=3, seed=7, law="sbs", scenario="paper-realistic", fault_reason="imu: stale, 6 ms",
               success=True, wheel_at_limit=False, feasible=True, feasible_rest=False, reversals=2,
               settle_1deg_ms=None, momentum_ratio=math.inf, roll0_deg=0.1 + 0.2, feasible_plan=False,
               plan_tilt_deg=None, feasible_plan_rest=True, plan_rest_rate_rad_s=None)
    w = RowWriter(tmp_path / ROWS_FILE)
    w.write(row)
    w.close()
    assert read_rows(tmp_path / ROWS_FILE) == [row]
    assert os.path.getsize(tmp_path / ROWS_FILE) > 0
