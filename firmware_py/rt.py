"""Real-time hygiene for the loop thread: SCHED_FIFO, mlockall, CPU affinity, gc.freeze.

:func:`apply_realtime` (call it in the thread that will run the loop, after the helper
threads are started, so they keep the normal policy) tries, in order:

- ``sched_setscheduler(0, SCHED_FIFO, loop.sched_priority)`` — applies to the calling
  thread (Linux: pid 0 = this task); priority 0 in the config means "don't ask";
- ``mlockall(MCL_CURRENT | MCL_FUTURE)`` via ctypes — no page faults on the loop's memory;
- ``sched_setaffinity(0, loop.cpu_affinity)`` — pin the loop (``[]`` = leave as is).

Whatever is not permitted (no CAP_SYS_NICE / RLIMIT_RTPRIO, RLIMIT_MEMLOCK, a CPU that
does not exist) is reported in ONE warning (logging) and the loop carries on without it.
The returned :class:`RtReport` says what was applied; :meth:`RtReport.restore` undoes it
(used by benchmarks that run inside a longer-lived process).

:func:`freeze_gc` collects once and moves every start-up object into the permanent
generation (``gc.freeze()``), so a later collection has (almost) nothing to walk; the
firmware additionally disables the cyclic collector while ARMED/AIRBORNE
(``Firmware(manage_gc=True)``, reason in its docstring).
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

from firmware_py.config import LoopConfig

log = logging.getLogger("agro.rt")

MCL_CURRENT = 1
MCL_FUTURE = 2


@dataclass
class RtReport:
    """What :func:`apply_realtime` applied (and what it could not)."""

    sched_fifo_priority: int = 0                 # 0: not applied
    mlocked: bool = False
    affinity: tuple[int, ...] = ()               # () : not changed
    gc_frozen: int = 0                           # objects frozen by freeze_gc (0: not done)
    problems: list[str] = field(default_factory=list)
    _prev_policy: int = -1
    _prev_param: int = 0
    _prev_affinity: tuple[int, ...] = ()

    def summary(self) -> str:
        sched = f"SCHED_FIFO {self.sched_fifo_priority}" if self.sched_fifo_priority else "SCHED_OTHER"
        aff = ",".join(str(c) for c in self.affinity) if self.affinity else "unchanged"
        return (f"rt: {sched}, mlockall {'yes' if self.mlocked else 'no'}, cpu affinity {aff}, "
                f"gc frozen {self.gc_frozen} objects")

    def incomplete_text(self) -> str:
        """The one line that says what could not be applied ('' when everything was)."""
        if not self.problems:
            return ""
        return f"real-time setup incomplete, running without: {'; '.join(self.problems)}"

    def as_dict(self) -> dict[str, object]:
        return {"sched_fifo_priority": self.sched_fifo_priority, "mlockall": self.mlocked,
                "cpu_affinity": list(self.affinity), "gc_frozen": self.gc_frozen,
                "problems": list(self.problems)}

    def restore(self) -> None:
        """Back to the previous policy/affinity and unlock memory (never raises)."""
        if self.sched_fifo_priority and self._prev_policy >= 0:
            with contextlib.suppress(OSError):
                os.sched_setscheduler(0, self._prev_policy, os.sched_param(self._prev_param))
            self.sched_fifo_priority = 0
        if self.affinity and self._prev_affinity:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, self._prev_affinity)
            self.affinity = ()
        if self.mlocked:
            fn = _libc_fn("munlockall")
            if fn is not None:
                fn()
            self.mlocked = False


def _libc_fn(name: str) -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return getattr(libc, name)
    except (OSError, AttributeError):
        return None


def _mlockall() -> str:
    """'' on success, else why not."""
    fn = _libc_fn("mlockall")
    if fn is None:
        return "mlockall: not available on this platform"
    fn.argtypes = (ctypes.c_int,)
    fn.restype = ctypes.c_int
    if fn(MCL_CURRENT | MCL_FUTURE) != 0:
        err = ctypes.get_errno()
        return f"mlockall: {os.strerror(err)} (errno {err}; raise RLIMIT_MEMLOCK or grant CAP_IPC_LOCK)"
    return ""


def realtime_setup(sched_priority: int, cpu_affinity: Sequence[int] = (), *,
                   lock_memory: bool = True) -> RtReport:
    """SCHED_FIFO at ``sched_priority`` (0: not asked), mlockall, affinity (``()``: unchanged) for
    the calling thread; logs nothing: what failed is in :attr:`RtReport.problems` for the caller
    to say once (:meth:`RtReport.incomplete_text`). The simulated robot (``agro hil serve``, the
    real-time rig's plant and IMU processes) uses it with its own, lower priority."""
    rep = RtReport()
    if sched_priority > 0:
        try:
            rep._prev_policy = os.sched_getscheduler(0)
            rep._prev_param = os.sched_getparam(0).sched_priority
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(sched_priority))
            rep.sched_fifo_priority = sched_priority
        except (OSError, AttributeError) as exc:
            rep.problems.append(f"SCHED_FIFO {sched_priority}: {getattr(exc, 'strerror', None) or exc}")
    if lock_memory:
        why = _mlockall()
        if why:
            rep.problems.append(why)
        else:
            rep.mlocked = True
    if cpu_affinity:
        try:
            rep._prev_affinity = tuple(sorted(os.sched_getaffinity(0)))
            os.sched_setaffinity(0, cpu_affinity)
            rep.affinity = tuple(cpu_affinity)
        except (OSError, AttributeError, ValueError) as exc:
            err = getattr(exc, "strerror", None) or exc
            rep.problems.append(f"cpu affinity {list(cpu_affinity)}: {err}")
    return rep


def apply_realtime(loop: LoopConfig, *, lock_memory: bool = True) -> RtReport:
    """Apply SCHED_FIFO, mlockall and affinity to the calling thread; one warning for what fails."""
    rep = realtime_setup(loop.sched_priority, loop.cpu_affinity, lock_memory=lock_memory)
    if rep.problems:
        log.warning("%s", rep.incomplete_text())
    return rep


def freeze_gc(rep: RtReport | None = None) -> int:
    """gc.collect() then gc.freeze(): start-up objects are never scanned again. Returns the count."""
    gc.collect()
    gc.freeze()
    n = gc.get_freeze_count()
    if rep is not None:
        rep.gc_frozen = n
    return n
