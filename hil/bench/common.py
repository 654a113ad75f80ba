"""What the benchmark sections share: the JSON type and p50/p99/max of nanosecond samples."""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Mapping, Sequence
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
