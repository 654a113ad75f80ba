"""Who a MAVLink IMU link listens to: the autopilot lock, per-source sequence numbers, foreign sources.

One autopilot. Its id is imu.autopilot_system / imu.autopilot_component; 0 = the first source whose
HEARTBEAT says it is an autopilot (type not MAV_TYPE_GCS, autopilot not MAV_AUTOPILOT_INVALID; a 0
component alone takes that system's first such component). The lock holds for the run.
:meth:`SourceLock.route` judges every used frame by its source ``src = sys << 8 | comp``:

* the autopilot's: its sequence number is tracked (:class:`~drivers.mavlink_seq.SeqTracker`, one slot
  per source): a duplicate or a late frame is dropped and counted, a forward jump is loss (``seq_lost``)
  and a late frame takes its loss back (stats and fault window); → frames lost before it (≥ 0);
* a COMMAND_LONG from the autopilot's system or one of imu.command_systems, not a repeat: COMMAND;
* anything else is dropped: counted in ``unlocked`` (a sensor frame before the lock) or as foreign,
  per source (the first ``FOREIGN_SLOTS`` distinct ones named, more summed).

Limit: a gap of a multiple of 256 frames looks like no gap (the staleness check catches such a
dropout).

All tables are preallocated (65536 sources); routing allocates nothing. The texts allocate: for
status and exit lines only.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from drivers.mavlink_seq import DUPLICATE, LATE, SeqTracker
from drivers.mavlink_stats import MavlinkImuStats
from drivers.timebase import NEVER_THRESHOLD_NS

MSG_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
MSG_COMMAND_LONG = mavlink2.MAVLINK_MSG_ID_COMMAND_LONG
SEQ_RESYNC_NS = 20_000_000      # a source silent this long resynchronises its sequence number
SEQ_SLOTS = 8                   # tracked sources: the autopilot + command senders
FOREIGN_SLOTS = 16              # distinct foreign sources named in stats (more are summed)
DROP = -1                       # route(): not used (foreign, before the lock, repeated, late)
COMMAND = -2                    # route(): a COMMAND_LONG from a system allowed to command us


class SourceLock:
    """The autopilot lock and the per-source bookkeeping (see the module docstring).

    ``push`` is the fault window's (:meth:`drivers.mavlink_faults.FaultWindow.push`): a late frame
    takes its loss back there."""

    def __init__(self, autopilot_system: int, autopilot_component: int, command_systems: Sequence[int],
                 stats: MavlinkImuStats, push: Callable[[int, int, int, int], None]) -> None:
        self.cfg_autopilot_system = autopilot_system
        self.cfg_autopilot_component = autopilot_component
        # the autopilot: configured, or locked on at its first HEARTBEAT (0 = not yet)
        self.autopilot_system = autopilot_system
        self.autopilot_component = autopilot_component
        self.locked = autopilot_system != 0 and autopilot_component != 0
        self.ap_src = (autopilot_system << 8 | autopilot_component) if self.locked else -1
        self.lock_type = -1                   # HEARTBEAT type / autopilot of the lock (−1: configured)
        self.lock_autopilot = -1
        self.lock_noted = self.locked         # False until the status thread has reported the lock
        self._stats = stats
        self._push = push
        self._command_systems = [False] * 256
        for sysid in command_systems:
            self._command_systems[sysid] = True
        # sequence tracking: slot per (sys << 8 | comp) of the sources we use (−1: none yet)
        self._seq = SeqTracker(SEQ_SLOTS, SEQ_RESYNC_NS)
        self._seq_slot = [-1] * 65536
        self._seq_used = 0
        # foreign sources: count per (sys << 8 | comp), the first FOREIGN_SLOTS distinct ones named
        self._foreign_count = [0] * 65536
        self._foreign_src = [-1] * FOREIGN_SLOTS
        self._foreign_n = 0

    def route(self, mid: int, msg: Any, src: int, seq: int, now_ns: int) -> int:
        """Frames lost before this frame (≥ 0: the autopilot's, use it), COMMAND or DROP. ``msg`` is
        read only for a HEARTBEAT (``type``, ``autopilot``) before the lock."""
        if src != self.ap_src:
            if mid == MSG_HEARTBEAT and not self.locked and self.try_lock(msg.type, msg.autopilot, src):
                pass                    # now the autopilot: its HEARTBEAT goes on below
            elif mid == MSG_COMMAND_LONG and (self._command_systems[src >> 8]
                                              or (self.locked and src >> 8 == self.autopilot_system)):
                slot = self.slot(src)
                if slot >= 0 and self._seq.classify(slot, seq, now_ns) < 0:
                    return DROP         # a repeated / reordered command: never twice
                return COMMAND
            else:
                if not self.locked and mid != MSG_HEARTBEAT and mid != MSG_COMMAND_LONG:
                    self._stats.unlocked += 1
                else:
                    self.count_foreign(src)
                return DROP
        # from the autopilot: sequence tracking (duplicates and late frames are dropped)
        slot = self._seq_slot[src]
        if slot < 0:
            slot = self.slot(src)
        lost = self._seq.classify(slot, seq, now_ns)
        st = self._stats
        if lost >= 0:
            st.seq_lost += lost
            return lost
        if lost == DUPLICATE:
            st.duplicates += 1
        else:
            st.late += 1
            if lost == LATE:            # counted lost when the sequence jumped over it: taken back
                st.seq_lost -= 1
                self._push(-1, 0, 0, 0)
        return DROP

    def try_lock(self, mav_type: int, autopilot: int, src: int) -> bool:
        """Lock on to ``src`` if its HEARTBEAT (``mav_type``, ``autopilot``) is an autopilot's and
        matches the configured non-zero ids."""
        if mav_type == mavlink2.MAV_TYPE_GCS or autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
            return False
        sysid, comp = src >> 8, src & 0xFF
        if self.cfg_autopilot_system not in (0, sysid) or self.cfg_autopilot_component not in (0, comp):
            return False
        self.autopilot_system = sysid
        self.autopilot_component = comp
        self.ap_src = src
        self.lock_type = mav_type
        self.lock_autopilot = autopilot
        self.locked = True
        return True

    def slot(self, src: int) -> int:
        """The sequence-tracker slot of a used source (−1 when all are taken: then no tracking)."""
        slot = self._seq_slot[src]
        if slot < 0 and self._seq_used < SEQ_SLOTS:
            slot = self._seq_used
            self._seq_used += 1
            self._seq_slot[src] = slot
        return slot

    def count_foreign(self, src: int) -> None:
        self._stats.foreign += 1
        c = self._foreign_count
        if c[src] == 0 and self._foreign_n < FOREIGN_SLOTS:
            self._foreign_src[self._foreign_n] = src
            self._foreign_n += 1
        c[src] += 1

    def foreign_sources(self) -> list[tuple[int, int, int]]:
        """(system, component, frames) of every foreign source named so far (allocates: off the loop)."""
        return [(src >> 8, src & 0xFF, self._foreign_count[src])
                for src in self._foreign_src[:self._foreign_n]]

    def foreign_text(self) -> str:
        """'foreign 2/1: 120, 255/190: 3' or '' (allocates: for status and exit lines)."""
        fs = self.foreign_sources()
        if not fs:
            return ""
        text = "foreign " + ", ".join(f"{s}/{c}: {n}" for s, c, n in fs)
        rest = self._stats.foreign - sum(n for _s, _c, n in fs)
        return text + (f", others: {rest}" if rest else "")

    def lock_text(self) -> str:
        """What the link is waiting for or locked on to (allocates: for status lines)."""
        if not self.locked:
            want = ("any autopilot" if self.cfg_autopilot_system == 0
                    else f"autopilot system {self.cfg_autopilot_system}")
            return f"no autopilot HEARTBEAT yet (imu.autopilot_system = {self.cfg_autopilot_system}: {want})"
        text = f"autopilot {self.autopilot_system}/{self.autopilot_component}"
        if self.lock_type >= 0:
            text += f" (locked on HEARTBEAT type {self.lock_type}, autopilot {self.lock_autopilot})"
        return text

    def arm_block_text(self, attitude_interval_ns: int, max_age_ns: int, limit_text: str) -> str:
        """Why the link is not ready to arm with the autopilot's attitude every
        ``attitude_interval_ns`` (NEVER_NS: none yet) against imu.max_age_ms (``max_age_ns``; ``limit_text``
        says it and the request state); '' when it is ready. Allocates: for status lines."""
        if not self.locked:
            return self.lock_text()
        ap = f"autopilot {self.autopilot_system}/{self.autopilot_component}"
        if attitude_interval_ns >= NEVER_THRESHOLD_NS:
            text = f"no attitude stream from {ap} yet"
        elif attitude_interval_ns > max_age_ns:
            text = f"attitude every {attitude_interval_ns / 1e6:.1f} ms from {ap}, {limit_text}"
        else:
            return ""
        foreign = self.foreign_text()
        return f"{text}; {foreign}" if foreign else text

    def take_lock_note(self) -> str:
        """Once, after a HEARTBEAT lock: the line to log; else ''. For the status thread."""
        if self.lock_noted or not self.locked:
            return ""
        self.lock_noted = True
        return f"imu: locked on to {self.lock_text()}"
