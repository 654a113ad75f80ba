"""Hypothesis strategies drawn from the config schema itself (drivers/schema.py ``KeySpec``): for
every declared key, values inside its range, at and just beyond its bounds, extremes and wrong
types. A key added to the schema is mutated by the property tests without touching them."""

from __future__ import annotations

import math
from typing import Any

from hypothesis import strategies as st

from drivers.schema import KeySpec

WRONG_TYPES = st.sampled_from([True, "1", [1.0], {"a": 1}, None.__class__.__name__])
EXTREMES = st.sampled_from([0, -1, 1e308, -1e308, 1e-300, 2**63 - 1, -(2**63), 10**30])


def _number(k: KeySpec) -> st.SearchStrategy[Any]:
    assert k.lo is not None and k.hi is not None
    lo, hi = float(k.lo), float(k.hi)
    span = hi - lo
    inside = st.floats(lo, hi, exclude_min=k.lo_open, exclude_max=k.hi_open)
    edges = st.sampled_from([lo, hi, lo - span * 0.5 - 1.0, hi + span + 1.0, math.nextafter(lo, -math.inf),
                             math.nextafter(hi, math.inf)])
    return st.one_of(inside, inside, edges, EXTREMES, WRONG_TYPES)


def _integer(k: KeySpec) -> st.SearchStrategy[Any]:
    if k.choices is not None:
        return st.one_of(st.sampled_from(list(k.choices)), st.integers(-3, 3), WRONG_TYPES)
    assert k.lo is not None and k.hi is not None
    lo, hi = int(k.lo), int(k.hi)
    return st.one_of(st.integers(lo, hi), st.integers(lo, hi), st.sampled_from([lo - 1, hi + 1, hi * 10 + 1]),
                     EXTREMES, st.floats(lo, hi), WRONG_TYPES)


def _string(k: KeySpec) -> st.SearchStrategy[Any]:
    bad = st.sampled_from(["", "a\nb", "a,b", "a=b", "x" * 5000, "udp://x", "\x00"])
    if k.choices is not None:
        return st.one_of(st.sampled_from(list(k.choices)), st.sampled_from(list(k.choices)), bad, WRONG_TYPES)
    if k.pattern is not None:
        return st.one_of(st.from_regex(k.pattern, fullmatch=True), bad, st.text(max_size=12), WRONG_TYPES)
    return st.one_of(st.text(max_size=12), bad, WRONG_TYPES)


def value_for(k: KeySpec) -> st.SearchStrategy[Any]:
    """Values to put in key ``k`` (most inside its range, many outside)."""
    if k.kind == "number":
        return _number(k)
    if k.kind == "integer":
        return _integer(k)
    if k.kind == "boolean":
        return st.one_of(st.booleans(), st.sampled_from([0, 1, "true"]))
    if k.kind == "string":
        return _string(k)
    item = KeySpec(k.path, k.kind[:-1], k.doc, k.lo, k.hi, k.lo_open, k.hi_open, k.choices)
    n_min, n_max = k.min_items or 0, min(k.max_items or 8, 8)
    lists = st.lists(value_for(item), min_size=n_min, max_size=n_max)
    return st.one_of(lists, lists, st.lists(value_for(item), min_size=n_max + 1, max_size=n_max + 2),
                     st.lists(value_for(item), max_size=max(n_min - 1, 0)), WRONG_TYPES)


def concrete(path: str, index: int) -> tuple[Any, ...]:
    """``motor[].torque_limit_nm`` with index 3 -> ('motor', 3, 'torque_limit_nm')."""
    out: list[Any] = []
    for part in path.split("."):
        if part.endswith("[]"):
            out.extend([part[:-2], index])
        else:
            out.append(part)
    return tuple(out)


@st.composite
def edits(draw: Any, leaves: tuple[KeySpec, ...], n_items: int = 8) -> tuple[tuple[Any, ...], Any]:
    """(concrete key path, value) for one schema key."""
    k = draw(st.sampled_from(leaves))
    path = concrete(k.path, draw(st.integers(0, n_items - 1)))
    return path, draw(value_for(k))
