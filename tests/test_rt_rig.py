"""The real-time rig without a real-time flight: serve's own lateness per throw (on a clock that
stalls when told to), the stall threshold, who stalled and the verdict of an attempt, the rig's
SCHED_FIFO priority (config key, flag, refusals, said once), the retry policy, and the commands
CI runs (pytest's closing line visible, slow tests still run, times per file shown)."""

from __future__ import annotations

import re
import tomllib
from collections import Counter
from pathlib import Path
from typing import Any

import pytest

from firmware_py.config import config_to_toml, load_config, load_raw
from firmware_py.errors import ConfigError
from firmware_py.rt import RtReport
from firmware_py.stats import LoopStats
from hil.runners.realtime import attempt_cause, firmware_loop, who_stalled
from hil.runners.serve import READY_S, ServeArgumentError, ServeOptions, Server, rig_stall_ns, serve_priority
from hil.scenario import load_scenario
from tests.bus_helpers import free_udp_port
from tests.test_hil_serve import _virtual_config

REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------- serve's own lateness ---
class StallClock:
    """serve's clock, simulated: time moves only by sleeping, to the deadline — except the sleep
    to ``stall_at_ns`` after the first one, which ends ``stall_ns`` late. Work takes no time, so
    tick k after the stall is exactly max(0, stall − k·period) late."""

    def __init__(self, stall_at_ns: int, stall_ns: int) -> None:
        self.t = 5_000_000_000
        self.t0: int | None = None
        self.stall_at_ns = stall_at_ns
        self.stall_ns = stall_ns

    def now_ns(self) -> int:
        return self.t

    def sleep_until(self, deadline_ns: int) -> None:
        if self.t0 is None:
            self.t0 = deadline_ns                 # serve's t0: its first tick
        if deadline_ns > self.t:
            self.t = deadline_ns
            if deadline_ns - self.t0 == self.stall_at_ns:
                self.t += self.stall_ns


def _serve_with_stall(tmp_path: Path, stall_ms: float) -> dict[str, Any]:
    """One served paper throw, in-process, no firmware (it is taken as seen at once): the robot
    falls untouched; serve stalls ``stall_ms`` 100 ms into the throw clock."""
    path, _ = _virtual_config(tmp_path, free_udp_port())
    cfg = load_config(path)
    server = Server(cfg, load_scenario("paper"), ServeOptions(wait_s=1.0, realtime=False))
    origin_ns = round(READY_S * 1e9)              # seen at the first tick: throw clock 0 = serve 150 ms
    server.clock = StallClock(origin_ns + 100_000_000, round(stall_ms * 1e6))  # type: ignore[assignment]
    server.firmware_seen = lambda: True           # type: ignore[method-assign]
    try:
        throws = server.run()
    finally:
        server.close()
    assert len(throws) == 1
    return throws[0].summary()


def test_serve_counts_its_own_stall_and_calls_a_long_one_a_rig_stall(tmp_path: Path) -> None:
    """A 6 ms stall of serve's loop 100 ms into the throw: the ticks after it are 6, 5, 4, 3, 2, 1 ms
    late; five of them more than one period (plant steps late), their MAVLink frames too; the worst,
    6 ms, at 100 ms, reaches the 4 ms stall threshold of the shipped config: a rig stall."""
    s = _serve_with_stall(tmp_path, 6.0)
    assert s["serve_max_send_late_ms"] == pytest.approx(6.0)
    assert s["serve_max_send_late_at_ms"] == pytest.approx(100.0)
    assert s["serve_plant_steps_late"] == 5
    assert s["serve_imu_frames_late"] >= 5             # at least the attitude of each late tick
    assert s["rig_stall_ms"] == 4.0 and s["rig_stalled"] is True
    assert who_stalled(s) == ["rig"]


def test_a_short_stall_is_counted_but_is_no_rig_stall(tmp_path: Path) -> None:
    s = _serve_with_stall(tmp_path, 3.0)
    assert s["serve_max_send_late_ms"] == pytest.approx(3.0)
    assert s["serve_plant_steps_late"] == 2            # 3 and 2 ms late; 1 ms is one period, on time
    assert s["rig_stalled"] is False and who_stalled(s) == []


