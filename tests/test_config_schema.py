"""The one config schema (drivers/schema.py on the firmware_py.config dataclasses): every key is
bounded, and the values found to break later stages are refused with one line naming file, key and value."""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path
from typing import Any

import pytest

from drivers.schema import KeySpec, keys, leaf_keys
from firmware_py.config import Config, config_to_toml, load_config, load_raw, parse_config
from firmware_py.errors import ConfigError
from tests.cli_run import agro

REPO = Path(__file__).resolve().parent.parent
BASE = load_raw(REPO / "config" / "agro.toml")
LEAVES = leaf_keys(Config)


def write(tmp: Path, doc: dict[str, Any], name: str = "agro.toml") -> Path:
    p = tmp / name
    p.write_text(config_to_toml(doc), encoding="utf-8")
    return p


def set_key(doc: dict[str, Any], path: str, value: Any) -> None:
    """``path`` like ``motor[].torque_limit_nm`` (first table of an array) or ``control.pd.kp``."""
    parts = path.replace("[]", ".0").split(".")
    node: Any = doc
    for p in parts[:-1]:
        node = node[int(p)] if p.isdigit() else node.setdefault(p, {})
    node[parts[-1]] = value


def refused(doc: dict[str, Any], key: str, value_text: str) -> str:
    with pytest.raises(ConfigError) as ei:
        parse_config(doc, "x.toml")
    msg = str(ei.value)
    assert msg.startswith("x.toml: ") and key in msg and value_text in msg and "\n" not in msg, msg
    return msg


# ------------------------------------------------------------ the schema ---
def test_every_key_is_typed_and_bounded_once() -> None:
    assert len(LEAVES) > 100
    for k in LEAVES:
        assert k.doc, f"{k.path}: no documentation"
        if k.kind in ("number", "integer", "numbers", "integers"):
            assert k.choices is not None or (k.lo is not None and k.hi is not None
                                             and math.isfinite(k.lo) and math.isfinite(k.hi)), k.path
        if k.kind in ("numbers", "integers"):
            assert k.max_items is not None and k.max_items <= 1024, k.path
        if k.kind == "string":
            assert k.choices is not None or k.pattern is not None or (k.max_length or 10**9) <= 4096, k.path
    for k in keys(Config):
        if k.kind == "tables":
            assert k.max_items is not None and k.max_items <= 64, k.path


def _out_of_range(k: KeySpec) -> Any:
    assert k.hi is not None
    return k.hi * 10 + 1 if k.kind.startswith("number") else int(k.hi) * 10 + 1


@pytest.mark.parametrize("spec", [k for k in LEAVES if k.kind in ("number", "integer") and k.choices is None],
                         ids=lambda k: k.path)
def test_above_every_upper_bound_is_refused(spec: KeySpec) -> None:
    doc = copy.deepcopy(BASE)
    value = _out_of_range(spec)
    set_key(doc, spec.path, value)
    refused(doc, spec.path.replace("[]", "[0]"), repr(value))


# ---------------------------------------------------------------- findings ---
@pytest.mark.parametrize("key, value", [
    ("loop.telemetry_ring", 10**6), ("loop.telemetry_ring", 2**40), ("imu.seq_gap_window", 10**8),
])
def test_preallocated_sizes_are_bounded(tmp_path: Path, key: str, value: int) -> None:
    doc = copy.deepcopy(BASE)
    set_key(doc, key, value)
    p = write(tmp_path, doc)
    t0 = time.monotonic()
    rc, _, err = agro("check-config", "--config", str(p))
    assert time.monotonic() - t0 < 20.0        # was 55 s and 904 MB for the ring at 1e6
    assert rc == 2 and str(p) in err and key in err and str(value) in err and "Traceback" not in err


HUGE_KEYS = [k for k in LEAVES
             if k.kind == "number" and (k.path.endswith(("_ms", "_s")) or "noise" in k.path)]


@pytest.mark.parametrize("spec", HUGE_KEYS, ids=lambda k: k.path)
def test_1e308_in_time_and_noise_keys_is_refused(spec: KeySpec) -> None:
    doc = copy.deepcopy(BASE)
    set_key(doc, spec.path, 1e308)
    refused(doc, spec.path.replace("[]", "[0]"), "1e+308")


def test_time_and_noise_keys_are_there() -> None:
    paths = {k.path for k in HUGE_KEYS}
    assert {"control.estimator.latency_ms", "imu.max_age_ms", "state_machine.airborne_timeout_s",
            "control.estimator.attitude_noise_deg", "can.heartbeat_timeout_ms"} <= paths


def test_toml_nested_5000_deep_is_one_line(tmp_path: Path) -> None:
    p = tmp_path / "deep.toml"
    p.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n", encoding="utf-8")
    rc, _, err = agro("check-config", "--config", str(p))
    assert rc == 2 and str(p) in err and "nested too deeply" in err and "Traceback" not in err


@pytest.mark.parametrize("key, value, shown", [
    ("loop.cpu_affinity", [2**63 - 1], "loop.cpu_affinity[0]"),
    ("loop.cpu_affinity", list(range(2000)), "loop.cpu_affinity"),
    ("motor[].mit_p_max_rad", 1e308, "motor[0].mit_p_max_rad"),
    ("motor[].mit_v_max_rad_s", 1e308, "motor[0].mit_v_max_rad_s"),
])
def test_values_that_broke_later_stages_are_refused(key: str, value: Any, shown: str) -> None:
    doc = copy.deepcopy(BASE)
    set_key(doc, key, value)
    refused(doc, shown, "found")


