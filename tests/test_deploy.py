"""config/deploy/: the systemd units parse, the CAN bring-up script is valid and follows the config,
the systemd-networkd files carry the configured bitrates, the udev rule is well formed."""

from __future__ import annotations

import configparser
import copy
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from firmware_py.config import Config

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "config" / "deploy"
SCRIPT = DEPLOY / "agro-can-up.sh"
UNITS = ("agro.service", "agro-can.service")


def _verify(paths: list[Path]) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["systemd-analyze", "verify", "--man=no", *map(str, paths)], capture_output=True,
                          text=True, timeout=60)


def _installed_copies(tmp_path: Path) -> list[Path]:
    """The units with /opt/agro pointed at this checkout, so verify can check the executables exist."""
    out = []
    for name in UNITS:
        p = tmp_path / name
        p.write_text((DEPLOY / name).read_text().replace("/opt/agro", str(REPO)))
        out.append(p)
    return out


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed here")
def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    if not (REPO / ".venv" / "bin" / "agro").exists():
        pytest.skip("needs the .venv/bin/agro the unit's ExecStart points at")
    paths = _installed_copies(tmp_path)
    r = _verify(paths)
    ours = [line for line in (r.stdout + r.stderr).splitlines() if any(str(p) in line for p in paths)]
    assert r.returncode == 0 and ours == [], r.stdout + r.stderr
    # ... and the check would notice a broken unit (unknown key, missing executable)
    bad = tmp_path / "agro.service"
    bad.write_text(bad.read_text().replace("LimitRTPRIO=90", "LimitRTPRIOO=90")
                   .replace(f"{REPO}/.venv/bin/agro run", f"{REPO}/.venv/bin/no-such-agro run"))
    r = _verify([bad])
    out = r.stdout + r.stderr
    assert "LimitRTPRIOO" in out and "no-such-agro" in out


def _unit(name: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string((DEPLOY / name).read_text())
    return cp


def test_service_has_realtime_limits_restart_user_and_check_config() -> None:
    u = _unit("agro.service")
    s = u["Service"]
    assert s["User"] == "agro" and s["Group"] == "agro"
    assert int(s["LimitRTPRIO"]) >= 80                       # config loop.sched_priority default 80
    assert s["LimitMEMLOCK"] == "infinity"
    assert {"CAP_SYS_NICE", "CAP_IPC_LOCK"} <= set(s["AmbientCapabilities"].split())
    assert s["Restart"] == "on-failure"
    assert "agro check-config --config /etc/agro/agro.toml" in s["ExecStartPre"]
    assert s["ExecStart"].endswith("agro run --config /etc/agro/agro.toml")
    assert u["Install"]["WantedBy"] == "multi-user.target"


def test_bringup_script_is_valid_shell() -> None:
    r = subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert SCRIPT.stat().st_mode & 0o111, "agro-can-up.sh must be executable"


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed here")
def test_bringup_script_passes_shellcheck() -> None:
    r = subprocess.run(["shellcheck", str(SCRIPT)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout


def _toml_dump_buses(raw: dict[str, Any], path: Path) -> None:
    """Write just enough TOML for the script: the [[can.bus]] tables."""
    lines = []
    for b in raw["can"]["bus"]:
        lines += ["[[can.bus]]", f'name = "{b["name"]}"', f'uri = "{b["uri"]}"',
                  f"bitrate = {b['bitrate']!r}", ""]
    path.write_text("\n".join(lines))


def _dry_run(config: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["bash", str(SCRIPT), "--dry-run", str(config)], capture_output=True, text=True,
                          timeout=60, env={"PATH": "/usr/bin:/bin", "AGRO_PYTHON": sys.executable})


def test_bringup_script_uses_the_configured_bitrates(tmp_path: Path, raw_cfg: dict[str, Any]) -> None:
    r = _dry_run(REPO / "config" / "agro.toml")
    assert r.returncode == 0, r.stderr
    want = [f"ip link set {b['uri'].split(':')[1]} type can bitrate {b['bitrate']} restart-ms 100"
            for b in raw_cfg["can"]["bus"] if b["uri"].startswith("socketcan:")]
    assert [line for line in r.stdout.splitlines() if "type can" in line] == want
    raw = copy.deepcopy(raw_cfg)
    raw["can"]["bus"][0]["bitrate"] = 500000
    raw["can"]["bus"][1]["uri"] = "virtual:agro"             # not a SocketCAN bus: left alone
    cfg_p = tmp_path / "robot.toml"
    _toml_dump_buses(raw, cfg_p)
    r = _dry_run(cfg_p)
    assert r.returncode == 0, r.stderr
    assert r.stdout.splitlines() == ["ip link set can0 down",
                                     "ip link set can0 type can bitrate 500000 restart-ms 100",
                                     "ip link set can0 txqueuelen 1000", "ip link set can0 up"]


def test_bringup_script_rejects_a_bad_bitrate_naming_the_key(tmp_path: Path, raw_cfg: dict[str, Any]) -> None:
    raw = copy.deepcopy(raw_cfg)
    raw["can"]["bus"][1]["bitrate"] = 5
    cfg_p = tmp_path / "robot.toml"
    _toml_dump_buses(raw, cfg_p)
    r = _dry_run(cfg_p)
    assert r.returncode != 0 and "can.bus[1].bitrate" in r.stderr and "5" in r.stderr
    assert "ip link" not in r.stdout
    r = _dry_run(tmp_path / "missing.toml")
    assert r.returncode != 0 and "cannot read config" in r.stderr


def test_networkd_files_match_the_config(cfg: Config) -> None:
    socketcan = {b.uri.split(":", 1)[1]: b.bitrate for b in cfg.can.buses if b.uri.startswith("socketcan:")}
    assert socketcan, "the default config drives SocketCAN buses"
    seen = {}
    for p in sorted(DEPLOY.glob("*.network")):
        cp = configparser.ConfigParser(interpolation=None)
        cp.optionxform = str  # type: ignore[assignment,method-assign]
        cp.read_string(p.read_text())
        seen[cp["Match"]["Name"]] = int(cp["CAN"]["BitRate"])
        assert cp["CAN"]["RestartSec"].endswith("ms")
    assert seen == socketcan


def test_udev_rule_is_well_formed() -> None:
    token = re.compile(r'^\s*[A-Z_]+(\{[^}]+\})?\s*(==|!=|\+=|=|:=)\s*"[^"]*"\s*$')
    rules = [line for line in (DEPLOY / "99-agro-mavlink.rules").read_text().splitlines()
             if line.strip() and not line.lstrip().startswith("#")]
    assert rules
    for line in rules:
        parts = line.split(",")
        assert all(token.match(p) for p in parts), line
    assert any('SYMLINK+="agro-imu"' in line and 'GROUP="dialout"' in line for line in rules)


def test_operations_doc_documents_deployment() -> None:
    text = (REPO / "docs" / "operations.md").read_text()
    section = text.split("Deploying to the robot", 1)[1].split("\n## ", 1)[0]
    for needle in ("agro check-config", "systemctl enable", "journalctl", "agro-can-up.sh",
                   "99-agro-mavlink.rules", "agro replay"):
        assert needle in section, needle