def test_rig_stall_threshold_is_the_shortest_input_timeout_less_one_period(raw_cfg: dict[str, Any],
                                                                       tmp_path: Path) -> None:
    cfg = load_config(REPO / "config" / "agro.toml")
    imu_ms = cfg.imu.max_age_ms - 1e3 / cfg.imu.attitude_rate_hz
    hb_ms = cfg.can.heartbeat_timeout_ms - 1e3 / cfg.can.heartbeat_rate_hz
    assert rig_stall_ns(cfg) == round(min(imu_ms, hb_ms) * 1e6) == 4_000_000
    raw_cfg["imu"]["max_age_ms"] = 100.0                     # now the heartbeat timeout is shorter
    p = tmp_path / "c.toml"
    p.write_text(config_to_toml(raw_cfg), encoding="utf-8")
    c2 = load_config(p)
    assert rig_stall_ns(c2) == round((c2.can.heartbeat_timeout_ms - 1e3 / c2.can.heartbeat_rate_hz) * 1e6)


# ----------------------------------------------------------- who stalled ---
def _summary(rig_late_ms: float, fw_late_us: float, passed: bool = False) -> dict[str, Any]:
    st = LoopStats(16)
    st.record(round(fw_late_us * 1e3), 300_000, 50_000)
    throw = {"passed": passed, "rig_stall_ms": 4.0, "serve_max_send_late_ms": rig_late_ms,
             "serve_max_send_late_at_ms": 12.0, "serve_imu_frames_late": 3, "serve_plant_steps_late": 2,
             "rig_stalled": rig_late_ms >= 4.0, "serve_rt": {"problems": []}}
    return {**throw, "throws": [throw], "firmware": firmware_loop(st.one_line(), 4.0)}


def test_firmware_loop_figures_come_from_agro_runs_exit_report() -> None:
    st = LoopStats(16)
    for err_ns, step_ns in ((40_000, 250_000), (4_500_000, 8_000_000), (60_000, 270_000)):
        st.record(err_ns, step_ns, 50_000)
    got = firmware_loop(f"agro run: stopped in state LANDED\n{st.one_line()}\n", 4.0)
    assert got == {"max_period_error_ms": 4.5, "max_step_ms": 8.0, "loop_stalled": True}
    assert firmware_loop(st.one_line(), 5.0)["loop_stalled"] is False
    assert firmware_loop("agro run: error: no bus\n", 4.0)["loop_stalled"] is None


@pytest.mark.parametrize(("rig_ms", "fw_us", "failure", "verdict", "stalled"), [
    (0.8, 100.0, "", "pass", []),
    (6.0, 100.0, "failed: never AIRBORNE", "rig stall", ["rig"]),
    (6.0, 5000.0, "failed: never AIRBORNE", "rig stall", ["rig", "firmware"]),
    (0.8, 5000.0, "failed: FAULT", "firmware stall", ["firmware"]),
    (3.9, 3900.0, "failed: FAULT", "firmware failure", []),
])
def test_attempt_verdict_names_who_stalled(rig_ms: float, fw_us: float, failure: str, verdict: str,
                                           stalled: list[str]) -> None:
    s = _summary(rig_ms, fw_us, passed=not failure)
    assert who_stalled(s) == stalled
    v, cause = attempt_cause(s, failure)
    assert v == verdict
    assert cause.startswith(failure) if failure else "serve late up to 0.8 ms" in cause
    if verdict == "rig stall":
        assert f"serve late up to {rig_ms:g} ms at 12.0 ms" in cause and "3 IMU frames and 2 plant" in cause
    if verdict == "firmware failure":
        assert "nobody stalled" in cause


