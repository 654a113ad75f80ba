"""Config <-> dict <-> TOML (firmware_py/config.py): each direction and the round trip
Config -> dict -> TOML text -> Config, over configs generated from the shipped one."""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.schema import NAME_PATTERN
from firmware_py.config import (
    ARITHMETICS,
    LAW_NAMES,
    PROTOCOLS,
    STEERING_CHOICES,
    STEERING_MODES,
    Config,
    config_snapshot,
    config_to_toml,
    load_config,
    load_raw,
    parse_config,
)
from firmware_py.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent
SHIPPED = [REPO / "config" / "agro.toml", *sorted((REPO / "config" / "examples").glob("*.toml"))]
BASE = load_raw(REPO / "config" / "agro.toml")
CHOICES: dict[str, tuple[str, ...]] = {"law": LAW_NAMES, "arithmetic": ARITHMETICS, "protocol": PROTOCOLS,
                                       "mode": STEERING_MODES, "choose": STEERING_CHOICES}
OPTIONAL_TABLES = [("loop",), ("state_machine",), ("log",), ("control", "mintime"), ("control", "steering")]

Path_ = tuple[str | int, ...]


def _leaves(node: Any, path: Path_ = ()) -> list[Path_]:
    """Paths of every value that is not a table or an array of tables."""
    if isinstance(node, dict):
        return [p for k, v in node.items() for p in _leaves(v, (*path, k))]
    if isinstance(node, list) and node and all(isinstance(x, dict) for x in node):
        return [p for i, v in enumerate(node) for p in _leaves(v, (*path, i))]
    return [path]


def _get(doc: Any, path: Path_) -> Any:
    for k in path:
        doc = doc[k]
    return doc


def _set(doc: Any, path: Path_, value: Any) -> None:
    _get(doc, path[:-1])[path[-1]] = value


# names as the schema allows them (no comma, '=', whitespace: they would break the status line,
# --skip-nodes and --bus-map)
NAMES = st.from_regex(NAME_PATTERN, fullmatch=True)


def _parses(raw: dict[str, Any]) -> bool:
    try:
        parse_config(raw)
    except ConfigError:
        return False
    return True


def _new_number(draw: Callable[..., Any], value: float) -> float:
    return float(draw(st.one_of(
        st.floats(0.25, 4.0).map(lambda f: value * f),
        st.floats(-1e4, 1e4, allow_nan=False),
        st.floats(allow_nan=False, allow_infinity=False))))


def _new_value(draw: Callable[..., Any], path: Path_, value: Any) -> Any:
    key = next((k for k in reversed(path) if isinstance(k, str)), "")
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return draw(st.one_of(st.integers(-3, 3).map(lambda d: value + d), st.integers(0, 10_000_000)))
    if isinstance(value, float):
        return _new_number(draw, value)
    if isinstance(value, str):
        return draw(st.sampled_from(CHOICES[key]) if key in CHOICES else st.text(max_size=12))
    if isinstance(value, list) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        return draw(st.lists(st.integers(0, 7), max_size=4))       # cpu_affinity: another count
    if isinstance(value, list):
        return [_new_number(draw, float(v)) for v in value]
    return value


@st.composite
def valid_configs(draw: Callable[..., Any]) -> dict[str, Any]:
    """The shipped TOML document with its counts, names and numbers changed, still valid."""
    raw = copy.deepcopy(BASE)
    # Counts and names: 1..3 buses, the eight motors spread over them in any order, new names.
    n_bus = draw(st.integers(1, 3))
    bus_names = draw(st.lists(NAMES, min_size=n_bus, max_size=n_bus, unique=True))
    raw["can"]["bus"] = [{"name": name, "uri": f"virtual:{name}", "bitrate": 1_000_000} for name in bus_names]
    motors = draw(st.permutations(raw["motor"]))
    names = draw(st.lists(NAMES, min_size=len(motors), max_size=len(motors),
                          unique=True))
    node_ids = draw(st.lists(st.integers(0, 63), min_size=len(motors), max_size=len(motors), unique=True))
    for m, name, node in zip(motors, names, node_ids, strict=True):
        m.update(name=name, node_id=node, bus=draw(st.sampled_from(bus_names)))
    raw["motor"] = list(motors)
    for path in OPTIONAL_TABLES:
        if draw(st.booleans()):
            del _get(raw, path[:-1])[path[-1]]
    assert _parses(raw)
    # Values: each leaf is changed or not; a change the validation refuses is undone.
    for path in _leaves(raw):
        if draw(st.integers(0, 3)) != 0:
            continue
        old = copy.deepcopy(_get(raw, path))
        _set(raw, path, _new_value(draw, path, old))
        if not _parses(raw):
            _set(raw, path, old)
    return raw


