"""Real-time HIL as a thin runner: ``agro hil serve`` + the real ``agro run``, two processes.

Runs only inside the private network namespace of :mod:`hil.runners.netns` (CAN frames travel as
python-can ``udp_multicast`` datagrams on ``lo``; MAVLink as UDP on 127.0.0.1). The runner

1. writes the robot config the two processes share (:func:`runner_config`): the user's config with
   its buses on udp_multicast groups, ``imu.url = udpin:127.0.0.1:PORT``, the scenario's
   ``[firmware]`` settings, the law and arithmetic asked for;
2. starts ``agro hil serve --config C --scenario S --json`` and ``agro run --config C --arm`` (the
   installed CLI next to this interpreter: the command that ships to the robot, not an in-process
   copy);
3. stops ``agro run`` with SIGINT (zero torque, axes idle) as soon as serve says the last throw
   was flown (its stderr line ``throw N of N flown``; serve keeps answering for
   :data:`hil.runners.serve.LINGER_S` after it, so the firmware stops with its links alive and its exit
   status is its own: 0 after a clean flight, 3 after a latched fault), waits for serve's verdict
   and returns serve's summary with ``mode = "realtime"`` and a ``firmware`` entry (its exit code,
   its overrun count and last status line as it printed them).

The outcome is serve's (it judges from its side of the wire); nothing here formats a report.
"""

from __future__ import annotations

import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_py.config import config_to_toml, load_raw
from firmware_py.errors import AgroError
from hil.runners.netns import in_private_netns
from hil.runners.procs import FIRST_PORT, GROUPS, IMU_PORT, run_children
from hil.scenario import Scenario

SERVE_WAIT_S = 30.0
_OVERRUNS = re.compile(r"\boverruns (\d+)")
# agro run's exit report (LoopStats.one_line): the worst wake-up lateness and the longest step
_PERIOD_ERR = re.compile(r"period error p50/p99/max [-\d.]+/[-\d.]+/([-\d.]+) us")
_STEP = re.compile(r"step p50/p99/max [-\d.]+/[-\d.]+/([-\d.]+) us")

__all__ = ["RealtimeResult", "agro_command", "attempt_cause", "firmware_loop", "run_children", "run_served",
           "runner_config", "who_stalled"]


def firmware_loop(stdout: str, stall_ms: float) -> dict[str, Any]:
    """From agro run's exit report: its loop's worst wake-up lateness and longest step (ms), and
    ``loop_stalled``: it woke ``stall_ms`` or more late (its own loop stalled that long: that alone
    makes its newest IMU sample too old). The longest step is reported, not judged: the first
    steps after start-up take ~8 ms here every time, before any input is judged. None when agro
    run printed no report."""
    errs, steps = _PERIOD_ERR.findall(stdout), _STEP.findall(stdout)
    if not errs or not steps:
        return {"max_period_error_ms": None, "max_step_ms": None, "loop_stalled": None}
    err_ms, step_ms = float(errs[-1]) / 1e3, float(steps[-1]) / 1e3
    return {"max_period_error_ms": round(err_ms, 3), "max_step_ms": round(step_ms, 3),
            "loop_stalled": err_ms >= stall_ms}


def who_stalled(summary: dict[str, Any]) -> list[str]:
    """Who stalled in a served attempt: "rig" (serve's MAVLink went out ``rig_stall_ms`` late or
    more between the arm command and the end of a throw) and/or "firmware" (agro run's loop
    woke or stepped that late), from the keys :func:`run_served` puts in its summary."""
    out = []
    throws = summary.get("throws") or [summary]
    if any(t.get("rig_stalled") for t in throws):
        out.append("rig")
    if (summary.get("firmware") or {}).get("loop_stalled"):
        out.append("firmware")
    return out


def attempt_cause(summary: dict[str, Any], failure: str) -> tuple[str, str]:
    """(verdict, cause) of one served attempt that missed its acceptance for ``failure`` ('' = met).

    verdict: "pass"; "rig stall" (the simulated robot stalled: not the firmware's failure);
    "firmware stall" (agro run's own loop stalled, the rig did not: the machine starved it);
    "firmware failure" (nobody stalled: the firmware did not do its job)."""
    throws = summary.get("throws") or [summary]
    worst = max((t.get("serve_max_send_late_ms") or 0.0 for t in throws), default=0.0)
    frames = sum(t.get("serve_imu_frames_late") or 0 for t in throws)
    steps = sum(t.get("serve_plant_steps_late") or 0 for t in throws)
    fw = summary.get("firmware") or {}
    at = next((t.get("serve_max_send_late_at_ms") for t in throws
               if t.get("serve_max_send_late_ms") == worst), None)
    rt = [p for t in throws[:1] for p in ((t.get("serve_rt") or {}).get("problems") or [])]
    rig = (f"serve late up to {worst:g} ms at {at} ms of the throw clock (stall at "
           f"{throws[0].get('rig_stall_ms')} ms), {frames} IMU frames and {steps} plant steps late"
           + (f", serve without {'; '.join(rt)}" if rt else ""))
    loop = (f"agro run's loop woke up to {fw.get('max_period_error_ms')} ms late, longest step "
            f"{fw.get('max_step_ms')} ms")
    if not failure:
        return "pass", f"{rig}; {loop}"
    stalled = who_stalled(summary)
    if "rig" in stalled:
        return "rig stall", f"{failure}; {rig}"
    if "firmware" in stalled:
        return "firmware stall", f"{failure}; {loop}"
    return "firmware failure", f"{failure}; nobody stalled ({rig}; {loop})"


