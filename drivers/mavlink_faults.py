"""The MAVLink IMU link's fault window: sliding sums over the last frames, the fault reason and texts.

Over the last n = imu.seq_gap_window frames (one slot per frame, preallocated) :class:`FaultWindow`
keeps four sums: lost messages, bad CRCs (and malformed frames), invalid samples (NaN/inf or out of
the envelope) and signature failures. ``sum_k = Σ x_k[i]`` over the slots, updated on each
:meth:`~FaultWindow.push` by adding the new value and subtracting the one it overwrites (a late
frame pushes lost = −1: the loss it had been counted is taken back).

:meth:`~FaultWindow.fault_reason` names the first sum at its limit, in the order invalid, lost,
bad CRC, signature ('' while healthy; not latched: the loop's state machine latches). The last
rejected sample field is kept (:meth:`~FaultWindow.reject`, on the rejection path only);
:meth:`~FaultWindow.latch_detail` freezes the sums and the rejection when the loop latches a fault,
and :meth:`~FaultWindow.fault_detail` shows them (allocates: for logs and status lines only).
"""

from __future__ import annotations

import math

# fault_reason() strings (constants: the loop may call it every cycle)
FAULT_SEQ_GAP = "imu seq gap burst"
FAULT_BAD_CRC = "imu bad crc burst"
FAULT_INVALID = "imu invalid data"
FAULT_SIGNATURE = "imu signature failures"
FAULT_STALE = "imu stale"


class FaultWindow:
    """Sliding sums over the last ``n`` frames and their fault limits (see the module docstring)."""

    __slots__ = ("_snap", "_snap_field", "_snap_limit", "_snap_valid", "_snap_value", "bad_crc",
                 "bad_crc_fault", "i", "invalid", "invalid_fault", "lost", "n", "r_bad", "r_inv", "r_lost",
                 "r_sig", "rejected_field", "rejected_limit", "rejected_value", "seq_gap_fault", "sig",
                 "signature_fault")

    def __init__(self, n: int, seq_gap_fault: int, invalid_fault: int, bad_crc_fault: int,
                 signature_fault: int) -> None:
        self.n = n
        self.i = 0
        self.r_lost = [0] * n
        self.r_bad = [0] * n
        self.r_inv = [0] * n
        self.r_sig = [0] * n
        self.lost = self.bad_crc = self.invalid = self.sig = 0
        self.seq_gap_fault = seq_gap_fault
        self.invalid_fault = invalid_fault
        self.bad_crc_fault = bad_crc_fault
        self.signature_fault = signature_fault
        # the last rejected field, for fault_detail(): set on the rejection path only
        self.rejected_field = ""              # e.g. "ATTITUDE.rollspeed"; "" none yet
        self.rejected_value = 0.0
        self.rejected_limit = 0.0             # |value| limit; inf when the value was NaN/inf
        # the sums and rejection as they were when the loop latched a fault (latch_detail)
        self._snap = [0, 0, 0, 0]
        self._snap_field = ""
        self._snap_value = 0.0
        self._snap_limit = 0.0
        self._snap_valid = False

    def push(self, lost: int, bad_crc: int, invalid: int, sig: int) -> None:
        """One frame's counts into the next slot (the oldest slot's counts leave the sums)."""
        i = self.i
        self.lost += lost - self.r_lost[i]
        self.bad_crc += bad_crc - self.r_bad[i]
        self.invalid += invalid - self.r_inv[i]
        self.sig += sig - self.r_sig[i]
        self.r_lost[i] = lost
        self.r_bad[i] = bad_crc
        self.r_inv[i] = invalid
        self.r_sig[i] = sig
        i += 1
        self.i = 0 if i == self.n else i

    def reject(self, msg_name: str, names: tuple[str, ...], values: tuple[float, ...], limit: float) -> int:
        """Remember the first of ``values`` that is NaN/inf or over ``limit`` (rejection path only); −1."""
        for name, v in zip(names, values, strict=True):
            if v - v != 0.0 or abs(v) > limit:
                self.rejected_field = f"{msg_name}.{name}"
                self.rejected_value = v
                self.rejected_limit = limit
                break
        return -1

    def fault_reason(self) -> str:
        """'' while healthy, else the first burst over its limit within the last n frames."""
        if self.invalid >= self.invalid_fault:
            return FAULT_INVALID
        if self.lost >= self.seq_gap_fault:
            return FAULT_SEQ_GAP
        if self.bad_crc >= self.bad_crc_fault:
            return FAULT_BAD_CRC
        if self.sig >= self.signature_fault:
            return FAULT_SIGNATURE
        return ""

    def latch_detail(self) -> None:
        """Keep the sums and the last rejection as they are now. No allocation."""
        snap = self._snap
        snap[0] = self.lost
        snap[1] = self.bad_crc
        snap[2] = self.invalid
        snap[3] = self.sig
        self._snap_field = self.rejected_field
        self._snap_value = self.rejected_value
        self._snap_limit = self.rejected_limit
        self._snap_valid = True

    def fault_detail(self, latched: bool = True) -> str:
        """The sums and limits as they were at the last :meth:`latch_detail` (``latched``, when there
        was one), else now (allocates: for logs and status lines only)."""
        if latched and self._snap_valid:
            lost, bad, inv, sig = self._snap
            field, value, limit = self._snap_field, self._snap_value, self._snap_limit
        else:
            lost, bad, inv, sig = self.lost, self.bad_crc, self.invalid, self.sig
            field, value, limit = self.rejected_field, self.rejected_value, self.rejected_limit
        text = (f"last {self.n} frames: lost {lost} (limit {self.seq_gap_fault}), bad crc {bad} "
                f"(limit {self.bad_crc_fault}), invalid {inv} (limit {self.invalid_fault}), "
                f"bad signature {sig} (limit {self.signature_fault})")
        if field:
            why = "not finite" if limit == math.inf else f"limit ±{limit:g}"
            text += f"; last rejected: {field} = {value!r} ({why})"
        return text
