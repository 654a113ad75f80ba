"""The example configs are overlays on config/agro.toml: each states only what differs.

``config/examples/*.toml`` carry ``base = "../agro.toml"`` (:mod:`firmware_py.config_overlay`)
instead of a full copy kept in step by a test: a gain changed in agro.toml reaches every
example. The tests check what makes an overlay honest: it names its base, every key it states
differs from the base's value (nothing restated), the mirror configs (vcan, bench-hil) change
only endpoints, the AK layouts only the steering layout, and the merge follows the documented
rules (tables by key, ``[[...]]`` items by name, values replaced) against a hand-written result.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from firmware_py.config import load_config, load_raw
from firmware_py.config_overlay import difference, merge
from firmware_py.errors import ConfigError
from tests.cli_run import agro

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = sorted((REPO / "config" / "examples").glob("*.toml"))
ROBOT = REPO / "config" / "agro.toml"


def _toml(path: Path) -> dict[str, Any]:
    return tomllib.loads(path.read_text(encoding="utf-8"))


def _leaves(doc: Any, prefix: str = "") -> dict[str, Any]:
    """Dotted leaf keys of an overlay ([[...]] items by name, their ``name`` left out)."""
    if isinstance(doc, dict):
        out: dict[str, Any] = {}
        for k, v in doc.items():
            out.update(_leaves(v, f"{prefix}.{k}" if prefix else k))
        return out
    if isinstance(doc, list) and doc and all(isinstance(x, dict) and "name" in x for x in doc):
        out = {}
        for x in doc:
            rest = {k: v for k, v in x.items() if k != "name"}
            out.update(_leaves(rest, f"{prefix}[{x['name']}]") or {f"{prefix}[{x['name']}]": "new item"})
        return out
    return {prefix: doc}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_every_example_is_an_overlay_on_the_shipped_config(path: Path) -> None:
    doc = _toml(path)
    assert doc.get("base") == "../agro.toml", f"{path.name}: expected base = \"../agro.toml\""
    assert len(path.read_text(encoding="utf-8").splitlines()) < 60     # not a copy (agro.toml: ~270)
    load_config(path)


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_an_example_states_only_what_differs(path: Path) -> None:
    """Every key the overlay states changes the base's value (or adds an item): nothing restated."""
    overlay = {k: v for k, v in _toml(path).items() if k != "base"}
    needed = difference(_toml(ROBOT), load_raw(path))
    assert _leaves(overlay) == _leaves(needed), f"{path.name} restates keys equal to agro.toml's"


# The only keys each example may change: its endpoints, or the AK steering layout.
ENDPOINTS = {"can.bus[can0].uri", "can.bus[can1].uri", "imu.url", "log.dir"}
AK_KEYS = ("protocol", "bus", "node_id", "mit_p_max_rad", "mit_v_max_rad_s", "mit_t_max_nm")
AK_LAYOUT = {"can.bus[can2]", "can.bus[can2].uri", "can.bus[can2].bitrate",
             *(f"motor[steer{i}].{k}" for i in range(1, 5) for k in AK_KEYS)}
ALLOWED = {"vcan.toml": ENDPOINTS, "bench-hil.toml": ENDPOINTS,
           "ak-steering.toml": AK_LAYOUT, "mixed-bus.toml": AK_LAYOUT,
           "heading-zero.toml": {"control.momentum.heading"}}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_an_example_changes_only_its_own_keys(path: Path) -> None:
    changed = set(_leaves(difference(_toml(ROBOT), load_raw(path))))
    assert changed <= ALLOWED[path.name], f"{path.name} changes {sorted(changed - ALLOWED[path.name])}"
    assert changed, f"{path.name} changes nothing"