def agro_command() -> list[str]:
    """The installed ``agro`` next to this interpreter (a venv's bin/), else the one on PATH."""
    here = Path(sys.executable).parent / "agro"
    if here.exists():
        return [str(here)]
    found = shutil.which("agro")
    if found is None:
        raise AgroError("the agro command is not installed (pip install -e . puts it next to python)")
    return [found]


def runner_config(raw: dict[str, Any], sc: Scenario, *, law: str | None = None, arithmetic: str | None = None,
                  imu_port: int = IMU_PORT, log_dir: str | None = None) -> dict[str, Any]:
    """The config document both processes read (see the module docstring); ``raw`` is not changed."""
    doc = json.loads(json.dumps(raw))
    can_t = doc.setdefault("can", {})
    for i, b in enumerate(can_t.get("bus", [])):
        b["uri"] = f"udp_multicast:{GROUPS[i]}:{FIRST_PORT + i}"
    doc.setdefault("imu", {})["url"] = f"udpin:127.0.0.1:{imu_port}"
    robot = doc.setdefault("robot", {})
    control = doc.setdefault("control", {})
    if sc.firmware_wheel_speed_limit_rad_s > 0.0:
        robot["wheel_speed_limit_rad_s"] = sc.firmware_wheel_speed_limit_rad_s
    steering = control.setdefault("steering", {})
    if sc.firmware_steering:
        steering["mode"] = sc.firmware_steering
    if sc.firmware_steering_choose:
        steering["choose"] = sc.firmware_steering_choose
    if sc.firmware_body_box is not None:
        control["body_box"] = sc.firmware_body_box
    if law:
        control["law"] = law
    if arithmetic:
        control["arithmetic"] = arithmetic
    if log_dir:
        doc.setdefault("log", {})["dir"] = log_dir
    return doc


@dataclass
class RealtimeResult:
    """serve's summary (mode "realtime", plus ``firmware``) and the two processes' outputs."""

    summary: dict[str, Any]
    serve_stderr: str
    firmware_stdout: str
    firmware_stderr: str


def _await_ready(p: subprocess.Popen[str], timeout_s: float) -> str:
    """serve's stderr up to its "waiting ... for the firmware" line (its loop is about to run)."""
    assert p.stderr is not None
    seen: list[str] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        r, _w, _x = select.select([p.stderr], [], [], 0.5)
        if r:
            line = p.stderr.readline()
            if not line:
                break
            seen.append(line)
            if "for the firmware" in line:
                break
        elif p.poll() is not None:
            break
    return "".join(seen)


def _clear_faults(p: subprocess.Popen[str], every_s: float, stop: threading.Event, out: Path) -> None:
    """SIGUSR2 (clear a latched fault, honoured only in FAULT with no cause left) every ``every_s``:
    the operator who picks the robot up after a faulted throw; serve re-arms it before the next.
    Only once agro run says its handlers are installed (SIGUSR2's default action ends a process)."""
    while "SIGUSR2" not in out.read_text(errors="replace"):
        if stop.wait(0.1) or p.poll() is not None:
            return
    while not stop.wait(every_s):
        if p.poll() is not None:
            return
        p.send_signal(signal.SIGUSR2)


def _stop(p: subprocess.Popen[str], timeout_s: float, signalled: threading.Event | None = None
          ) -> tuple[str, str]:
    """SIGINT (once: ``signalled`` says it was sent already), then wait; kill after ``timeout_s``."""
    if p.poll() is None and (signalled is None or not signalled.is_set()):
        p.send_signal(signal.SIGINT)
    try:
        return p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


def _read_serve(p: subprocess.Popen[str], repeat: int, on_last: Callable[[], None], err: list[str]) -> None:
    """serve's stderr into ``err``; ``on_last()`` at the line saying the last throw was flown."""
    assert p.stderr is not None
    last = f"throw {repeat} of {repeat} flown"
    for line in p.stderr:
        err.append(line)
        if last in line:
            on_last()


