"""Step cost with and without the Foxglove live view (``python -m hil.bench.live``): a benchmark.

Runs :func:`hil.bench.firmware_loop.run_loop_benchmark` (the real firmware on the monotonic clock,
in-process I/O, law active) ``--repeats`` times each way, interleaved (off, on, off, on, …)
so that the machine's load drifts alike over both, and prints step p50/p99/max and overruns
per run, plus the medians. "on" attaches :class:`firmware_py.live.LiveView` at
``--rate-hz`` publishing to a foxglove-sdk context with an MCAP sink (what a connected client
costs the publishing thread; a WebSocket client adds only the server's own Rust threads).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from firmware_py.config import load_config
from firmware_py.firmware import Firmware
from hil.bench.firmware_loop import run_loop_benchmark


def _live_attach(rate_hz: float, out_dir: Path) -> Callable[[Firmware], Callable[[], None]]:
    import foxglove

    from firmware_py.live import LiveView

    def attach(fw: Firmware) -> Callable[[], None]:
        ctx = foxglove.Context()
        writer = foxglove.open_mcap(str(out_dir / f"live-{os.getpid()}-{id(fw)}.mcap"), context=ctx)
        view = LiveView(fw.ring, rate_hz, context=ctx)
        view.start()

        def detach() -> None:
            view.stop()
            writer.close()

        return detach

    return attach


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.bench.live", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0, help="per run (default: 5)")
    ap.add_argument("--repeats", type=int, default=3, help="runs each way (default: 3)")
    ap.add_argument("--rate-hz", type=float, default=50.0, help="live view rate (default: 50)")
    ap.add_argument("--no-rt", action="store_true", help="skip SCHED_FIFO / mlockall")
    args = ap.parse_args(argv)
    cfg = load_config(None)
    rows: dict[str, list[dict[str, Any]]] = {"off": [], "on": []}
    with tempfile.TemporaryDirectory() as tmp:
        attach = _live_attach(args.rate_hz, Path(tmp))
        for _ in range(args.repeats):
            for mode in ("off", "on"):
                r = run_loop_benchmark(args.seconds, cfg, rt=not args.no_rt, garbage=False,
                                       attach=attach if mode == "on" else None)
                rows[mode].append({"step_us": r["step_us"], "overruns": r["overruns"],
                                   "load": os.getloadavg()[0]})
                print(mode, json.dumps(rows[mode][-1]), flush=True)
    for mode, rs in rows.items():
        p50 = statistics.median(x["step_us"]["p50"] for x in rs)
        p99 = statistics.median(x["step_us"]["p99"] for x in rs)
        print(f"live view {mode}: median step p50 {p50:.1f} µs, p99 {p99:.1f} µs over {len(rs)} runs")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
