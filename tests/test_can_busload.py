"""Bus load: closed-form frame bits checked against a bit-level frame builder; `agro check-config`."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import busload
from firmware_py.cli import main
from firmware_py.config import DEFAULT_CONFIG_PATH, load_config, parse_config


# ----------------------------------------------- an independent frame model ---
def _crc15(bits: list[int]) -> list[int]:
    """CAN CRC-15 (x^15 + x^14 + x^10 + x^8 + x^7 + x^4 + x^3 + 1), ISO 11898-1 shift register."""
    crc = 0
    for b in bits:
        nxt = b ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return [(crc >> (14 - i)) & 1 for i in range(15)]


def _std_frame_wire_bits(arb_id: int, data: bytes) -> tuple[int, int]:
    """(bits on the wire incl. 3-bit IFS, stuff bits) of a real standard data frame."""
    bits = [0]                                                # SOF
    bits += [(arb_id >> (10 - i)) & 1 for i in range(11)]    # identifier
    bits += [0, 0, 0]                                         # RTR, IDE, r0
    bits += [(len(data) >> (3 - i)) & 1 for i in range(4)]   # DLC
    for byte in data:
        bits += [(byte >> (7 - i)) & 1 for i in range(8)]
    bits += _crc15(bits)
    stuffed, run, last = 0, 0, -1
    for b in bits:                                           # after 5 equal bits, one complement bit
        if b == last:
            run += 1
        else:
            last, run = b, 1
        if run == 5:
            stuffed += 1
            last, run = 1 - b, 1                              # the stuff bit starts a new run
    return len(bits) + stuffed + 1 + 2 + 7 + 3, stuffed       # CRC delim, ACK, EOF, IFS


def test_closed_form_frame_bits() -> None:
    # Davis et al. 2007: 8-byte frame 135 bits (11-bit id) / 160 bits (29-bit id) worst case
    assert busload.frame_bits_worst(8) == 135
    assert busload.frame_bits_worst(8, extended=True) == 160
    assert busload.frame_bits_unstuffed(8) == 111
    assert [busload.frame_bits_worst(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    with pytest.raises(ValueError, match="dlc must be in \\[0, 8\\], found 9"):
        busload.frame_bits_worst(9)


@settings(max_examples=300, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(min_size=0, max_size=8))
def test_real_frames_never_exceed_the_closed_form(arb_id: int, data: bytes) -> None:
    wire, stuffed = _std_frame_wire_bits(arb_id, data)
    assert wire - stuffed == busload.frame_bits_unstuffed(len(data))
    assert wire <= busload.frame_bits_worst(len(data))


def test_adversarial_payload_comes_close_to_the_bound() -> None:
    # long runs of equal bits maximise stuffing; the bound is within a few bits of reality
    worst = max(_std_frame_wire_bits(i, bytes([b]) * 8)[0] for i in (0, 0x7FF, 0x0E, 0x02E)
                for b in (0x00, 0xFF, 0x0F, 0xF0, 0x78, 0x87, 0x3C, 0xC3, 0xE1, 0x1E))
    assert busload.frame_bits_worst(8) - 10 <= worst <= busload.frame_bits_worst(8)


# ------------------------------------------------------------- bus loads ---
def test_default_config_loads() -> None:
    cfg = load_config()
    loads = {b.bus: b for b in busload.can_loads(cfg)}
    # 4 ODrives per bus: Set_Input_Torque at 1 kHz + heartbeat + encoder at 100 Hz, 135 bit each
    want_bits = 4 * (1000 + 100 + 100) * 135
    for name in ("can0", "can1"):
        assert loads[name].bits_per_s == want_bits
        assert loads[name].load_pct == pytest.approx(100 * want_bits / 1_000_000)   # 64.8 %
    assert busload.check(cfg) == []


def _variant(tmp_path: Path, *subs: tuple[str, str]) -> Path:
    text = DEFAULT_CONFIG_PATH.read_text()
    for old, new in subs:
        assert old in text, old
        text = text.replace(old, new)
    p = tmp_path / "variant.toml"
    p.write_text(text)
    return p


def test_check_config_ok_on_default(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check-config"]) == 0
    out = capsys.readouterr().out
    assert "CAN can0" in out and "64.8 %" in out and "MAVLink" in out


def test_all_eight_motors_on_one_bus_is_rejected(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg_path = _variant(tmp_path, ('bus = "can1"', 'bus = "can0"'))
    assert main(["check-config", "--config", str(cfg_path), "--json"]) == 2
    captured = capsys.readouterr()
    rep = json.loads(captured.out)
    assert rep["ok"] is False
    can0 = next(b for b in rep["can"] if b["bus"] == "can0")
    assert can0["load_pct"] == pytest.approx(100 * 8 * 1200 * 135 / 1e6)            # 129.6 %
    err_lines = captured.err.strip().splitlines()
    assert len(err_lines) == 1
    assert "CAN bus 'can0'" in err_lines[0] and "129.6 %" in err_lines[0]
    assert "can.load_ceiling_pct = 70 %" in err_lines[0]


def test_ceiling_is_configurable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg_path = _variant(tmp_path, ("load_ceiling_pct = 70.0", "load_ceiling_pct = 60.0"))
    assert main(["check-config", "--config", str(cfg_path)]) == 2
    err = capsys.readouterr().err
    assert "CAN bus 'can0'" in err and "64.8 %" in err and "60 %" in err


def test_mavlink_wire_sizes_match_pymavlink_and_design() -> None:
    from pymavlink.dialects.v20 import common as m2
    assert busload.mavlink_wire_bytes("ATTITUDE") == 40             # docs/design.md §10
    assert busload.mavlink_wire_bytes("ATTITUDE_QUATERNION") == 60
    assert busload.mavlink_wire_bytes("HIGHRES_IMU") == 75          # 74 when the trailing id byte is 0
    typical = m2.MAVLink_highres_imu_message(1, *([0.5] * 13), 0xFFFF, 0)
    assert len(typical.pack(m2.MAVLink(None, srcSystem=1, srcComponent=1))) == 74
    assert busload.mavlink_wire_bytes("ATTITUDE", signed=True) == 53


def test_uart_link_at_1khz_is_rejected_usb_and_udp_are_not(tmp_path: Path) -> None:
    raw = 'url = "udpin:127.0.0.1:14550"'
    uart = load_config(_variant(tmp_path, (raw, 'url = "/dev/ttyUSB0,921600"')))
    link = busload.mavlink_load(uart.imu)
    assert link.kind == "serial"
    assert link.load_pct == pytest.approx(100 * (40 + 75) * 1000 * 10 / 921600)     # 124.8 %
    errs = busload.check(uart)
    assert len(errs) == 1 and errs[0].startswith("MAVLink serial link '/dev/ttyUSB0,921600': load 124.8 %")
    usb = load_config(_variant(tmp_path, (raw, 'url = "/dev/ttyACM0,921600"')))
    assert busload.mavlink_load(usb.imu).load_pct is None
    assert busload.check(usb) == []
    udp = busload.mavlink_load(load_config().imu)
    assert (udp.kind, udp.bytes_per_s, udp.load_pct) == ("udp", 115_000.0, None)


def test_other_checks(tmp_path: Path) -> None:
    from firmware_py.config import load_raw
    raw = load_raw()
    raw["motor"][0]["protocol"] = "mit"
    raw["motor"][1]["torque_limit_nm"] = 20.0
    errs = busload.check(parse_config(raw))
    assert "motor 'hub1': torque_limit_nm / gear_ratio = 22.735 exceeds mit_t_max_nm = 18" in errs
    assert any(e.startswith("motor 'hub2': torque_limit_nm = 20 is below robot.hub_torque_limit_nm = 22.735")
               for e in errs)
    # a MIT motor doubles its frames (reply to every command)
    loads = {b.bus: b for b in busload.can_loads(parse_config(raw))}
    assert loads["can0"].bits_per_s == (3 * 1200 + 2000) * 135


def _with_uris(uri0: str, uri1: str) -> list[str]:
    from firmware_py.config import load_raw
    raw = load_raw()
    raw["can"]["bus"][0]["uri"] = uri0
    raw["can"]["bus"][1]["uri"] = uri1
    return busload.check(parse_config(raw))


def test_udp_multicast_buses_need_their_own_ports() -> None:
    assert _with_uris("udp_multicast:239.74.163.2:43114", "udp_multicast:239.74.163.3:43115") == []
    # the old HIL layout: two groups, one (default) port -> each bus would see the other's frames
    errs = _with_uris("udp_multicast:239.74.163.2", "udp_multicast:239.74.163.3")
    assert len(errs) == 1
    assert errs[0].startswith("can.bus 'can1' (udp_multicast:239.74.163.3): udp_multicast port 43113 is "
                              "also used by bus 'can0'")
    assert len(_with_uris("udp_multicast:239.74.163.2:43114", "udp_multicast:[ff15::1]:43114")) == 1
    assert _with_uris("udp_multicast:239.74.163.2:43114", "virtual:agro") == []


def test_bad_bus_uri_is_reported_naming_bus_and_value() -> None:
    errs = _with_uris("pcan:PCAN_USBBUS1", "udp_multicast:239.74.163.3:99999")
    assert errs == [
        "can.bus 'can0': CAN bus uri 'pcan:PCAN_USBBUS1': unknown interface 'pcan' "
        "(supported: socketcan, virtual, udp_multicast)",
        "can.bus 'can1': CAN bus uri 'udp_multicast:239.74.163.3:99999': port must be in [1, 65535], "
        "found 99999",
    ]
