"""hil/studies/step_time.py: it times the laws it says it times (no timing is asserted)."""

from __future__ import annotations

import math

import pytest

from firmware_py.config import Config
from firmware_py.control import make_law
from firmware_py.control.fixed_smooth import FixedSmoothBacksteppingLaw
from firmware_py.control.smooth import SmoothBacksteppingLaw
from hil.studies.step_time import main, time_steps, variants


def test_variants_are_float_and_fixed_with_and_without_the_budget(cfg: Config) -> None:
    v = variants(cfg)
    assert sorted(v) == ["fixed budget", "fixed no budget", "float budget", "float no budget"]
    for name, c in v.items():
        law = make_law("sbs", c)
        cls = FixedSmoothBacksteppingLaw if name.startswith("fixed") else SmoothBacksteppingLaw
        assert type(law) is cls
        assert (law.budget is not None) == (not name.endswith("no budget"))


def test_one_sample_per_step(cfg: Config) -> None:
    states = [([0.3, -0.2, 0.1], [2.0, -1.5, 0.5], [math.radians(45.0), math.radians(-45.0)],
               [140.0, -100.0, -140.0, 100.0])] * 7
    c = variants(cfg)["fixed budget"]
    samples = time_steps(c, states, 3)
    assert len(samples) == 21 and min(samples) > 0


def test_reps_must_be_positive(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        main(["--reps", "0"])
    assert e.value.code == 2
    assert "--reps: expected an integer >= 1, found 0" in capsys.readouterr().err
