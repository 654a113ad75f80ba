"""Bad configs: one line naming file and key, non-zero exit, never a traceback; and check-config
says OK exactly when ``agro run`` would build everything from the file."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from drivers.schema import leaf_keys
from firmware_py.commands.check_config import build_errors
from firmware_py.config import Config, config_to_toml, load_config, load_raw, parse_config
from firmware_py.control import make_law
from firmware_py.errors import ConfigError
from firmware_py.validate import refusals
from tests.cli_run import agro
from tests.schema_strategies import edits as schema_edits

REPO = Path(__file__).resolve().parent.parent
SHIPPED = sorted((REPO / "config").glob("*.toml")) + sorted((REPO / "config" / "examples").glob("*.toml"))


def write(tmp: Path, doc: dict[str, Any], name: str = "agro.toml") -> Path:
    p = tmp / name
    p.write_text(config_to_toml(doc), encoding="utf-8")
    return p


# ------------------------------------------------------- check-config == run ---
@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_and_example_config_builds_as_run_does(path: Path) -> None:
    cfg = load_config(path)
    assert build_errors(cfg) == []
    rc, out, err = agro("check-config", "--config", str(path))
    assert rc == 0, err
    assert ": OK" in out


@pytest.mark.parametrize("mutate, needle", [
    (lambda d: d["control"].update(law="mintime", arithmetic="fixed"), "mintime"),
    (lambda d: (d["control"].update(law="bs", arithmetic="fixed"), d["control"]["bs"].update(k2=5000.0)),
     "fixed-point law bs"),
    (lambda d: (d["control"].update(law="pd", arithmetic="fixed"), d["control"]["pd"].update(kp=1e6)),
     "fixed-point law pd"),
    (lambda d: (d["control"].update(law="abs", arithmetic="fixed"), d["control"]["abs"].update(k2=1e5)),
     "fixed-point law abs"),
])
def test_check_config_refuses_what_run_refuses(tmp_path: Path, raw_cfg: dict[str, Any], mutate: Any,
                                               needle: str) -> None:
    mutate(raw_cfg)
    p = write(tmp_path, raw_cfg)
    cfg = load_config(p)
    with pytest.raises(ConfigError):            # what agro run / sim / hil do first
        make_law(cfg.control.law, cfg)
    rc, out, err = agro("check-config", "--config", str(p))
    assert rc == 2
    assert "REJECTED" in out
    assert needle in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


# ------------------------------------------------------------ refusals ---
@pytest.mark.parametrize("mutate, key, value", [
    (lambda d: d["motor"][1].update(name=d["motor"][0]["name"]), "motor[1].name", "hub1"),
    (lambda d: d["control"].update(rate_hz=1), "control.rate_hz", "1"),
    (lambda d: d["control"].update(rate_hz=50.0), "control.rate_hz", "50.0"),
    (lambda d: d["control"].update(rate_hz=20000.0), "control.rate_hz", "20000.0"),
    (lambda d: d["robot"].update(hub_torque_limit_nm=2e4), "robot.hub_torque_limit_nm", "20000.0"),
    (lambda d: d["robot"].update(body_torque_limit_nm=1e5), "robot.body_torque_limit_nm", "100000.0"),
    (lambda d: d["motor"][0].update(torque_limit_nm=1e5), "motor[0].torque_limit_nm", "100000.0"),
    (lambda d: d["robot"].update(J_B_kgm2=[0.662, 1e-6, 1.448]), "robot.J_B_kgm2[1]", "1e-06"),
    (lambda d: d["robot"].update(J_W_kgm2=[0.006, 5e3, 0.006]), "robot.J_W_kgm2[1]", "5000.0"),
    (lambda d: d["control"]["abs"].update(gamma=0.0), "control.abs.gamma", "0.0"),
    (lambda d: d["control"]["abs"].update(sigma=1e7), "control.abs.sigma", "10000000.0"),
    (lambda d: d["control"]["bs"].update(gamma=2e6), "control.bs.gamma", "2000000.0"),
    (lambda d: d["control"].setdefault("mintime", {}).update(sigma=1e9), "control.mintime.sigma", "1e"),
    (lambda d: d["motor"][0].update(torque_constant_nm_per_a=1e-9), "motor[0].torque_constant_nm_per_a",
     "1e-09"),
    (lambda d: d["motor"][5].update(gear_ratio=4.8e-47), "motor[5].gear_ratio", "4.8e-47"),
    (lambda d: d["motor"][0].update(gear_ratio=1e4), "motor[0].gear_ratio", "10000.0"),
    (lambda d: d["imu"].update(url="udp://127.0.0.1:14550"), "imu.url", "udp://127.0.0.1:14550"),
    (lambda d: d["imu"].update(url="serial:ttyUSB0"), "imu.url", "serial:ttyUSB0"),
    (lambda d: d["imu"].update(url="udpin:127.0.0.1"), "imu.url", "udpin:127.0.0.1"),
    (lambda d: d["imu"].update(url="/dev/ttyUSB0,fast"), "imu.url", "/dev/ttyUSB0,fast"),
])
def test_refused_with_key_and_value(tmp_path: Path, raw_cfg: dict[str, Any], mutate: Any, key: str,
                                    value: str) -> None:
    mutate(raw_cfg)
    p = write(tmp_path, raw_cfg)
    rc, out, err = agro("check-config", "--config", str(p))
    assert rc == 2 and "REJECTED" not in err and out == ""
    line = err.strip()
    assert len(line.splitlines()) == 1 and "Traceback" not in line
    assert str(p) in line and key in line and value in line, line


@pytest.mark.parametrize("url", ["udpin:127.0.0.1:14550", "udpout:10.0.0.2:14550", "tcp:127.0.0.1:5760",
                                 "/dev/ttyUSB0", "/dev/ttyUSB0,921600", "/dev/ttyACM0", "COM3"])
def test_pymavlink_urls_are_accepted(raw_cfg: dict[str, Any], url: str) -> None:
    raw_cfg["imu"]["url"] = url
    assert parse_config(raw_cfg).imu.url == url


def test_non_utf8_file_names_file_line_and_byte(tmp_path: Path) -> None:
    text = (REPO / "config" / "agro.toml").read_bytes()
    lines = text.split(b"\n")
    lines[4] = lines[4] + b"  # caf\xe9"
    p = tmp_path / "latin1.toml"
    p.write_bytes(b"\n".join(lines))
    rc, _, err = agro("check-config", "--config", str(p))
    assert rc == 2
    assert str(p) in err and "line 5" in err and "0xe9" in err and "Traceback" not in err


def test_duplicate_key_is_named(tmp_path: Path) -> None:
    text = (REPO / "config" / "agro.toml").read_text(encoding="utf-8")
    text = text.replace("[control]\n", "[control]\nrate_hz = 500.0\n", 1)
    p = tmp_path / "dup.toml"
    p.write_text(text, encoding="utf-8")
    rc, _, err = agro("check-config", "--config", str(p))
    assert rc == 2
    assert "control.rate_hz" in err and "duplicate" in err and str(p) in err


# ------------------------------------------------- hypothesis: mutated configs ---
BASE = load_raw(REPO / "config" / "agro.toml")
# the keys and their values come from the schema itself (tests/schema_strategies.py)
LEAVES = leaf_keys(Config)


def _apply(doc: dict[str, Any], edits: list[tuple[tuple[Any, ...], Any]]) -> dict[str, Any] | None:
    doc = copy.deepcopy(doc)
    for path, value in edits:
        node: Any = doc
        for k in path[:-1]:
            if isinstance(k, int):
                if not isinstance(node, list) or k >= len(node):
                    return None
                node = node[k]
            else:
                if not isinstance(node, dict):
                    return None
                node = node.setdefault(k, {})
        if not isinstance(node, dict):
            return None
        node[path[-1]] = value
    return doc


def _write_toml(p: Path, doc: dict[str, Any]) -> bool:
    try:
        p.write_text(config_to_toml(doc), encoding="utf-8")
    except Exception:
        return False                             # not writable as TOML (e.g. None): not a config file
    return True


@pytest.mark.slow    # 60 mutated configs, each through check-config (a process): make test-slow / CI
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(schema_edits(LEAVES), min_size=1, max_size=3))
# a gear this small passed check-config, then agro run's build overflowed float32 (motor-side limit)
@example(edits=[(("motor", 5, "gear_ratio"), 4.803543498145612e-47)])
@example(edits=[(("loop", "telemetry_ring"), 10**6)])
@example(edits=[(("motor", 0, "mit_p_max_rad"), 1e308)])
@example(edits=[(("loop", "cpu_affinity"), [2**63 - 1])])
def test_mutated_configs_never_trace_back_and_ok_means_run_builds(tmp_path: Path,
                                                                  edits: list[tuple[Any, Any]]) -> None:
    doc = _apply(BASE, edits)
    p = tmp_path / "mut.toml"
    if doc is None or not _write_toml(p, doc):
        return
    rc, out, err = agro("check-config", "--config", str(p))
    assert "Traceback" not in err
    assert out or rc == 2
    assert rc in (0, 2)
    if rc == 0:                                  # OK: agro run builds law, drivers, limits, ...
        cfg = load_config(p)
        assert refusals(cfg) == []
        assert math.isfinite(cfg.control.period_s)
    else:
        assert err.startswith("agro check-config: error: ") and len(err.strip().splitlines()) == 1


# ---------------------------------------------- check-config and run agree ---
# agro run opens what it is given: virtual buses and a loopback IMU port, so a config check-config
# accepts really starts; the keys naming what is opened are left alone
RUNNABLE = _apply(BASE, [(("can", "bus", i, "uri"), f"virtual:agree{i}") for i in range(2)]
                  + [(("imu", "url"), "udpin:127.0.0.1:0")])
RUN_LEAVES = tuple(k for k in LEAVES if k.path not in ("can.bus[].uri", "imu.url", "log.dir"))


@pytest.mark.slow    # 20 configs, each through check-config and agro run (two processes): make test-slow / CI
@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(schema_edits(RUN_LEAVES), min_size=1, max_size=2))
@example(edits=[(("motor", i, "bus"), "can0") for i in range(8)]
         + [(("motor", i, "node_id"), i) for i in range(8)])          # 8 motors on can0: 129.6 %
@example(edits=[(("motor", 0, "torque_limit_nm"), 10.0)])            # below robot.hub_torque_limit_nm
def test_check_config_and_run_agree(tmp_path: Path, edits: list[tuple[Any, Any]]) -> None:
    assert RUNNABLE is not None
    doc = _apply(RUNNABLE, edits)
    p = tmp_path / "agree.toml"
    if doc is None or not _write_toml(p, doc):
        return
    rc_c, _, err_c = agro("check-config", "--config", str(p))
    rc_r, _, err_r = agro("run", "--config", str(p), "--no-rt", "--no-log", "--duration", "0.05")
    assert "Traceback" not in err_c + err_r
    if rc_c == 2:                               # refused: run refuses it too, with the same line
        assert rc_r == 2, err_c
        assert err_c.removeprefix("agro check-config: ") == err_r.removeprefix("agro run: ")
    else:                                       # accepted: run starts (0, or 3 with no drives answering)
        assert rc_c == 0 and rc_r in (0, 3), err_r


def test_rate_the_bus_cannot_carry_is_rejected_by_check_config(tmp_path: Path,
                                                              raw_cfg: dict[str, Any]) -> None:
    raw_cfg["control"]["rate_hz"] = 9000.0          # inside the range, but 8 motors' frames at 9 kHz
    p = write(tmp_path, raw_cfg)
    rc, out, err = agro("check-config", "--config", str(p))
    assert rc == 2 and "REJECTED" in out
    assert "can.load_ceiling_pct" in err and "Traceback" not in err