def test_retry_policy_retries_stalls_only() -> None:
    from tests import rt_attempts

    before = len(rt_attempts.ATTEMPTS_SEEN)
    runs = iter([_summary(6.0, 100.0), _summary(0.5, 100.0, passed=True)])
    s, tries = rt_attempts.fly("t1", lambda: next(runs), lambda s: "" if s["passed"] else "failed: X")
    assert s is not None and [a.verdict for a in tries] == ["rig stall", "pass"]
    calls: list[int] = []

    def failing() -> dict[str, Any]:
        calls.append(1)
        return _summary(0.5, 100.0)

    s, tries = rt_attempts.fly("t2", failing, lambda s: "failed: FAULT")
    assert s is None and len(calls) == 1 and tries[0].verdict == "firmware failure"   # no retry
    assert "a firmware failure with no stall" in rt_attempts.failure_text("t2", tries)
    s, tries = rt_attempts.fly("t3", lambda: _summary(9.0, 100.0), lambda s: "failed: X")
    assert s is None and len(tries) == rt_attempts.ATTEMPTS
    assert f"all {rt_attempts.ATTEMPTS} attempts stalled" in rt_attempts.failure_text("t3", tries)
    table = rt_attempts.table()
    assert len(rt_attempts.ATTEMPTS_SEEN) - before == 3 + rt_attempts.ATTEMPTS
    assert any(line.startswith("t2 attempt 1: firmware failure") for line in table)
    del rt_attempts.ATTEMPTS_SEEN[before:]                # not this test's business at the end of the run


# ---------------------------------------------------- the rig's priority ---
def test_sim_sched_priority_key_default_range_and_below_the_firmware(raw_cfg: dict[str, Any],
                                                                   tmp_path: Path) -> None:
    assert load_config(REPO / "config" / "agro.toml").loop.sim_sched_priority == 70
    p = tmp_path / "c.toml"
    for value, ok in ((0, True), (79, True), (80, False), (99, False), (-1, False)):
        raw_cfg["loop"]["sim_sched_priority"] = value
        p.write_text(config_to_toml(raw_cfg), encoding="utf-8")
        if ok:
            assert load_config(p).loop.sim_sched_priority == value
        else:
            with pytest.raises(ConfigError, match=rf"loop\.sim_sched_priority: expected .*found {value}"):
                load_config(p)
    raw_cfg["loop"]["sched_priority"] = 0          # the firmware not real-time: the rig does not ask
    raw_cfg["loop"]["sim_sched_priority"] = 70
    p.write_text(config_to_toml(raw_cfg), encoding="utf-8")
    assert load_config(p).loop.sim_sched_priority == 70


def test_sched_priority_flag_overrides_the_key_and_stays_below_the_firmware() -> None:
    cfg = load_config(REPO / "config" / "agro.toml")
    assert serve_priority(cfg, None) == cfg.loop.sim_sched_priority
    assert serve_priority(cfg, 0) == 0 and serve_priority(cfg, 79) == 79
    with pytest.raises(ServeArgumentError,
                       match=r"--sched-priority: .*below loop.sched_priority = 80 .*found 80"):
        serve_priority(cfg, 80)


def test_serve_cli_refuses_a_priority_above_the_firmware_in_one_line(tmp_path: Path) -> None:
    from tests.cli_run import agro

    path, _ = _virtual_config(tmp_path, free_udp_port())
    rc, _out, err = agro("hil", "serve", "--config", str(path), "--wait", "0.2", "--sched-priority", "85")
    assert rc == 2 and "Traceback" not in err
    assert err.strip().splitlines()[-1].endswith("--sched-priority: expected an integer in [0, 98] and below "
                                                 "loop.sched_priority = 80 (the firmware preempts its "
                                                 "simulated robot), found 85")
    rc, _out, err = agro("hil", "serve", "--config", str(path), "--sched-priority", "x")
    assert rc == 2
    assert "--sched-priority: expected an integer in [0, 98] (0 = no SCHED_FIFO), found 'x'" in err


