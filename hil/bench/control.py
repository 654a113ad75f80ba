"""``agro bench`` section ``control``: wall time of one ``AttitudeLaw.step`` per law and arithmetic.

Fed the closed-loop states of random throws in time order (so L̂ and a min-time plan evolve as
in flight), each call timed with ``perf_counter_ns`` with the cyclic GC off."""

from __future__ import annotations

import gc
import time
from array import array
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from firmware_py.config import Config
from firmware_py.control import LAW_FACTORIES, make_law
from firmware_py.control.base import AttitudeLaw, Reference
from firmware_py.errors import AgroError
from firmware_py.model import AxisModel
from hil.bench.common import Json, percentiles_us


def flight_states(cfg: Config, law: str, throws: int = 8, seed: int = 0
                  ) -> tuple[list[list[float]], list[list[float]]]:
    """Realistic law inputs: the closed-loop states of ``throws`` random throws under ``law``.

    Flown by the batch simulator (attitude ±45°, rates ±3 rad/s, inertia ±20 %, 1 s each),
    returned throw after throw in time order as plain lists (what the loop hands a law), so
    stateful laws (L̂, a min-time plan) see the sequence they would see in flight.
    """
    from hil.campaigns.batch import BATCH_LAWS, sample_throws, simulate_batch

    name = law if law in BATCH_LAWS else "bs"
    res = simulate_batch(cfg, name, sample_throws(throws, seed), duration_s=1.0, record=True)
    assert res.x_traj_rad is not None and res.w_traj_rad_s is not None
    x = np.transpose(res.x_traj_rad, (1, 0, 2)).reshape(-1, 3)
    w = np.transpose(res.w_traj_rad_s, (1, 0, 2)).reshape(-1, 3)
    return [list(map(float, r)) for r in x], [list(map(float, r)) for r in w]


def time_law_step(law: AttitudeLaw, model: AxisModel, xs: Sequence[Sequence[float]],
                  ws: Sequence[Sequence[float]], iters: int) -> array[int]:
    """ns per ``law.step`` call (timer read around each call), cycling through the states in order."""
    ref = Reference()
    st = law.new_state()
    out = [0.0, 0.0, 0.0]
    step = law.step
    clock = time.perf_counter_ns
    m = len(xs)
    for i in range(min(iters, 200)):  # warm up: caches, lazily built constants
        step(xs[i % m], ws[i % m], ref, model, st, out)
    st = law.new_state()
    samples = array("q", bytes(8 * iters))
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(iters):
            x, w = xs[i % m], ws[i % m]
            t0 = clock()
            step(x, w, ref, model, st, out)
            samples[i] = clock() - t0
    finally:
        if was_enabled:
            gc.enable()
    return samples


def timer_overhead_ns(iters: int = 20000) -> int:
    """Median cost of two back-to-back ``perf_counter_ns`` reads (included in every sample)."""
    clock = time.perf_counter_ns
    d = array("q", bytes(8 * iters))
    for i in range(iters):
        t0 = clock()
        d[i] = clock() - t0
    return int(np.median(np.asarray(d)))


def bench_control(cfg: Config, iters: int, progress: Callable[[str], None]) -> Json:
    """``control_step_us[law][arithmetic]``; fixed is null where the law has no fixed version."""
    model = AxisModel.nominal(cfg.robot)
    cfg_float = replace(cfg, control=replace(cfg.control, arithmetic="float"))
    cfg_fixed = replace(cfg, control=replace(cfg.control, arithmetic="fixed"))
    out: Json = {}
    notes: dict[str, str] = {}
    for name in LAW_FACTORIES:
        per: Json = {}
        float_law = make_law(name, cfg_float)
        xs, ws = flight_states(cfg, name)
        for arith, c in (("float", cfg_float), ("fixed", cfg_fixed)):
            try:
                law = make_law(name, c)
            except AgroError as exc:
                per[arith] = None
                notes[f"{name}.{arith}"] = str(exc)
                continue
            if arith == "fixed" and type(law) is type(float_law):
                per[arith] = None
                notes[f"{name}.{arith}"] = "make_law returned the float law"
                continue
            progress(f"control step {name}/{arith} ({iters} calls)")
            per[arith] = percentiles_us(time_law_step(law, model, xs, ws, iters))
            per[arith]["class"] = type(law).__name__
        out[name] = per
    return {"control_step_us": out, "control_step_timer_overhead_us": round(timer_overhead_ns() / 1000.0, 3),
            "control_step_inputs": "closed-loop states of 8 random throws x 1 s under the same law (batch "
                                   "simulator), in time order",
            "control_step_notes": notes}


# ------------------------------------------------------------- 1 kHz loop ---