def _contains(big: Any, small: Any) -> bool:
    """Every key of ``small`` is in ``big`` with an equal value (ints equal to floats count)."""
    if isinstance(small, dict):
        return isinstance(big, dict) and all(k in big and _contains(big[k], v) for k, v in small.items())
    if isinstance(small, list):
        return (isinstance(big, list) and len(big) == len(small)
                and all(_contains(b, s) for b, s in zip(big, small, strict=True)))
    return bool(big == small)


def _round_trip(cfg: Config) -> tuple[dict[str, Any], str, Config]:
    snap = config_snapshot(cfg)
    assert snap is not None
    text = config_to_toml(snap)
    return snap, text, parse_config(tomllib.loads(text), source="<round trip>")


@settings(max_examples=25, deadline=None)
@given(valid_configs())
def test_config_dict_toml_config_round_trip(raw: dict[str, Any]) -> None:
    cfg = parse_config(raw)
    snap, text, back = _round_trip(cfg)
    assert back == cfg
    assert tomllib.loads(text) == snap
    # The snapshot holds what the document said (plus the defaults of what it left out).
    assert _contains(snap, raw)


def test_generated_configs_do_differ_from_the_shipped_one() -> None:
    """The generator really changes names, counts and numbers (not only the shipped config)."""
    shipped = parse_config(BASE)
    seen: list[Config] = []

    @settings(max_examples=8, deadline=None, database=None, derandomize=True)
    @given(valid_configs())
    def collect(raw: dict[str, Any]) -> None:
        seen.append(parse_config(raw))

    collect()
    assert any(c != shipped for c in seen)
    assert len({len(c.can.buses) for c in seen}) > 1
    assert any(c.control.bs.k2 != shipped.control.bs.k2 for c in seen)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_configs_round_trip_through_a_file(path: Path, tmp_path: Path) -> None:
    cfg = load_config(path)
    snap, text, back = _round_trip(cfg)
    out = tmp_path / "exported.toml"
    out.write_text(text, encoding="utf-8")
    assert load_config(out) == cfg == back
    assert cfg.snapshot() == snap


# ------------------------------------------------------------ the writer ---
_KEYS = st.text(max_size=8)
_SCALARS = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1),
                     st.floats(allow_nan=False, allow_infinity=False), st.text(max_size=12))
_VALUES = st.recursive(_SCALARS, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                         st.dictionaries(_KEYS, inner, max_size=4)),
                       max_leaves=15)


@settings(max_examples=60, deadline=None)
@given(st.dictionaries(_KEYS, _VALUES, max_size=6))
def test_any_toml_shaped_dict_reads_back_equal(doc: dict[str, Any]) -> None:
    """Quoted keys, control characters, characters outside the BMP, nested and mixed arrays."""
    assert tomllib.loads(config_to_toml(doc)) == doc


def test_writer_layout_and_exact_floats() -> None:
    doc = {"a": 1, "t": {"x": 0.1 + 0.2, "sub": {"s": "q\"\\\x7f😀"}}, "arr": [{"n": 1}, {"n": 2}],
           "mixed": [1, {"k": True}], "odd key": -0.0, "e": 5e-324}
    text = config_to_toml(doc)
    assert text.splitlines()[:4] == ['a = 1', 'mixed = [1, {k = true}]', '"odd key" = -0.0', 'e = 5e-324']
    assert "[t]\nx = 0.30000000000000004\n\n[t.sub]" in text and text.count("[[arr]]") == 2
    back = tomllib.loads(text)
    assert back == doc and math.copysign(1.0, back["odd key"]) == -1.0


@pytest.mark.parametrize("value", [math.nan, math.inf, None, "\ud800", (1, 2)])
def test_values_toml_cannot_hold_are_refused(value: Any) -> None:
    with pytest.raises(ValueError, match="cannot write"):
        config_to_toml({"k": value})