def test_serve_says_once_what_real_time_it_runs_without(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """No permission for SCHED_FIFO / mlockall: one stderr line before the loop, naming both, at the
    priority asked (the config's 70); then serve runs on (here: no firmware → exit 2)."""
    import hil.runners.procs
    import hil.runners.rig
    from firmware_py.cli import main

    asked: list[int] = []

    def refused(priority: int, cpu_affinity: Any = (), *, lock_memory: bool = True) -> RtReport:
        asked.append(priority)
        return RtReport(problems=[f"SCHED_FIFO {priority}: Operation not permitted",
                                  "mlockall: Cannot allocate memory (errno 12; raise RLIMIT_MEMLOCK)"])

    monkeypatch.setattr(hil.runners.rig, "realtime_setup", refused)
    monkeypatch.setattr(hil.runners.procs, "_quiet_gc", lambda: None)      # not in the test process
    path, _ = _virtual_config(tmp_path, free_udp_port())
    rc = main(["hil", "serve", "--config", str(path), "--wait", "0.05"])
    err = capsys.readouterr().err
    assert rc == 2 and asked == [70]
    said = [ln for ln in err.splitlines() if "real-time setup incomplete" in ln]
    assert said == ["agro hil serve: real-time setup incomplete, running without: SCHED_FIFO 70: Operation "
                    "not permitted; mlockall: Cannot allocate memory (errno 12; raise RLIMIT_MEMLOCK)"]


def test_rig_realtime_does_not_ask_when_the_firmware_does_not(monkeypatch: pytest.MonkeyPatch) -> None:
    import hil.runners.rig

    asked: list[int] = []
    monkeypatch.setattr(hil.runners.rig, "realtime_setup",
                        lambda p, cpu_affinity=(), *, lock_memory=True: asked.append(p) or RtReport())
    rep = hil.runners.rig.rig_realtime(70, 0)
    assert asked == [0] and any("loop.sched_priority = 0" in p for p in rep.problems)
    assert hil.runners.rig.rig_realtime(0, 80).problems == ["SCHED_FIFO: not asked (priority 0)"]
    assert hil.runners.rig.rig_realtime(70, 80).problems == [] and asked == [0, 0, 70]


# -------------------------------------------------------------- soak causes ---
def test_soak_names_the_cause_of_every_missed_throw() -> None:
    from hil.bench.soak import format_soak, throw_cause

    stalled = {"passed": False, "why": "never AIRBORNE", "rig_stalled": True, "serve_max_send_late_ms": 21.5,
               "serve_max_send_late_at_ms": -40.0, "rig_stall_ms": 4.0, "serve_first_stall_at_ms": -41.0}
    plain = {"passed": False, "why": "FAULT at 300 ms", "rig_stalled": False}
    assert throw_cause(stalled) == ("rig stall: serve 21.5 ms late at -40.0 ms (stall at 4.0 ms, first at "
                                    "-41.0 ms); never AIRBORNE")
    assert throw_cause(plain) == "firmware: FAULT at 300 ms"
    r = {"soak_minutes": 1.0, "wall_s": 61.0, "scenario": "paper-realistic", "throws_flown": 40,
         "throws_planned": 40, "throws_passed": 38, "outcomes": ["failed", "lands_upright"],
         "firmware_overruns": 3, "clock_only_stalls": 0, "clock_only_ticks": 60000,
         "clock_only_max_late_ms": 0.3, "serve_late_ticks": 2, "frames_lost": 0, "frames_from_firmware": 1,
         "loadavg_1min": 1.2, "met_pct": 95.0, "rig_stalls": 1,
         "cause_counts": {"rig stall: serve N ms late at -N ms (stall at N ms)": 1,
                          "firmware: FAULT at N ms": 1}}
    text = format_soak(r)
    assert "met the outcome 95.0 %; rig stalls 1" in text and "1 x firmware: FAULT at N ms" in text


# ------------------------------------------------------- what CI runs ---
def _pytest_commands(text: str) -> list[list[str]]:
    """Every pytest command line in a Makefile or shell script (variables left as words)."""
    out = []
    for line in text.splitlines():
        line = line.split(" #", 1)[0]
        if re.search(r"(^|[/ ])pytest\b", line) and not line.lstrip().startswith("#"):
            words = re.sub(r"[\"']", " ", line).split()
            out.append(words[next(i for i, w in enumerate(words) if w.endswith("pytest")):])
    return out


def test_every_pytest_run_of_ci_prints_the_closing_counts_line() -> None:
    """pyproject's addopts already has -q; one more (-qq) drops pytest's "N passed, N skipped"
    line, so no command CI runs (make test, make test-slow, make vcan-test) may add one."""
    addopts = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]["addopts"]
    base = addopts.split().count("-q")
    cmds = [*_pytest_commands((REPO / "Makefile").read_text()),
            *_pytest_commands((REPO / "tests" / "vm" / "vcan-test.sh").read_text())]
    assert len(cmds) >= 4, cmds
    for words in cmds:
        quiet = base + sum(w.count("q") for w in words if re.fullmatch(r"-q+", w)) + words.count("--quiet")
        assert quiet <= 1, f"{' '.join(words)}: -q {quiet} times with addopts {addopts!r}"


