"""One baud from one place. A serial URL's ``,BAUD`` is the rate the port opens at, so it
is the baud the link-load check uses; ``imu.serial_baud`` given too and different is refused; and
``agro run`` refuses the link load check-config refuses, with the same line."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from drivers import busload
from drivers.mavlink_url import url_baud
from firmware_py.config import parse_config
from firmware_py.errors import ConfigError
from tests.cli_run import agro
from tests.test_config_refusals import write


def _fast_serial(raw: dict[str, Any], url: str) -> dict[str, Any]:
    raw["imu"].update(url=url, attitude_rate_hz=1000.0, accel_rate_hz=1000.0)
    return raw


def _expected_pct(raw_imu: dict[str, Any], baud: int) -> float:
    """Independent of drivers.busload: MAVLink2 wire bytes of ATTITUDE and HIGHRES_IMU (pymavlink's
    payload sizes + 12 bytes of header/CRC), 10 bits per byte on a UART."""
    from pymavlink.dialects.v20 import common as mavlink2

    att = mavlink2.MAVLink_attitude_message.unpacker.size + 12
    imu = mavlink2.MAVLink_highres_imu_message.unpacker.size + 12
    bits_s = 10 * (raw_imu["attitude_rate_hz"] * att + raw_imu["accel_rate_hz"] * imu)
    return 100.0 * bits_s / baud


def test_url_baud() -> None:
    assert url_baud("/dev/ttyUSB0,57600") == 57600
    assert url_baud("serial:/dev/ttyS1,115200") == 115200
    assert url_baud("COM3,9600") == 9600
    assert url_baud("/dev/ttyUSB0") is None
    assert url_baud("udpin:0.0.0.0:14550") is None


def test_the_urls_baud_is_the_one_the_load_is_computed_at(raw_cfg: dict[str, Any]) -> None:
    raw = _fast_serial(raw_cfg, "/dev/ttyUSB0,57600")
    raw["imu"].update(attitude_rate_hz=50.0, accel_rate_hz=50.0)
    del raw["imu"]["serial_baud"]
    cfg = parse_config(raw)
    assert cfg.imu.serial_baud == 57600
    link = busload.mavlink_load(cfg.imu)
    assert link.baud == 57600
    assert link.load_pct == pytest.approx(_expected_pct(raw["imu"], 57600))
    # the same streams on a URL without a baud: imu.serial_baud (default 921600) is the one
    raw["imu"]["url"] = "/dev/ttyUSB0"
    assert busload.mavlink_load(parse_config(raw).imu).load_pct == pytest.approx(_expected_pct(raw["imu"],
                                                                                               921600))


def test_both_bauds_given_and_different_is_refused(raw_cfg: dict[str, Any]) -> None:
    raw = _fast_serial(raw_cfg, "/dev/ttyUSB0,57600")
    raw["imu"]["serial_baud"] = 921600
    with pytest.raises(ConfigError) as ei:
        parse_config(raw)
    assert str(ei.value).endswith("imu.serial_baud: expected 57600, the baud in imu.url = "
                                  "'/dev/ttyUSB0,57600' (give the baud once: the URL's is the one the port "
                                  "opens at), found 921600")
    raw["imu"]["serial_baud"] = 57600                     # both given and equal: fine
    assert parse_config(raw).imu.serial_baud == 57600


def test_run_refuses_the_link_load_check_config_refuses_with_the_same_line(tmp_path: Path,
                                                                            raw_cfg: dict[str, Any]) -> None:
    raw = _fast_serial(raw_cfg, "/dev/ttyUSB0,921600")
    path = write(tmp_path, raw)
    pct = _expected_pct(raw["imu"], 921600)
    assert pct == pytest.approx(124.8, abs=0.05)          # the figure
    line = (f"MAVLink serial link '/dev/ttyUSB0,921600': load {pct:.1f} % of 921600 baud "
            f"({pct / 100 * 921600 / 10:.0f} B/s) exceeds can.load_ceiling_pct = "
            f"{raw['can']['load_ceiling_pct']:g} %")
    rc, _out, err = agro("check-config", "--config", str(path))
    assert rc == 2 and err.strip() == f"agro check-config: error: {path}: {line}"   # the file named
    rc, out, err = agro("run", "--config", str(path), "--no-rt", "--no-log", "--duration", "0.1")
    assert rc == 2 and err.strip() == f"agro run: error: {path}: {line}", err
    assert out == ""                                      # refused before anything was opened or started
