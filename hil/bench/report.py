"""``agro bench``: the human-readable report of a result (the JSON keys of the sections)."""

from __future__ import annotations

from typing import Any

from hil.bench.common import Json


def _fmt(d: Any) -> str:
    if not isinstance(d, dict) or d.get("p50") is None:
        return "n/a"
    return f"p50 {d['p50']:.2f}  p99 {d['p99']:.2f}  max {d['max']:.2f} us"


def format_report(r: Json) -> str:
    lines: list[str] = []
    cs = r.get("control_step_us")
    if isinstance(cs, dict):
        lines.append(f"control step (timer overhead {r.get('control_step_timer_overhead_us')} us included; "
                     "target p99 < 50 us float, < 100 us fixed)")
        for law, per in cs.items():
            for arith in ("float", "fixed"):
                lines.append(f"  {law:<8} {arith:<6} {_fmt(per.get(arith))}")
    if r.get("loop_setup") is not None:
        lines.append(f"1 kHz loop, {r.get('loop_duration_s')} s ({r['loop_setup']})")
        lines.append(f"  period error  {_fmt(r.get('loop_period_error_us'))}   (target p99 < 100 us)")
        lines.append(f"  overruns      {r.get('loop_overruns')}   (target 0)")
        lines.append(f"  step time     {_fmt(r.get('loop_step_us'))}")
        lines.append(f"  IMU->CAN      {_fmt(r.get('imu_to_can_latency_us'))}   (HIL loop)")
        if r.get("imu_to_can_shipped_us") is not None:
            lines.append(f"  IMU->CAN, shipped loop ({r.get('imu_to_can_shipped_loop')}), IMU clock "
                         f"{r.get('imu_to_can_drift_ppm'):g} ppm: {_fmt(r.get('imu_to_can_shipped_us'))}"
                         f"   (target p99 < 300 us); doubled {r.get('imu_doubled_samples')}, skipped "
                         f"{r.get('imu_skipped_samples')} samples "
                         f"(grid: {r.get('imu_doubled_samples_grid')}, {r.get('imu_skipped_samples_grid')})")
        if r.get("imu_to_can_imu_trigger_us") is not None:
            lines.append(f"  IMU->CAN, in-process, loop on the 1 kHz grid:           "
                         f"{_fmt(r.get('imu_to_can_grid_us'))}")
            lines.append(f"  IMU->CAN, in-process, [loop] imu_trigger = true:        "
                         f"{_fmt(r.get('imu_to_can_imu_trigger_us'))}")
    if r.get("io_bus_kind") is not None:
        from hil.bench.io import format_io

        lines += format_io(r)
    if r.get("lockstep_realtime_factor") is not None:
        lines.append(f"lockstep HIL   {r['lockstep_realtime_factor']:.2f} x real time   (target >= 5)  "
                     f"[{r.get('lockstep_setup')}]")
        per_core = r.get("lockstep_realtime_factor_cpu_by_scenario")
        if per_core:
            lines.append("  per core (sim_s / cpu_s, target >= 10 on paper-realistic): "
                         + "  ".join(f"{k} {v:.2f}x" for k, v in per_core.items()))
    if r.get("monte_carlo_10k_s") is not None:
        lines.append(f"Monte Carlo    {r['monte_carlo_throws']} throws x 1 s, "
                     f"{r['monte_carlo_workers']} worker(s): 10k time {r['monte_carlo_10k_s']:.2f} s "
                     f"({r['monte_carlo_10k_s_method']}; target < 20 s)")
        for law, d in r["monte_carlo_detail"].items():
            lines.append(f"  {law:<8} success {d['success']:.2%}   "
                         f"yaw within 1 deg {d['yaw_within_tol']:.2%}   "
                         f"all axes {d['all_axes']:.2%}   ({r['monte_carlo_s_per_law'][law]:.2f} s)")
        if r.get("monte_carlo_map_png"):
            lines.append(f"  success map: {r['monte_carlo_map_png']}")
    if r.get("monte_carlo_realistic") is not None:
        from hil.campaigns.realistic import format_realistic

        lines.append(f"Monte Carlo, realistic robot ({r['monte_carlo_realistic']['wall_s']:.1f} s)")
        lines += format_realistic(r["monte_carlo_realistic"])
    return "\n".join(lines)
