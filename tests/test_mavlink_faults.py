"""drivers.mavlink_faults.FaultWindow on its own: the running sums against plain sums over the last
n pushes, the reason's order, the latched detail."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.mavlink_faults import (
    FAULT_BAD_CRC,
    FAULT_INVALID,
    FAULT_SEQ_GAP,
    FAULT_SIGNATURE,
    FaultWindow,
)

pushes = st.lists(st.tuples(st.integers(-1, 5), st.integers(0, 1), st.integers(0, 1), st.integers(0, 1)),
                  max_size=300)


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 40), seq=pushes, limits=st.tuples(*[st.integers(1, 8)] * 4))
def test_sums_and_reason_match_plain_sums_over_the_last_n_frames(n: int, seq: list[tuple[int, int, int, int]],
                                                                 limits: tuple[int, int, int, int]) -> None:
    gap, inv, bad, sig = limits
    w = FaultWindow(n, gap, inv, bad, sig)
    for k, p in enumerate(seq):
        w.push(*p)
        last = seq[max(0, k + 1 - n):k + 1]
        sums = tuple(sum(col) for col in zip(*last, strict=True))
        assert (w.lost, w.bad_crc, w.invalid, w.sig) == sums
        lost, b, i, s = sums
        want = (FAULT_INVALID if i >= inv else FAULT_SEQ_GAP if lost >= gap else
                FAULT_BAD_CRC if b >= bad else FAULT_SIGNATURE if s >= sig else "")
        assert w.fault_reason() == want


def test_rejection_and_latched_detail() -> None:
    w = FaultWindow(10, 5, 1, 3, 3)
    assert w.fault_reason() == "" and "last rejected" not in w.fault_detail()
    assert w.reject("ATTITUDE", ("roll", "pitch"), (0.1, math.nan), math.inf) == -1
    assert (w.rejected_field, math.isnan(w.rejected_value)) == ("ATTITUDE.pitch", True)
    assert w.rejected_limit == math.inf
    w.push(0, 0, 1, 0)
    w.latch_detail()
    w.reject("accel", ("|a|",), (400.0,), 294.0)
    for _ in range(10):
        w.push(0, 0, 0, 0)                       # the burst leaves the window
    assert w.fault_reason() == ""
    latched = w.fault_detail()
    assert latched.startswith("last 10 frames: lost 0 (limit 5), bad crc 0 (limit 3), invalid 1 (limit 1)")
    assert latched.endswith("last rejected: ATTITUDE.pitch = nan (not finite)")
    now = w.fault_detail(latched=False)
    assert "invalid 0 (limit 1)" in now and now.endswith("accel.|a| = 400.0 (limit ±294)")
