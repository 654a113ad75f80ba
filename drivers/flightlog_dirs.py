"""Flight directories: a fresh one per flight, the oldest deleted beyond ``log.keep_flights``."""

from __future__ import annotations

import shutil
from datetime import UTC, datetime
from pathlib import Path

from drivers.flightlog_format import FLIGHT_PREFIX, list_flights


def new_flight_dir(root: str | Path, now_utc: datetime | None = None) -> Path:
    """Create and return a fresh flight directory under ``root`` (names sort chronologically)."""
    stamp = (now_utc or datetime.now(UTC)).strftime("%Y%m%dT%H%M%S_%fZ")
    base = Path(root) / f"{FLIGHT_PREFIX}{stamp}"
    Path(root).mkdir(parents=True, exist_ok=True)
    path, n = base, 0
    while True:
        try:
            path.mkdir()
            return path
        except FileExistsError:
            n += 1
            path = base.with_name(f"{base.name}-{n}")


def rotate_flights(root: str | Path, keep: int, protect: Path | None = None) -> list[Path]:
    """Delete the oldest flight directories so at most ``keep`` remain; return what was deleted.

    Only directories named like a flight (``flight-YYYYmmddTHHMMSS_ffffffZ``) are touched;
    ``protect`` (the flight being recorded) is never deleted.
    """
    flights = [p for p in list_flights(root) if protect is None or p.resolve() != protect.resolve()]
    excess = len(flights) + (1 if protect is not None else 0) - keep
    deleted: list[Path] = []
    for p in flights[:max(excess, 0)]:
        shutil.rmtree(p, ignore_errors=True)
        deleted.append(p)
    return deleted