def test_a_gain_changed_in_the_shipped_config_reaches_every_example(tmp_path: Path) -> None:
    """What the old full copies could not do: the base's value flows through."""
    (tmp_path / "examples").mkdir()
    text = ROBOT.read_text(encoding="utf-8").replace("k1 = 25.0", "k1 = 26.5", 1)
    (tmp_path / "agro.toml").write_text(text, encoding="utf-8")
    for p in EXAMPLES:
        (tmp_path / "examples" / p.name).write_text(p.read_text(encoding="utf-8"), encoding="utf-8")
        assert load_config(tmp_path / "examples" / p.name).control.sbs.k1 == 26.5


def test_merge_rules_against_a_hand_written_result() -> None:
    base = {"a": 1, "t": {"x": 1, "y": [1, 2]}, "m": [{"name": "p", "k": 1, "j": 2}, {"name": "q", "k": 3}]}
    over = {"t": {"y": [9]}, "m": [{"name": "q", "k": 4}, {"name": "r", "k": 5}], "b": "new"}
    want = {"a": 1, "t": {"x": 1, "y": [9]}, "b": "new",
            "m": [{"name": "p", "k": 1, "j": 2}, {"name": "q", "k": 4}, {"name": "r", "k": 5}]}
    assert merge(base, over) == want
    assert merge(base, difference(base, want)) == want
    assert base["m"][1]["k"] == 3            # inputs untouched


def test_merged_examples_equal_the_full_copies_they_replace() -> None:
    """ak-steering: steering joints on AK motors, hubs as on the robot (the layout itself)."""
    from drivers import mit
    from drivers.protocols import shared_bus_conflict

    cfg = load_config(REPO / "config" / "examples" / "ak-steering.toml")
    steer = [m for m in cfg.motors if m.role == "steer"]
    assert {m.protocol for m in steer} == {"mit"}
    assert [m.node_id for m in cfg.motors if m.role == "hub"] == [0, 1, 2, 3]
    assert all(m.node_id != mit.DEFAULT_MASTER_ID for m in steer)
    assert sorted({m.bus for m in steer}) == ["can1", "can2"]
    assert shared_bus_conflict(cfg.motors) == ""
    mixed = load_config(REPO / "config" / "examples" / "mixed-bus.toml")
    for bus in ("can1", "can2"):
        assert {m.protocol for m in mixed.motors if m.bus == bus} == {"odrive", "mit"}


@pytest.mark.parametrize("bad, match", [
    ('base = 3\n', r"base = 3: expected the path"),
    ('base = "nope.toml"\n', r"base = 'nope.toml': .* is not a file"),
    ('base = "self.toml"\n', r"overlays form a cycle"),
])
def test_a_bad_base_is_one_line_naming_the_file(tmp_path: Path, bad: str, match: str) -> None:
    p = tmp_path / "self.toml"
    p.write_text(bad, encoding="utf-8")
    with pytest.raises(ConfigError, match=match):
        load_config(p)
    rc, _out, err = agro("check-config", "--config", str(p))
    assert rc == 2 and len(err.strip().splitlines()) == 1 and str(p) in err


def test_check_config_show_merged_prints_the_merged_config() -> None:
    path = REPO / "config" / "examples" / "ak-steering.toml"
    rc, out, _err = agro("check-config", "--config", str(path), "--show-merged")
    assert rc == 0
    toml_part = out[:out.index("\n# check-config:")] if "\n# check-config:" in out else out
    shown = tomllib.loads(toml_part)
    assert "base" not in shown
    assert load_config(path).snapshot() == shown      # the whole merged config, defaults filled
    assert [m["protocol"] for m in shown["motor"]][4:] == ["mit"] * 4
    assert shown["control"]["sbs"] == _toml(ROBOT)["control"]["sbs"]   # from the base


def test_difference_is_the_inverse_of_merge_on_the_examples() -> None:
    robot = _toml(ROBOT)
    for p in EXAMPLES:
        merged = load_raw(p)
        assert merge(robot, difference(robot, merged)) == merged
        assert merged != copy.deepcopy(robot)
