"""``agro sim`` as a user runs it: the JSON contract, the plot, and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO

AGRO = [sys.executable, "-m", "firmware_py.cli"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*AGRO, *args], capture_output=True, text=True, cwd=REPO, timeout=120)


def test_json_contract() -> None:
    p = run("sim", "--controller", "abs", "--disturbance", "paper", "--json")
    assert p.returncode == 0, p.stderr
    obj = json.loads(p.stdout)  # exactly one JSON document
    assert obj["controller"] == "abs"
    assert set(obj["settle_ms"]) == {"5", "2", "1", "0.5"}
    assert all(isinstance(v, float) for v in obj["settle_ms"].values())
    assert len(obj["peak_torque_nm"]) == 3 and max(obj["peak_torque_nm"]) <= 32.1521
    assert obj["final_error_deg"] < 0.1
    assert obj["disturbance_estimate_error"] < obj["disturbance_mean_abs"]


def test_flags_change_the_run() -> None:
    a = json.loads(run("sim", "--controller", "pd", "--json", "--duration", "0.5", "--x0", "10", "0", "0",
                       "--rates", "0", "0", "1").stdout)
    assert a["duration_s"] == 0.5 and a["x0_deg"] == [10.0, 0.0, 0.0] and a["rates0_rad_s"] == [0, 0, 1]
    assert "disturbance_estimate_error" not in a


def test_human_summary_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "abs.png"
    p = run("sim", "--controller", "abs", "--disturbance", "paper", "--plot", str(png))
    assert p.returncode == 0, p.stderr
    assert "settle band" in p.stdout and "mean |L - L_hat|" in p.stdout
    import matplotlib.image as mpimg

    img = mpimg.imread(png)
    assert img.shape[0] > img.shape[1] > 400  # four stacked panels (adaptive: L vs L̂ too)


@pytest.mark.parametrize(("args", "fragment"), [
    (["--controller", "nope"], "invalid choice: 'nope'"),
    (["--x0", "1", "2"], "--x0: expected 3 arguments"),
    (["--x0", "1", "x", "2"], "expected a number, found 'x'"),
    (["--duration", "-1"], "expected a number > 0"),
    (["--rates", "nan", "0", "0"], "expected a finite number"),
])
def test_bad_arguments_exit_nonzero_with_one_line(args: list[str], fragment: str) -> None:
    p = run("sim", *args)
    assert p.returncode == 2
    assert p.stdout == ""
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], p.stderr


@pytest.mark.parametrize(("edit", "fragment"), [
    (("J_B_kgm2 = [0.662, 0.940, 1.448]", "J_B_kgm2 = [0.662, -0.940, 1.448]"),
     "robot.J_B_kgm2[1]: expected a number >= 0.0001, found -0.94"),
    (("body_torque_limit_nm = 32.1521\n", ""), "robot.body_torque_limit_nm: missing required key"),
])
def test_bad_config_exits_nonzero_with_one_line(tmp_path: Path, edit: tuple[str, str], fragment: str) -> None:
    text = (REPO / "config" / "agro.toml").read_text()
    assert edit[0] in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(edit[0], edit[1], 1))
    p = run("sim", "--config", str(bad))
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and fragment in lines[0], p.stderr
    assert "Traceback" not in p.stderr