def run_served(config_path: str | None, sc: Scenario, *, controller: str | None = None, seed: int = 0,
               arithmetic: str | None = None, repeat: int = 1, wait_s: float = SERVE_WAIT_S,
               record_dir: str | None = None, plot: str | None = None,
               clear_faults_every_s: float | None = None) -> RealtimeResult:
    """Fly ``sc`` with ``agro hil serve`` + ``agro run`` (must already be inside the namespace).

    ``record_dir``: serve records its CAN logs under DIR/serve, agro run its flight log under
    DIR/firmware; ``plot``: serve draws the flight; ``clear_faults_every_s``: send agro run SIGUSR2
    that often (back-to-back throws after a faulted one)."""
    if not in_private_netns():
        raise AgroError("real-time HIL must run inside the private network namespace (hil.runners.netns)")
    raw = load_raw(config_path)
    agro = agro_command()
    with tempfile.TemporaryDirectory(prefix="agro-hil-rt-") as tmp:
        cfg_path = Path(tmp, "robot.toml")
        cfg_path.write_text(config_to_toml(runner_config(raw, sc, law=controller, arithmetic=arithmetic,
                                                         log_dir=str(Path(tmp, "flights")))),
                            encoding="utf-8")
        env = dict(os.environ)
        scenario = sc.source or sc.name
        serve_cmd = [*agro, "hil", "serve", "--config", str(cfg_path), "--scenario", scenario, "--seed",
                     str(seed), "--wait", f"{wait_s:g}", "--repeat", str(repeat), "--json",
                     *(("--record", str(Path(record_dir, "serve").resolve())) if record_dir else ()),
                     *(("--plot", str(Path(plot).resolve())) if plot else ())]
        log = (("--log-dir", str(Path(record_dir, "firmware").resolve())) if record_dir else ("--no-log",))
        run_cmd = [*agro, "run", "--config", str(cfg_path), "--arm", *log]
        serve = subprocess.Popen(serve_cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 env=env, cwd=tmp)
        early = _await_ready(serve, 30.0)      # agro run's start-up window needs serve answering
        fw_out_path, fw_err_path = Path(tmp, "run.out"), Path(tmp, "run.err")
        with fw_out_path.open("w") as fo, fw_err_path.open("w") as fe:    # a file: never a full pipe
            fw = subprocess.Popen(run_cmd, stdout=fo, stderr=fe, text=True, env=env, cwd=tmp)
        stop_clearing = threading.Event()
        clearer = None
        if clear_faults_every_s:
            clearer = threading.Thread(target=_clear_faults, args=(fw, clear_faults_every_s, stop_clearing,
                                                                        fw_out_path),
                                       daemon=True)
            clearer.start()
        budget = wait_s + repeat * (sc.run_s + 5.0) + 30.0
        signalled = threading.Event()

        def stop_firmware() -> None:
            """The flight is over: no more fault clearing (SIGUSR2 ends a process whose handlers
            are gone), then SIGINT while serve still answers."""
            stop_clearing.set()
            if clearer is not None:
                clearer.join(1.0)
            if not signalled.is_set() and fw.poll() is None:
                signalled.set()
                fw.send_signal(signal.SIGINT)

        def read_out() -> None:
            out_parts.append(serve.stdout.read() if serve.stdout is not None else "")

        err_lines = [early]
        out_parts: list[str] = []
        pumps = [threading.Thread(target=_read_serve, args=(serve, repeat, stop_firmware, err_lines),
                                  daemon=True),
                 threading.Thread(target=read_out, daemon=True)]
        for th in pumps:
            th.start()
        try:
            serve.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            serve.send_signal(signal.SIGINT)
            try:
                serve.wait(timeout=10.0)
            except subprocess.TimeoutExpired:
                serve.kill()
                serve.wait()
        finally:
            for th in pumps:
                th.join(10.0)
            stop_clearing.set()
            if clearer is not None:
                clearer.join(5.0)
            _stop(fw, 15.0, signalled)
            f_out = fw_out_path.read_text(errors="replace")
            f_err = fw_err_path.read_text(errors="replace")
        s_out, s_err = "".join(out_parts), "".join(err_lines)
    lines = [ln for ln in s_out.strip().splitlines() if ln.startswith("{")]
    if serve.returncode not in (0, 1) or not lines:
        last = (s_err.strip().splitlines() or [f"exit {serve.returncode}"])[-1]
        fw_last = (f_err.strip().splitlines() or f_out.strip().splitlines() or ["no output"])[-1]
        raise AgroError(f"real-time HIL failed: agro hil serve: {last} (agro run: {fw_last})")
    summary: dict[str, Any] = json.loads(lines[-1])
    overruns = [int(m) for m in _OVERRUNS.findall(f_out)]
    out_lines = f_out.strip().splitlines()
    stopped = next((ln for ln in out_lines if ln.startswith("agro run: stopped")), "")
    summary["mode"] = "realtime"
    summary["serve_overruns"] = summary.get("overruns")
    stall_ms = summary.get("rig_stall_ms")          # serve's (every throw has the same); none flown: never
    stall_ms = float(stall_ms) if stall_ms is not None else float("inf")
    summary["firmware"] = {"exit_code": fw.returncode, "overruns": overruns[-1] if overruns else None,
                           "last_line": out_lines[-1] if out_lines else "",
                           "stopped": stopped, **firmware_loop(f_out, stall_ms)}
    summary["stalled"] = who_stalled(summary)
    if overruns:
        summary["overruns"] = overruns[-1]
    return RealtimeResult(summary, s_err, f_out, f_err)
