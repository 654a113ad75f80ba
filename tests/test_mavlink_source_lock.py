"""drivers.mavlink_sources.SourceLock on its own: routing of random frame streams against a plain
model of the rules (docs/mavlink.md "One autopilot"), sequence accounting, the status texts."""

from __future__ import annotations

from collections import Counter
from types import SimpleNamespace

from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink_sources import COMMAND, DROP, FOREIGN_SLOTS, SourceLock
from drivers.mavlink_stats import MavlinkImuStats
from drivers.timebase import NEVER_NS

MS = 1_000_000
HB = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
CMD = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
ATT = mavlink2.MAVLINK_MSG_ID_ATTITUDE
GCS = mavlink2.MAV_TYPE_GCS
INVALID = mavlink2.MAV_AUTOPILOT_INVALID


class Pushes:
    def __init__(self) -> None:
        self.lost = 0

    def __call__(self, lost: int, bad: int, inv: int, sig: int) -> None:
        self.lost += lost


def _lock(system: int = 0, component: int = 0,
          commanders: tuple[int, ...] = ()) -> tuple[SourceLock, MavlinkImuStats, Pushes]:
    stats, push = MavlinkImuStats(), Pushes()
    return SourceLock(system, component, commanders, stats, push), stats, push


frames = st.lists(st.tuples(st.sampled_from([HB, CMD, ATT]),
                            st.sampled_from([(1, 1), (1, 2), (2, 1), (7, 9), (255, 190)]),
                            st.sampled_from([2, 10, GCS]), st.sampled_from([3, 12, INVALID])),
                  max_size=60)


@settings(max_examples=300, deadline=None)
@given(stream=frames, cfg_sys=st.sampled_from([0, 1, 2]), cfg_comp=st.sampled_from([0, 1]),
       commanders=st.sampled_from([(), (255,), (7, 255)]))
def test_routing_matches_the_rules(stream: list[tuple[int, tuple[int, int], int, int]], cfg_sys: int,
                                   cfg_comp: int, commanders: tuple[int, ...]) -> None:
    lock, stats, _push = _lock(cfg_sys, cfg_comp, commanders)
    # the model: the lock is the first autopilot HEARTBEAT matching the non-zero ids, held for the run
    ap = (cfg_sys, cfg_comp) if cfg_sys and cfg_comp else None
    foreign: Counter[tuple[int, int]] = Counter()
    unlocked = 0
    seq_by_src: Counter[tuple[int, int]] = Counter()
    for mid, (sysid, comp), mav_type, autopilot in stream:
        seq = seq_by_src[(sysid, comp)] & 0xFF          # each source counts its own frames: no loss
        seq_by_src[(sysid, comp)] += 1
        got = lock.route(mid, SimpleNamespace(type=mav_type, autopilot=autopilot), sysid << 8 | comp, seq, 0)
        if (ap is None and mid == HB and mav_type != GCS and autopilot != INVALID
                and cfg_sys in (0, sysid) and cfg_comp in (0, comp)):
            ap = (sysid, comp)
        if (sysid, comp) == ap:
            want = 0
        elif mid == CMD and (sysid in commanders or (ap is not None and sysid == ap[0])):
            want = COMMAND
        else:
            want = DROP
            if ap is None and mid == ATT:
                unlocked += 1
            else:
                foreign[(sysid, comp)] += 1         # (a Counter keeps the order of first appearance)
        assert (0 if got >= 0 else got) == want      # (the loss figure: the next test)
    assert lock.locked == (ap is not None)
    if ap is not None:
        assert (lock.autopilot_system, lock.autopilot_component) == ap
    assert stats.unlocked == unlocked and stats.foreign == sum(foreign.values())
    assert stats.duplicates == 0 and stats.late == 0
    named = lock.foreign_sources()
    assert named == [(s, c, n) for (s, c), n in foreign.items()][:FOREIGN_SLOTS]


def test_sequence_loss_duplicates_and_a_late_frame_taking_its_loss_back() -> None:
    lock, stats, push = _lock(1, 1)
    src = 1 << 8 | 1
    seqs = [0, 1, 2, 5, 5, 3, 6, 255 & (6 + 200)]     # gap of 2 (3, 4), a duplicate, 3 arrives late
    got = [lock.route(ATT, None, src, s, k * MS) for k, s in enumerate(seqs[:-1])]
    assert got == [0, 0, 0, 2, DROP, DROP, 0]
    assert (stats.seq_lost, stats.duplicates, stats.late) == (1, 1, 1)    # 3 and 4 lost, 3 came back
    assert push.lost == -1                                                 # taken back in the window too
    # a source silent for longer than the resync time: the next frame is new whatever its number
    assert lock.route(ATT, None, src, seqs[-1], 1000 * MS) == 199


def test_a_repeated_command_is_dropped_and_a_full_tracker_stops_tracking() -> None:
    lock, stats, _push = _lock(1, 1, commanders=tuple(range(2, 20)))
    gcs = 255 << 8 | 190
    assert lock.route(CMD, None, gcs, 4, 0) == DROP and stats.foreign == 1     # 255 may not command
    cmd_src = 2 << 8 | 1
    assert lock.route(CMD, None, cmd_src, 4, 0) == COMMAND
    assert lock.route(CMD, None, cmd_src, 4, MS) == DROP                      # the same frame again
    assert lock.route(CMD, None, cmd_src, 5, 2 * MS) == COMMAND
    # slots for 8 sources; command senders past them are not tracked (every frame is new)
    for sysid in range(3, 12):
        lock.route(CMD, None, sysid << 8 | 1, 0, 0)
    assert lock.slot(11 << 8 | 1) == -1
    assert lock.route(CMD, None, 11 << 8 | 1, 0, MS) == COMMAND


def test_texts_say_what_the_link_waits_for_and_the_lock_is_noted_once() -> None:
    lock, _stats, _push = _lock(0, 0)
    assert lock.lock_text() == "no autopilot HEARTBEAT yet (imu.autopilot_system = 0: any autopilot)"
    assert lock.arm_block_text(NEVER_NS, 20 * MS, "") == lock.lock_text()
    assert lock.take_lock_note() == ""
    assert lock.route(HB, SimpleNamespace(type=GCS, autopilot=8), 255 << 8 | 190, 0, 0) == DROP
    assert lock.route(HB, SimpleNamespace(type=2, autopilot=12), 3 << 8 | 1, 0, 0) == 0
    note = lock.take_lock_note()
    assert note == "imu: locked on to autopilot 3/1 (locked on HEARTBEAT type 2, autopilot 12)"
    assert lock.take_lock_note() == ""
    assert lock.arm_block_text(NEVER_NS, 20 * MS, "x") == ("no attitude stream from autopilot 3/1 yet; "
                                                           "foreign 255/190: 1")
    assert lock.arm_block_text(25 * MS, 20 * MS, "limit") == ("attitude every 25.0 ms from autopilot 3/1, "
                                                              "limit; foreign 255/190: 1")
    assert lock.arm_block_text(20 * MS, 20 * MS, "limit") == ""
    for k in range(FOREIGN_SLOTS + 2):
        lock.count_foreign(100 << 8 | k)
    assert lock.foreign_text().endswith(", others: 3")    # 1 + 18 sources, the first 16 named