def test_ci_runs_the_readmes_test_command_and_the_slow_tests_with_times() -> None:
    ci = (REPO / ".ci" / "run").read_text()
    make = (REPO / "Makefile").read_text()
    readme = (REPO / "README.md").read_text()
    assert re.search(r"for target in test test-slow; do\s+.*make \"\$target\" PY=\"\$PY\" DURATIONS=30",
                     ci, re.S)
    assert "make test " in readme and "make test-slow" in readme
    rules = dict(re.findall(r"^([\w-]+): setup\n((?:\t.*\n)+)", make, re.M))
    assert '-m "not realtime and not slow"' in rules["test"] and "-m realtime" in rules["test"]
    assert '-m "slow and not realtime"' in rules["test-slow"]
    assert all("$(TIMES)" in rules[t] for t in ("test", "test-slow"))
    assert "--file-durations=$(DURATIONS)" in make and "--durations=$(DURATIONS)" in make


def test_file_durations_table_sums_per_file() -> None:
    from tests.conftest import file_durations_lines

    secs = Counter({"tests/a.py": 3.5, "tests/b.py": 10.25, "tests/c.py": 0.25})
    n = Counter({"tests/a.py": 2, "tests/b.py": 1, "tests/c.py": 4})
    lines = file_durations_lines(secs, n, 2)
    assert lines[0].split() == ["10.25s", "1", "tests", "tests/b.py"]
    assert lines[1].split() == ["3.50s", "2", "tests", "tests/a.py"]
    assert lines[2].split()[:3] == ["14.00s", "7", "tests"] and "over 3 files" in lines[2]
    assert len(lines) == 3


def test_load_raw_keeps_the_new_key_in_the_shipped_examples() -> None:
    """Every shipped config sets loop.sim_sched_priority below its loop.sched_priority."""
    for p in [REPO / "config" / "agro.toml", *sorted((REPO / "config" / "examples").glob("*.toml"))]:
        loop = load_raw(p)["loop"]
        assert 0 <= loop["sim_sched_priority"] < loop["sched_priority"], p


@pytest.mark.parametrize(("stall_at_ms", "stalled"), [(150.0, True), (250.0, False)])
def test_a_stall_after_the_fault_does_not_explain_it(tmp_path: Path, stall_at_ms: float,
                                                     stalled: bool) -> None:
    """The wire shows torque from release, then zero from 200 ms on (a FAULT): serve's first stall
    at 150 ms can explain it (rig stall), one first at 250 ms cannot (the firmware's own)."""
    from hil.runners.serve import _Throw

    path, _ = _virtual_config(tmp_path, free_udp_port())
    cfg = load_config(path)
    sc = load_scenario("paper")
    server = Server(cfg, sc, ServeOptions(realtime=False))
    try:
        th = _Throw(0, 0, server.rig.robot)
        server._begin(th)
        release, impact = round(sc.throw.release_s * 1e9), round(sc.throw.impact_time_s * 1e9)
        fault_ns = release + 200_000_000
        for t in range(0, impact + 20_000_000, 1_000_000):
            ser = th.series
            ser.t_ns.append(t)
            ser.attitude_rad.append((0.0, 0.0, 0.0))
            ser.rates_rad_s.append((0.0, 0.0, 0.0))
            ser.applied_nm.append((1.0 if release < t < fault_ns else 0.0,) + (0.0,) * 7)
            ser.wheel_speed_rad_s.append((0.0,) * 4)
            ser.delta_rad.append((0.0, 0.0))
            ser.body_cmd_nm.append((0.0, 0.0, 0.0))
        th.first_stall_at_ns = release + round(stall_at_ms * 1e6)
        th.max_send_late_ns = 9_000_000
        server._finish(th, th.series.t_ns[-1])
        server._settle()
    finally:
        server.close()
    s = server.throws[0].summary()
    assert s["outcome"] != "lands_upright" and "FAULT" in s["why"]
    assert s["serve_first_stall_at_ms"] == pytest.approx(release / 1e6 + stall_at_ms)
    assert s["rig_stalled"] is stalled
