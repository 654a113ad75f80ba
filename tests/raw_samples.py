"""Test helper: the config with the attitude estimator off, so a law sees the IMU sample itself.

Tests that compare the firmware with a law evaluated on the recorded/ideal samples (agro sim
agreement, replay predictions, the paper's laws on the scenarios they were tuned for) use it;
the estimator has its own tests (tests/test_estimator.py) and the shipped law flies with it
(tests/test_smooth_law.py).
"""

from __future__ import annotations

from dataclasses import replace

from firmware_py.config import Config


def raw_samples(cfg: Config) -> Config:
    return replace(cfg, control=replace(cfg.control, estimator=replace(cfg.control.estimator, kind="none")))
