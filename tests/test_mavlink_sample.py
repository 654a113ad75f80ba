"""drivers.mavlink_sample.SampleWriter on its own: a sample is written exactly when every value is
finite and inside the envelope (checked against the plain predicate), else it is left untouched."""

from __future__ import annotations

import math
from types import SimpleNamespace

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.imu import ImuSample
from drivers.mavlink_faults import FaultWindow
from drivers.mavlink_sample import SampleWriter
from drivers.mavlink_stats import MavlinkImuStats

MS = 1_000_000
MAX_ANGLE, MAX_RATE, MAX_ACCEL = 3.2, 35.0, 294.0
value = st.one_of(st.floats(-50.0, 50.0), st.sampled_from([math.nan, math.inf, -math.inf]))


def _writer() -> tuple[SampleWriter, MavlinkImuStats, FaultWindow, list[tuple[int, int]]]:
    stats, win, mapped = MavlinkImuStats(), FaultWindow(10, 5, 1, 3, 3), []

    def map_time(now_ns: int, boot_ms: int) -> int:
        mapped.append((now_ns, boot_ms))
        return now_ns - 1

    return SampleWriter(MAX_ANGLE, MAX_RATE, MAX_ACCEL, stats, map_time, win.reject), stats, win, mapped


def _att(boot_ms: int, v: list[float]) -> SimpleNamespace:
    header = SimpleNamespace(msgId=mavlink2.MAVLINK_MSG_ID_ATTITUDE)
    return SimpleNamespace(_header=header, time_boot_ms=boot_ms, roll=v[0], pitch=v[1], yaw=v[2],
                           rollspeed=v[3], pitchspeed=v[4], yawspeed=v[5])


@settings(max_examples=400, deadline=None)
@given(v=st.lists(value, min_size=6, max_size=6))
def test_attitude_is_written_exactly_when_finite_and_inside_the_envelope(v: list[float]) -> None:
    w, stats, win, mapped = _writer()
    s = ImuSample()
    before = (list(s.attitude_rad), list(s.rates_rad_s), s.updates, s.attitude_sample_ns)
    ok = w.on_attitude(7 * MS, _att(42, v), s)
    finite = all(math.isfinite(x) for x in v)
    inside = finite and all(abs(x) <= MAX_ANGLE for x in v[:3]) and all(abs(x) <= MAX_RATE for x in v[3:])
    assert ok == (1 if inside else -1)
    if inside:
        assert (list(s.attitude_rad), list(s.rates_rad_s)) == (v[:3], v[3:])
        assert (s.updates, s.attitude_rx_ns, s.attitude_boot_ms) == (1, 7 * MS, 42)
        assert mapped == [(7 * MS, 42)] and s.attitude_sample_ns == 7 * MS - 1
    else:
        assert (list(s.attitude_rad), list(s.rates_rad_s), s.updates, s.attitude_sample_ns) == before
        assert (stats.invalid, stats.out_of_range) == ((0, 1) if finite else (1, 0))
        names = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")
        k = names.index(win.rejected_field.removeprefix("ATTITUDE."))
        named = v[k]                                 # the field named is one that breaks its limit
        assert named == win.rejected_value or (math.isnan(named) and math.isnan(win.rejected_value))
        assert not math.isfinite(named) or abs(named) > (MAX_ANGLE if k < 3 else MAX_RATE)


@settings(max_examples=300, deadline=None)
@given(a=st.lists(st.one_of(st.floats(-400.0, 400.0), st.just(math.nan)), min_size=3, max_size=3),
       has=st.booleans())
def test_accel_is_written_exactly_when_finite_and_within_the_magnitude(a: list[float], has: bool) -> None:
    w, _stats, _win, _mapped = _writer()
    s = ImuSample()
    ok = w.on_accel(3 * MS, a[0], a[1], a[2], s, has)
    norm = math.sqrt(sum(x * x for x in a))
    want = 0 if not has else (1 if math.isfinite(norm) and norm * norm <= MAX_ACCEL ** 2 else -1)
    assert ok == want
    assert (list(s.accel_m_s2) == a and s.accel_rx_ns == 3 * MS) if want == 1 else s.accel_rx_ns != 3 * MS


def test_stream_interval_uses_receive_times_or_the_stamps_of_a_backlog() -> None:
    w, _stats, _win, _mapped = _writer()
    s = ImuSample()
    good = [0.1] * 6
    w.on_attitude(100 * MS, _att(10, good), s)
    w.on_attitude(104 * MS, _att(12, good), s)      # 4 ms between receptions, 2 ms between stamps
    assert w.attitude_interval_ns == 4 * MS
    w.on_attitude(104 * MS, _att(22, good), s)      # read in the same poll: the stamps say 10 ms
    assert w.attitude_interval_ns == 10 * MS