@pytest.mark.parametrize("edit, key", [
    (lambda d: d["imu"].update(seq_gap_fault=200, seq_gap_window=100), "imu.seq_gap_fault"),
    (lambda d: d["imu"].update(max_age_ms=65536), "imu.max_age_ms"),
    (lambda d: d["robot"].update(wheel_speed_limit_rad_s=1e-300), "robot.wheel_speed_limit_rad_s"),
    (lambda d: d["control"]["sbs"].update(k1=1e-300), "control.sbs.k1"),
    (lambda d: d["control"]["bs"].update(k2=1e-300), "control.bs.k2"),
    (lambda d: d["control"]["pd"].update(kp=1e-300), "control.pd.kp"),
    (lambda d: d["robot"].update(steer_deg=[45.0, 45.0], min_allocation_conditioning=0.0), "robot.steer_deg"),
])
def test_values_that_switch_a_protection_off_are_refused(edit: Any, key: str) -> None:
    doc = copy.deepcopy(BASE)
    edit(doc)
    refused(doc, key, "found")


@pytest.mark.parametrize("where", ["motor", "bus"])
@pytest.mark.parametrize("name", ["hub\n1", "hub,1", "hub=1", "", "a" * 33, "hub 1"])
def test_names_that_break_status_lines_and_flags_are_refused(where: str, name: str) -> None:
    doc = copy.deepcopy(BASE)
    if where == "motor":
        doc["motor"][0]["name"] = name
        key = "motor[0].name"
    else:
        old = doc["can"]["bus"][0]["name"]
        doc["can"]["bus"][0]["name"] = name
        for m in doc["motor"]:
            if m["bus"] == old:
                m["bus"] = name
        key = "can.bus[0].name"
    refused(doc, key, repr(name))


def _all_on_can0(d: dict[str, Any]) -> None:
    for i, m in enumerate(d["motor"]):
        m.update(bus="can0", node_id=i)


def _hub_limit_below_robot(d: dict[str, Any]) -> None:
    d["motor"][0]["torque_limit_nm"] = 10.0


def _two_buses_one_wire(d: dict[str, Any]) -> None:
    d["can"]["bus"][1]["uri"] = d["can"]["bus"][0]["uri"]
    for i, m in enumerate(d["motor"]):
        m["node_id"] = i


@pytest.mark.parametrize("edit, needle", [
    (_all_on_can0, "can.load_ceiling_pct"),
    (_hub_limit_below_robot, "robot.hub_torque_limit_nm"),
    (_two_buses_one_wire, "share socketcan:can0"),
])
def test_run_refuses_what_check_config_refuses_with_the_same_line(tmp_path: Path, edit: Any,
                                                                  needle: str) -> None:
    doc = copy.deepcopy(BASE)
    edit(doc)
    p = write(tmp_path, doc)
    load_config(p)                            # each key is fine: the refusal is beyond the schema
    rc_c, out_c, err_c = agro("check-config", "--config", str(p))
    rc_r, out_r, err_r = agro("run", "--config", str(p), "--no-rt", "--no-log", "--duration", "0.1")
    assert rc_c == 2 and rc_r == 2 and "REJECTED" in out_c and out_r == ""
    assert needle in err_c
    assert err_c.removeprefix("agro check-config: ") == err_r.removeprefix("agro run: ")
    assert len(err_r.strip().splitlines()) == 1 and str(p) in err_r


def test_two_buses_on_one_wire_share_node_ids(tmp_path: Path) -> None:
    doc = copy.deepcopy(BASE)
    doc["can"]["bus"][1]["uri"] = doc["can"]["bus"][0]["uri"]    # steer1 (node 4) vs ... make a clash:
    doc["motor"][4]["node_id"] = doc["motor"][0]["node_id"]
    refused(doc, "node_id 0", "the same wire socketcan:can0")


def test_a_flight_recorded_with_a_huge_ring_reruns_in_bounded_time(tmp_path: Path, cfg: Config) -> None:
    """meta.json alone made ``agro replay --rerun`` run past 60 s at 1.4 GB."""
    from tests.test_replay_rerun import fly

    flight = fly(tmp_path, cfg, "paper", "bs")
    meta = json.loads((flight / "meta.json").read_text(encoding="utf-8"))
    meta["config"]["loop"]["telemetry_ring"] = 10**6
    (flight / "meta.json").write_text(json.dumps(meta), encoding="utf-8")
    t0 = time.monotonic()
    rc, _, err = agro("replay", str(flight), "--rerun")
    assert time.monotonic() - t0 < 30.0
    assert rc == 2 and "loop.telemetry_ring" in err and "1000000" in err and "Traceback" not in err, err


def test_docs_config_md_is_the_schema() -> None:
    from firmware_py.config_doc import DOC_PATH, reference_markdown, with_reference

    doc = DOC_PATH.read_text(encoding="utf-8")
    assert with_reference(doc) == doc, "docs/config.md: run python -m firmware_py.config_doc --write"
    table = reference_markdown()
    for k in LEAVES:                       # an independent look: every key and its range is there
        assert f"| `{k.path}` | {k.expected().replace('|', chr(92) + '|')} |" in table, k.path
