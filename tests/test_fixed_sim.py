"""Closed loop: the fixed-point laws fly the paper's throws like the float laws (settle within 1 ms)."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from firmware_py import fixedpoint as fp
from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.control.fixed import FixedAttitudeLaw
from hil.metrics import settle_ms
from hil.runners.offline import simulate
from tests.conftest import REPO

# The docs/design.md §13 bands plus wider ones: PD and PD+FL under the paper's disturbance keep a ~6° steady
# error, so only the wide bands give them a settle time to compare.
BANDS_DEG = ("20", "10", "8", "5", "2", "1", "0.5")


@pytest.mark.parametrize("disturbance", ["none", "paper"])
@pytest.mark.parametrize("name", ["pd", "fl", "bs", "abs"])
def test_settle_times_match_float(cfg: Config, name: str, disturbance: str) -> None:
    fcfg = dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, arithmetic="fixed"))
    law = make_law(name, fcfg)
    assert isinstance(law, FixedAttitudeLaw)
    res_float = simulate(cfg, name, disturbance=disturbance)
    fp.SATURATION.reset()
    res_fixed = simulate(fcfg, name, law=law, disturbance=disturbance)
    assert fp.SATURATION.count == 0  # the paper's throw stays inside the envelope
    s_float = settle_ms(res_float.t_s, res_float.err_deg, BANDS_DEG)
    s_fixed = settle_ms(res_fixed.t_s, res_fixed.err_deg, BANDS_DEG)
    reached = 0
    for band in BANDS_DEG:
        a, b = s_float[band], s_fixed[band]
        assert (a is None) == (b is None), (band, a, b)
        if a is not None and b is not None:
            assert abs(a - b) <= 1.0, (band, a, b)
            reached += 1
    assert reached >= 3  # the comparison is not vacuous
    # Same flight, not just the same settle times: attitude within 0.01°, torque within 0.01 N·m.
    assert float(np.max(np.abs(res_fixed.x_rad - res_float.x_rad))) < np.radians(0.01)
    assert float(np.max(np.abs(res_fixed.u_nm - res_float.u_nm))) <= 0.01
    if law.adaptive:
        assert float(np.max(np.abs(res_fixed.l_hat_rad_s2 - res_float.l_hat_rad_s2))) < 0.01


@pytest.mark.slow    # 2-10 s (CI rehearsal 2026-12-23): make test-slow / CI runs it
def test_cli_arithmetic_flag() -> None:
    def sim(*extra: str) -> dict[str, object]:
        p = subprocess.run([sys.executable, "-m", "firmware_py.cli", "sim", "--controller", "abs",
                            "--disturbance", "paper", "--json", *extra],
                           capture_output=True, text=True, cwd=REPO, timeout=120)
        assert p.returncode == 0, p.stderr
        out = json.loads(p.stdout)
        assert isinstance(out, dict)
        return out

    flt, fixed = sim("--arithmetic", "float"), sim("--arithmetic", "fixed")
    assert flt["settle_ms"] == fixed["settle_ms"]  # within 1 ms; on this throw identical
    # the integer law really ran: its torques are multiples of the Q20.11 LSB, the float law's are not
    peak_fixed, peak_float = fixed["peak_torque_nm"], flt["peak_torque_nm"]
    assert isinstance(peak_fixed, list) and isinstance(peak_float, list)
    assert 0.0 < peak_fixed[2] < 32.1521  # yaw is not clamped on this throw
    assert float(peak_fixed[2] * 2048).is_integer() and not float(peak_float[2] * 2048).is_integer()
    assert abs(peak_fixed[2] - peak_float[2]) <= 0.01
    p = subprocess.run([sys.executable, "-m", "firmware_py.cli", "sim", "--arithmetic", "int"],
                       capture_output=True, text=True, cwd=REPO, timeout=120)
    assert p.returncode == 2 and "--arithmetic" in p.stderr
