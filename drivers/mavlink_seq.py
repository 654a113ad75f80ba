"""MAVLink sequence-number bookkeeping per source: duplicates and reordering are not loss.

A MAVLink frame carries an 8-bit sequence number per sending (system, component). Over UDP a
datagram may arrive twice or out of order, so ``lost = (seq − last − 1) mod 256`` is wrong: one
duplicate would count as 255 lost frames. :class:`SeqTracker` extends each source's 8-bit
sequence to an unbounded index and keeps, per slot, which index last used each of the 256
sequence numbers. With ``head`` the highest index seen and d = ((seq − head + 128) mod 256) − 128
(so −128 ≤ d ≤ 127):

* d > 0: a forward jump; the d − 1 indices skipped over are counted lost (for now), head += d;
* d = 0, or d < 0 and that index was already delivered: a duplicate (dropped);
* d < 0 and that index was not delivered: late (dropped); if it lies after the source's first
  frame it had been counted lost, so the loss is taken back (−1).

Hence the running loss is exactly the number of indices between the first and the highest
delivered that never arrived. Wrap 255 → 0 is d = +1 (no loss). A source silent for
``resync_ns`` or longer resynchronises: its next frame is a forward jump whatever d says (after a
pause a long dropout may have wrapped more than half the sequence space; such a frame can only be
new). Within that time a forward jump of 128 frames or more looks like a late frame — the
staleness check catches a stream that stops.

All state is preallocated: ``slots`` sources, 256 indices each; :meth:`classify` allocates no
container (the loop calls it for every frame).
"""

from __future__ import annotations

SEQ_SPACE = 256
HALF = 128
DUPLICATE = -1000      # classify(): a repeat of a delivered frame
LATE = -1001           # classify(): an older frame, not yet delivered (its loss is taken back)
LATE_UNCOUNTED = -1002  # classify(): older than the source's first frame (its loss was never counted)


class SeqTracker:
    """Per-slot sequence tracking (see the module docstring). Slot numbers are the caller's."""

    __slots__ = ("_first", "_got", "_head", "_rx_ns", "resync_ns", "slots")

    def __init__(self, slots: int, resync_ns: int) -> None:
        self.slots = slots
        self.resync_ns = resync_ns
        self._head = [-1] * slots          # highest index (−1: nothing yet)
        self._first = [0] * slots
        self._rx_ns = [0] * slots
        self._got = [-1] * (slots * SEQ_SPACE)   # per slot and sequence number: last delivered index

    def reset(self, slot: int) -> None:
        self._head[slot] = -1
        base = slot * SEQ_SPACE
        got = self._got
        for i in range(base, base + SEQ_SPACE):
            got[i] = -1

    def classify(self, slot: int, seq: int, now_ns: int) -> int:
        """Frames lost (≥ 0: the frame is new, accept it) or DUPLICATE / LATE / LATE_UNCOUNTED."""
        head = self._head[slot]
        got = self._got
        base = slot * SEQ_SPACE
        if head < 0:
            self._head[slot] = seq
            self._first[slot] = seq
            self._rx_ns[slot] = now_ns
            got[base + seq] = seq
            return 0
        if now_ns - self._rx_ns[slot] >= self.resync_ns:
            d = (seq - head) & 0xFF
            if d == 0:
                d = SEQ_SPACE
        else:
            d = ((seq - head + HALF) & 0xFF) - HALF
        if d > 0:
            idx = head + d
            self._head[slot] = idx
            self._rx_ns[slot] = now_ns
            got[base + seq] = idx
            return d - 1
        idx = head + d
        if got[base + seq] == idx:
            return DUPLICATE
        got[base + seq] = idx
        return LATE if idx > self._first[slot] else LATE_UNCOUNTED
