"""What the benchmark sections share: the JSON type and p50/p99/max of nanosecond samples."""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

Json = dict[str, Any]


def percentiles_us(samples_ns: Sequence[int] | np.ndarray) -> Json:
    """p50/p99/max (nearest rank) of nanosecond samples, in µs; n = count."""
    a = np.sort(np.asarray(samples_ns, dtype=np.int64))
    if a.size == 0:
        return {"p50": None, "p99": None, "max": None, "n": 0}

    def rank(q: float) -> float:
        k = max(0, min(a.size - 1, math.ceil(q / 100.0 * a.size) - 1))
        return round(float(a[k]) / 1000.0, 3)

    return {"p50": rank(50), "p99": rank(99), "max": round(float(a[-1]) / 1000.0, 3), "n": int(a.size)}


def run_json_child(cmd: Sequence[str], env: Mapping[str, str], timeout_s: float,
                   what: str) -> tuple[Json | None, str]:
    """Run a benchmark child process (``cmd``, usually ``unshare -n -- python -m ...``) and parse the
    one JSON object it prints: (result, "") or (None, why) naming ``what`` — its own last stderr line
    when it failed, never a traceback of ours."""
    try:
        p = subprocess.run(list(cmd), capture_output=True, text=True, env=dict(env), timeout=timeout_s,
                           check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return None, f"{what}: {exc}"
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or [f"exit status {p.returncode}"])[-1]
        return None, f"{what} failed: {tail}"
    try:
        return json.loads(p.stdout), ""
    except ValueError:
        return None, f"{what} printed no JSON"


FirmwareArgs = Callable[[int, Any, Any, Any], tuple[Any, ...]]


def run_rig(fw_cfg: Any, sc: Any, duration_s: float, firmware_main: Callable[..., None],
            firmware_args: FirmwareArgs, label: str, what: str) -> dict[str, Json]:
    """The real-time rig of the bench: plant + simulated drives, IMU simulator and ``firmware_main``
    as three forked processes meeting at one CLOCK_MONOTONIC origin 1 s from now.
    ``firmware_args(t_start_ns, barrier, done, out)`` gives the firmware process its arguments.
    Returns each process's result by role (hil.runners.realtime.run_children)."""
    import multiprocessing as mp
    import time

    from hil.runners.procs import IMU_PORT, TRUTH_FIELDS, imu_main, plant_main
    from hil.runners.realtime import run_children

    ctx = mp.get_context("fork")
    truth = ctx.Array("d", TRUTH_FIELDS)
    barrier = ctx.Barrier(3)
    done = ctx.Event()
    out: Any = ctx.Queue()
    t_start = time.monotonic_ns() + 1_000_000_000
    procs = [
        ctx.Process(target=plant_main, name=f"{label}-plant",
                    args=(fw_cfg, sc, t_start, duration_s, 0, truth, barrier, done, out)),
        ctx.Process(target=imu_main, name=f"{label}-imu",
                    args=(fw_cfg, sc, t_start, duration_s, 0, truth, IMU_PORT, barrier, done, out)),
        ctx.Process(target=firmware_main, name=f"{label}-firmware",
                    args=firmware_args(t_start, barrier, done, out)),
    ]
    results: dict[str, Json] = run_children(procs, out, duration_s + 61.0, what)
    return results
